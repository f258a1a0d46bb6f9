//! Throughput of the preprocessing step on one core: samples per second through the 6D VQF,
//! the HACF rotation, and both together ([`Preprocessor::push`]). The 50 Hz stream needs 50/s;
//! issue 4's target is ≥ 2 million/s so that offline replay and dataset export are never bound
//! by it.
//!
//! Run: `cargo bench -p piggyback-rae-odometry` (release profile). Prints a table; no assertions.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use std::hint::black_box;
use std::time::Instant;

use nalgebra::{UnitQuaternion, Vector3};
use piggyback_rae_odometry::hacf::{HacfConfig, HacfTransform, PreprocessConfig, Preprocessor};
use piggyback_rae_odometry::orientation::{OrientationFilter, VqfParams};

const N: usize = 2_000_000;
const REPEATS: usize = 3;

fn inputs() -> (Vec<Vector3<f64>>, Vec<Vector3<f64>>) {
    // a phone on a turning, slightly wobbling robot: rest detection and motion bias estimation
    // both stay busy
    let dt = 0.02;
    let acc = (0..N)
        .map(|i| {
            let t = i as f64 * dt;
            Vector3::new(
                0.3 * (1.1 * t).sin(),
                9.79 + 0.05 * (7.0 * t).sin(),
                0.2 * (0.7 * t).cos(),
            )
        })
        .collect();
    let gyr = (0..N)
        .map(|i| {
            let t = i as f64 * dt;
            Vector3::new(0.02 * (5.0 * t).sin(), 0.8 * (0.3 * t).sin(), 0.01 * (3.0 * t).cos())
        })
        .collect();
    (acc, gyr)
}

/// Best of `REPEATS` runs of `f`, in seconds.
fn best<F: FnMut()>(mut f: F) -> f64 {
    (0..REPEATS)
        .map(|_| {
            let t0 = Instant::now();
            f();
            t0.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let (acc, gyr) = inputs();
    let quats: Vec<UnitQuaternion<f64>> = {
        let mut f = OrientationFilter::new(VqfParams::default()).expect("default config");
        f.update_batch(&acc, &gyr).expect("finite").iter().map(|o| o.quat).collect()
    };
    let t_ns: Vec<u64> =
        (0..N as u64).map(|i| 1_700_000_000_000_000_000 + i * 20_000_000).collect();

    let mut rows: Vec<(&str, f64)> = Vec::new();
    rows.push((
        "orientation (VQF 6D, defaults)",
        best(|| {
            let mut f = OrientationFilter::new(VqfParams::default()).expect("config");
            for (a, g) in acc.iter().zip(&gyr) {
                black_box(f.update(*a, *g).expect("finite"));
            }
        }),
    ));
    rows.push((
        "orientation (no motion bias est.)",
        best(|| {
            let p = VqfParams { motion_bias_est_enabled: false, ..VqfParams::default() };
            let mut f = OrientationFilter::new(p).expect("config");
            for (a, g) in acc.iter().zip(&gyr) {
                black_box(f.update(*a, *g).expect("finite"));
            }
        }),
    ));
    rows.push((
        "HACF rotation only",
        best(|| {
            let mut h = HacfTransform::new(HacfConfig::default()).expect("config");
            for ((q, a), g) in quats.iter().zip(&acc).zip(&gyr) {
                black_box(h.apply(q, a, g));
            }
        }),
    ));
    rows.push((
        "Preprocessor::push (VQF + HACF)",
        best(|| {
            let mut p = Preprocessor::new(PreprocessConfig::default()).expect("config");
            for ((t, a), g) in t_ns.iter().zip(&acc).zip(&gyr) {
                black_box(p.push(*t, *a, *g).expect("sample"));
            }
        }),
    ));

    println!("\npreprocessing throughput, one core, {N} samples, best of {REPEATS}");
    println!("{:<36} {:>10} {:>14} {:>12}", "step", "time [s]", "samples/s", "ns/sample");
    for (name, secs) in rows {
        println!(
            "{:<36} {:>10.3} {:>14.3e} {:>12.1}",
            name,
            secs,
            N as f64 / secs,
            secs * 1e9 / N as f64
        );
    }
}
