//! The Depth Anything provider against the generated stand-in model
//! (`models/test/depth-tiny.onnx`, made by `models/tools/depth_test_model.py`): its output is
//! the picture's raw red value in [0, 1] at every pixel, so shapes, channel order,
//! normalisation, the resize back to the picture and the scale are checked in closed form; and
//! the loader's refusals at start.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a panic is the failure report

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use piggyback_mapping::depth_anything::{
    DepthAnything, DepthAnythingConfig, input_size, resize_bilinear,
};
use piggyback_mapping::perception::{CaptureInput, DepthProvider};
use piggyback_mapping::{DepthMap, Intrinsics};
use piggyback_proto::pb;

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn config(images: &Path) -> DepthAnythingConfig {
    DepthAnythingConfig {
        model: root().join("models/test/depth-tiny.onnx"),
        input_size: 518,
        scale: 4.0,
        images_dir: images.to_path_buf(),
    }
}

const FRAME: Intrinsics =
    Intrinsics { width: 160, height: 120, fx: 150.0, fy: 150.0, cx: 79.5, cy: 59.5 };

fn png(w: u32, h: u32, f: impl Fn(u32, u32) -> [u8; 3]) -> Vec<u8> {
    let img = image::RgbImage::from_fn(w, h, |x, y| image::Rgb(f(x, y)));
    let mut out = std::io::Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

/// Submits one capture and waits for its answer.
fn measure(
    p: &mut DepthAnything,
    c: &pb::Capture,
    bytes: Option<&[u8]>,
) -> Result<DepthMap, String> {
    p.submit(&[CaptureInput { capture: c, image: bytes, frame: Some(FRAME) }]);
    assert_eq!(p.pending(), 1);
    let t0 = Instant::now();
    loop {
        let mut a = p.poll();
        if let Some(a) = a.pop() {
            assert_eq!(a.capture, c.id);
            assert_eq!(a.provenance.provider, "depth-anything-v2");
            assert_eq!(p.pending(), 0);
            return a.result.map_err(|e| e.to_string());
        }
        assert!(t0.elapsed() < Duration::from_secs(60), "no answer");
        std::thread::sleep(Duration::from_millis(2));
    }
}

#[test]
fn input_sizes_are_multiples_of_14_with_the_shorter_side_518() {
    assert_eq!(input_size(320, 240, 518), (686, 518));
    assert_eq!(input_size(240, 320, 518), (518, 686));
    assert_eq!(input_size(518, 518, 518), (518, 518));
    let (w, h) = input_size(1920, 1080, 518);
    assert_eq!((w % 14, h % 14), (0, 0));
    assert_eq!(h, 518);
    assert!((f64::from(w) / f64::from(h) - 1920.0 / 1080.0).abs() < 0.03);
}

#[test]
fn bilinear_resize_keeps_constants_and_interpolates_ramps() {
    let c = resize_bilinear(&[2.0; 6], 3, 2, 7, 5);
    assert!(c.iter().all(|v| (v - 2.0).abs() < 1e-6));
    // a ramp 0, 1 over two pixels, to four: pixel centres at 0.25, 0.75, 1.25, 1.75 of the
    // source's 0.5 and 1.5 → 0, 0.25, 0.75, 1 (clamped at the ends)
    let r = resize_bilinear(&[0.0, 1.0], 2, 1, 4, 1);
    let want = [0.0, 0.25, 0.75, 1.0];
    for (a, b) in r.iter().zip(want) {
        assert!((a - b).abs() < 1e-6, "{r:?}");
    }
}

#[test]
fn a_uniform_picture_gives_its_red_value_times_the_scale_at_the_picture_size() {
    let d = tempfile::tempdir().unwrap();
    let mut p = DepthAnything::new(&config(d.path())).unwrap();
    // red 128, green and blue far off: only red counts (RGB order, the red normalisation)
    let bytes = png(160, 120, |_, _| [128, 20, 240]);
    let c = pb::Capture { id: 7, ..Default::default() };
    let m = measure(&mut p, &c, Some(&bytes)).unwrap();
    assert_eq!((m.intrinsics.width, m.intrinsics.height), (160, 120));
    assert_eq!(m.intrinsics, FRAME);
    assert_eq!(m.data.len(), 160 * 120);
    let want = 4.0 * 128.0 / 255.0;
    for v in &m.data {
        assert!((f64::from(*v) - want).abs() < 1e-4, "{v} vs {want}");
    }
}

#[test]
fn a_stored_picture_is_read_from_the_images_folder_and_a_ramp_survives_the_resizes() {
    let d = tempfile::tempdir().unwrap();
    std::fs::create_dir_all(d.path().join("run")).unwrap();
    // red rising left to right
    let bytes = png(160, 120, |x, _| [(x * 255 / 159) as u8, 0, 0]);
    std::fs::write(d.path().join("run/a.png"), &bytes).unwrap();
    let mut p = DepthAnything::new(&config(d.path())).unwrap();
    let c = pb::Capture { id: 9, image: "run/a.png".into(), ..Default::default() };
    let m = measure(&mut p, &c, None).unwrap();
    let row = |j: usize| &m.data[j * 160..(j + 1) * 160];
    for j in [0, 60, 119] {
        let r = row(j);
        for (i, v) in r.iter().enumerate() {
            let want = 4.0 * f64::from((i * 255 / 159) as u8) / 255.0;
            // two bilinear resamplings (up to 686 wide, back to 160) blur a ramp by little
            assert!((f64::from(*v) - want).abs() < 0.03, "({i}, {j}): {v} vs {want}");
        }
        assert!(r.windows(2).all(|w| w[1] >= w[0] - 1e-4), "monotonic");
    }
    // a missing picture is that capture's error, not the provider's end
    let gone = pb::Capture { id: 10, image: "run/missing.png".into(), ..Default::default() };
    let e = measure(&mut p, &gone, None).unwrap_err();
    assert!(e.contains("capture 10") && e.contains("missing.png"), "{e}");
    assert!(measure(&mut p, &c, None).is_ok());
}

#[test]
fn a_bad_file_and_a_wrong_signature_are_refused_at_start() {
    let d = tempfile::tempdir().unwrap();
    let bad = d.path().join("bad.onnx");
    std::fs::write(&bad, b"not a model").unwrap();
    let e = DepthAnything::new(&DepthAnythingConfig { model: bad, ..config(d.path()) })
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("bad.onnx") && e.contains("Depth Anything"), "{e}");
    // the velocity network: [batch, 6, 64] in, [batch, 2] out
    let vel = root().join("models/velocity-heading.onnx");
    let e = DepthAnything::new(&DepthAnythingConfig { model: vel, ..config(d.path()) })
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("velocity-heading.onnx") && e.contains("[1, 3, H, W]"), "{e}");
    let e = DepthAnything::new(&DepthAnythingConfig { model: PathBuf::new(), ..config(d.path()) })
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("no model"), "{e}");
}
