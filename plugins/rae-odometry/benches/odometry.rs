//! The paper's Fig. 5 setting: time to process 60 s of IMU (3000 samples at 50 Hz) through the
//! whole odometry (VQF + HACF, windows every 5 samples, network in the rotation-augmented
//! ensemble, Kalman filter) for K = 1, 3, 5 on one core, and K = 1 with the heading prior on,
//! and with the prior and every motion constraint on (no side slip, zero velocity and zero yaw
//! rate at rest), each as a ratio of K = 1 in the same run. Issue 5's target: RAE K = 5 processes an hour of
//! IMU in under a minute; issue 11's: the heading constraints add under 10 %.
//!
//! Models: the ONNX file at `PIGGYBACK_BENCH_MODEL` if set; else the shipped model
//! (`models/velocity-hacf.onnx`, when present) and, for the paper's size, a RoNIN-sized
//! ResNet1D (width 1, 64 base channels) with random weights built in memory
//! (`network::toy::resnet1d(64, ..)`, same layers and compute as a full-width trained model).
//! The output says which.
//!
//! Run: `cargo bench -p piggyback-rae-odometry --bench odometry` (release). Prints a table; no
//! assertions. Best of 5 trials per K.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

#[path = "../tests/common/mod.rs"]
mod common;

use std::time::Instant;

use piggyback_rae_odometry::config::OdometryConfig;
use piggyback_rae_odometry::core::OdometryCore;
use piggyback_rae_odometry::network::{VelocityNet, toy};
use piggyback_rae_odometry::rae::{EnsembleConfig, Rae};

const TRIALS: usize = 5;

fn main() {
    let models: Vec<(String, Vec<u8>)> = match std::env::var_os("PIGGYBACK_BENCH_MODEL") {
        Some(p) => {
            let b =
                std::fs::read(&p).unwrap_or_else(|e| panic!("PIGGYBACK_BENCH_MODEL {p:?}: {e}"));
            vec![(format!("{} (PIGGYBACK_BENCH_MODEL)", std::path::Path::new(&p).display()), b)]
        }
        None => {
            let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("../../models/velocity-hacf.onnx");
            let mut v = Vec::new();
            match std::fs::read(&shipped) {
                Ok(b) => v.push(("models/velocity-hacf.onnx (the shipped model)".to_string(), b)),
                Err(e) => println!("no shipped model at models/velocity-hacf.onnx ({e}): skipped"),
            }
            v.push((
                "RoNIN-sized ResNet1D (width 1: 64 base channels), random weights, built in memory"
                    .to_string(),
                toy::resnet1d(64, 42),
            ));
            v
        }
    };
    let (imu, _) = common::synth(0.0, 60.0, 50.0, 0.3);
    assert_eq!(imu.len(), 3000);
    for (model_name, bytes) in &models {
        bench(model_name, bytes, &imu);
        println!();
    }
}

fn bench(model_name: &str, bytes: &[u8], imu: &[piggyback_proto::shm::ImuSample]) {
    println!("model: {model_name} ({:.1} MB)", bytes.len() as f64 / 1e6);
    println!(
        "input: 60 s of IMU, 3000 samples at 50 Hz; stride 5 (600 windows); one core; best of {TRIALS}"
    );
    println!();
    println!("| K | ms per 60 s | ms per window | × K=1 | s per hour of IMU |");
    println!("|---:|---:|---:|---:|---:|");
    let mut base_ms = None;
    // K = 1, 3, 5, then K = 1 with the heading prior on, then with the prior and every
    // constraint (their cost beside K = 1's)
    for (k, extra) in [(1usize, 0), (3, 0), (5, 0), (1, 1), (1, 2)] {
        let ens = EnsembleConfig::with_k(k);
        let net = VelocityNet::from_bytes(bytes, k).expect("model loads");
        let rae = Rae::new(net, &ens).expect("ensemble");
        let mut config = OdometryConfig { ensemble: ens, ..OdometryConfig::default() };
        config.heading_prior.enabled = extra >= 1;
        config.constraints.no_side_slip = extra >= 2;
        config.constraints.zero_velocity = extra >= 2;
        config.constraints.zero_yaw_rate = extra >= 2;
        let mut core = OdometryCore::with_rae(config, rae).expect("core");
        let mut best = f64::INFINITY;
        let mut windows = 0;
        for _ in 0..TRIALS {
            core.reset_run().expect("reset");
            let t = Instant::now();
            let mut n = 0;
            for s in imu {
                if let Ok(Some(e)) = core.push(s) {
                    n += usize::from(e.velocity.is_some());
                }
            }
            best = best.min(t.elapsed().as_secs_f64() * 1e3);
            windows = n;
        }
        let k = match extra {
            0 => k.to_string(),
            1 => format!("{k} + heading prior"),
            _ => format!("{k} + heading prior + constraints"),
        };
        let ratio = match base_ms {
            None => {
                base_ms = Some(best);
                1.0
            }
            Some(b) => best / b,
        };
        println!(
            "| {k} | {best:.1} | {:.3} | {ratio:.2} | {:.1} |",
            best / windows.max(1) as f64,
            best * 60.0 / 1e3
        );
    }
}
