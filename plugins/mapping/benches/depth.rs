//! Seconds per capture of the Depth Anything provider at 518 px: decode, resize to the model's
//! input (686 × 518 for a 320 × 240 picture), normalise, run, resize back, scale. With the
//! generated stand-in model (`models/test/depth-tiny.onnx`, a 1×1 convolution) this is the
//! provider's own cost; set `PIGGYBACK_DEPTH_MODEL` to a real Depth Anything V2 export to time
//! the network (none is shipped or downloaded).
//!
//! Run: `cargo bench -p piggyback-mapping --bench depth` (release). Prints a table; no
//! assertions. Best of 5 captures after one warm-up (the plan is optimised on the first).
#![allow(clippy::unwrap_used, clippy::expect_used)] // bench code: a panic is the failure report

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use piggyback_mapping::Intrinsics;
use piggyback_mapping::depth_anything::{DepthAnything, DepthAnythingConfig};
use piggyback_mapping::perception::{CaptureInput, DepthProvider};
use piggyback_proto::pb;

fn main() {
    let model = std::env::var_os("PIGGYBACK_DEPTH_MODEL").map_or_else(
        || Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/test/depth-tiny.onnx"),
        PathBuf::from,
    );
    let cfg = DepthAnythingConfig { model: model.clone(), ..DepthAnythingConfig::default() };
    let mut p = DepthAnything::new(&cfg).unwrap();
    let img = image::RgbImage::from_fn(320, 240, |x, y| {
        image::Rgb([(x % 256) as u8, (y % 256) as u8, 90])
    });
    let mut jpeg = std::io::Cursor::new(Vec::new());
    img.write_to(&mut jpeg, image::ImageFormat::Jpeg).unwrap();
    let jpeg = jpeg.into_inner();
    let frame = Intrinsics { width: 320, height: 240, fx: 250.0, fy: 250.0, cx: 159.5, cy: 119.5 };
    let mut best = f64::INFINITY;
    for k in 0..6u64 {
        let c = pb::Capture { id: k, ..Default::default() };
        let t0 = Instant::now();
        p.submit(&[CaptureInput { capture: &c, image: Some(&jpeg), frame: Some(frame) }]);
        loop {
            if let Some(a) = p.poll().pop() {
                a.result.unwrap();
                break;
            }
            std::thread::sleep(Duration::from_micros(200));
        }
        if k > 0 {
            best = best.min(t0.elapsed().as_secs_f64());
        }
    }
    println!("| model | picture | model input | best s per capture |");
    println!("|---|---|---|---:|");
    println!("| {} | 320 × 240 JPEG | 686 × 518 | {best:.4} |", model.display());
}
