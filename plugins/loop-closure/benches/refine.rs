//! Refinement time of a 15-minute run (9000 poses at 10 Hz) and of a one-hour run (36000
//! poses), both methods at their defaults, on one core (nalgebra's `matrixmultiply` kernels are
//! single-threaded here). Issue targets: 15 min under 1 s, one hour under 5 s.
//!
//! Run: `cargo bench -p piggyback-loop-closure --bench refine` (release). Prints a table; no
//! assertions. Best of 3 trials.
#![allow(clippy::unwrap_used, clippy::expect_used)] // bench code: a panic is the failure report

#[path = "../tests/common/mod.rs"]
mod common;

use std::time::Instant;

use piggyback_loop_closure::{LoopClosureConfig, Method, Precision, refine};

const TRIALS: usize = 3;

fn main() {
    let runs = [("15 min", 9000usize), ("1 h", 36000)];
    let mlp = LoopClosureConfig { method: Method::Mlp, ..LoopClosureConfig::default() };
    let mut configs = vec![
        ("mlp (2 Hz, f32)", mlp.clone()),
        ("pose-graph (the default: every pose; with the dock tests)", LoopClosureConfig::default()),
    ];
    let mut f64_cfg = mlp;
    f64_cfg.mlp.precision = Precision::F64;
    configs.insert(1, ("mlp (2 Hz, f64)", f64_cfg));
    println!(
        "input: lawnmower path at 0.3 m/s, 15° heading drift over the run; 10 Hz poses; one core; best of {TRIALS}"
    );
    println!();
    println!(
        "| method | run | poses | frames | iterations | gap before, m | gap after, m | best s |"
    );
    println!("|---|---|---:|---:|---:|---:|---:|---:|");
    for (label, n) in runs {
        let poses = common::long_run(n);
        for (name, cfg) in &configs {
            let mut best = f64::INFINITY;
            let mut report = None;
            for _ in 0..TRIALS {
                let t0 = Instant::now();
                let r = refine(&poses, cfg).expect("refine");
                assert!(n.abs_diff(poses.len()) < 20);
                best = best.min(t0.elapsed().as_secs_f64());
                report = Some(r.report);
            }
            let r = report.unwrap();
            println!(
                "| {name} | {label} | {} | {} | {} | {:.3} | {:.3} | {best:.3} |",
                poses.len(),
                r.frames,
                r.iterations,
                r.gap_before_m,
                r.gap_after_m
            );
        }
    }
}
