//! The capture trigger's cost live: one hour of 10 Hz frames (20 KB each, the simulator's
//! 320×240 JPEGs are 10–20 KB) and 10 Hz poses at 0.3 m/s through the stage on one core,
//! storing every capture (SHA-256, write, fsync, rename) into a temporary folder. Reported as
//! the share of one core it takes at real time. Issue target: under 1 %.
//!
//! Run: `cargo bench -p piggyback-capture-trigger --bench capture` (release). Prints a table; no
//! assertions. Best of 3 trials.
#![allow(clippy::unwrap_used, clippy::expect_used)] // bench code: a panic is the failure report

use std::time::Instant;

use piggyback_capture_trigger::{CaptureConfig, CaptureStage};
use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_proto::shm::FrameHeader;
use piggyback_sdk::RunKind;
use piggyback_sdk::harness::Harness;

const TRIALS: usize = 3;
const SECONDS: u64 = 3600;
const FRAME_BYTES: usize = 20_000;

fn main() {
    let mut best = f64::INFINITY;
    let mut captures = 0;
    for trial in 0..TRIALS {
        let dir = tempfile::tempdir().unwrap();
        let cfg = CaptureConfig { dir: dir.path().to_path_buf(), ..CaptureConfig::default() };
        let mut h = Harness::new(Box::new(CaptureStage::new(cfg).unwrap())).unwrap();
        // frames differ (content-addressed: identical bytes would be stored once)
        let mut data = vec![0u8; FRAME_BYTES];
        let t0 = Instant::now();
        h.run_event("bench", RunKind::Started, 0).unwrap();
        let mut n = 0;
        for k in 0..SECONDS * 10 {
            let t = k * 100_000_000;
            data[..8].copy_from_slice(&(k + trial as u64 * 1_000_000).to_le_bytes());
            let header = FrameHeader {
                t_ns: t,
                seq: k,
                width: 320,
                height: 240,
                encoding: pb::ImageEncoding::Jpeg as u32,
                _reserved: 0,
            };
            n += h.frame(header, &data).unwrap().len();
            let s = k as f64 * 0.1;
            // lanes of 10 m with a turn at each end
            let pose = pb::Pose2D {
                t_ns: t + 37_000_000,
                x: (0.3 * s) % 10.0,
                y: (0.3 * s / 10.0).floor() * 0.3,
                yaw: if ((0.3 * s / 10.0) as u64).is_multiple_of(2) {
                    0.0
                } else {
                    std::f64::consts::PI
                },
                frame_id: "odom".into(),
                ..Default::default()
            };
            n += h.output(&names::POSE, pose.t_ns, &pose).unwrap().len();
        }
        n += h.run_event("bench", RunKind::Ended, SECONDS * 1_000_000_000).unwrap().len();
        best = best.min(t0.elapsed().as_secs_f64());
        captures = n;
    }
    println!("| data | frames | captures | best s | share of one core at real time |");
    println!("|---|---:|---:|---:|---:|");
    println!(
        "| 1 h, 10 Hz frames of {} KB | {} | {captures} | {best:.3} | {:.3} % |",
        FRAME_BYTES / 1000,
        SECONDS * 10,
        100.0 * best / SECONDS as f64
    );
}
