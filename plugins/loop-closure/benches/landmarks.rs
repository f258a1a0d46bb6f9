//! The full solve with products as landmarks (issue 25's target: a 30-minute run under 2 s):
//! a returning lawnmower run of 30 and 60 minutes (30 lanes 1 m apart, 10 Hz poses, the
//! odometry 15° drifted and its distances 10 % short), a product every metre on a shelf line
//! every 4 lanes, seen once a second within 3 m and ±70° (1 cm error). `refine_with` at its
//! defaults with landmarks on — two associations, two solves, the dock's tests and factor, the
//! speed and depth scales —, and with no calibration states, on one core. Then the live solve
//! (`live_every_captures = 10`, `live_interval_of_run = 0.1`, the shipped config) over the same
//! runs, a capture a second with the odometry's pose: every solve's time summed, and its share
//! of one core over the run's length (issue 25's target: under 2 %).
//!
//! Run: `cargo bench -p piggyback-loop-closure --bench landmarks` (release). Prints a table; no
//! assertions. Best of 3 trials.
#![allow(clippy::unwrap_used, clippy::expect_used)] // bench code: a panic is the failure report

#[path = "../tests/common/mod.rs"]
mod common;

use std::time::Instant;

use piggyback_loop_closure::landmarks::LandmarkConfig;
use piggyback_loop_closure::{LoopClosureConfig, refine_with};

const TRIALS: usize = 3;
const SHORT: f64 = 0.9;

fn main() {
    println!(
        "input: lawnmower path at 0.3 m/s, 15° heading drift and distances 10 % short; a product \
         per metre on every 4th lane; 1 Hz captures; one core; best of {TRIALS}"
    );
    println!();
    println!(
        "| run | poses | products seen | landmarks | sightings | states | iterations | RMS error, m | speed scale | best s |"
    );
    println!("|---|---:|---:|---:|---:|---|---:|---:|---:|---:|");
    let mut live_rows = Vec::new();
    for (label, n) in [("30 min", 18000usize), ("1 h", 36000)] {
        let t = common::long_truth(n);
        let (x0, y0) = (t[0].1, t[0].2);
        let d = common::drifted(&t, 15.0);
        let est = common::to_pb(
            &d.iter()
                .map(|&(t, x, y, yaw)| (t, x0 + SHORT * (x - x0), y0 + SHORT * (y - y0), yaw))
                .collect::<Vec<_>>(),
            1e-3,
        );
        let truth = common::to_pb(&t, 1e-3);
        let (ymax, xmax) = t.iter().fold((0.0f64, 0.0f64), |(a, b), p| (a.max(p.2), b.max(p.1)));
        let mut products = Vec::new();
        let mut y = 1.5;
        while y < ymax {
            for k in 0..xmax.floor() as usize {
                products.push((format!("product {}", products.len()), 0.5 + k as f64, y));
            }
            y += 4.0;
        }
        let (s, truth_of) = common::sightings(&t, &products);
        let seen = truth_of.iter().collect::<std::collections::BTreeSet<_>>().len();
        let defaults = LandmarkConfig { enabled: true, ..LandmarkConfig::default() };
        let none = LandmarkConfig {
            speed_scale_sigma: 0.0,
            camera_yaw_sigma_deg: 0.0,
            depth_scale_sigma: 0.0,
            ..defaults.clone()
        };
        live_rows.push(live_row(label, &est, &s, &defaults));
        for (states, landmarks) in [("the defaults", defaults), ("none", none)] {
            let cfg = LoopClosureConfig { landmarks, ..LoopClosureConfig::default() };
            let mut best = f64::INFINITY;
            let mut last = None;
            for _ in 0..TRIALS {
                let t0 = Instant::now();
                let r = refine_with(&est, &s, &cfg).expect("refine");
                best = best.min(t0.elapsed().as_secs_f64());
                last = Some(r);
            }
            let r = last.unwrap();
            let (rms, _) = common::errors(&r.poses, &truth);
            let scale = r.report.calibration.map_or("–".to_string(), |c| {
                format!("{:.4} ± {:.4}", c.speed_scale, c.speed_scale_sigma)
            });
            println!(
                "| {label} | {} | {seen} | {} | {} | {states} | {} | {rms:.3} | {scale} | {best:.3} |",
                est.len(),
                r.report.landmarks,
                r.report.landmark_sightings,
                r.report.iterations,
            );
        }
    }
    println!();
    println!("the live solve (a capture a second, every 10 captures and a tenth of the run):");
    println!();
    println!(
        "| run | solves | landmarks at the last | solve time in all, s | longest, s | share of a core |"
    );
    println!("|---|---:|---:|---:|---:|---:|");
    for row in live_rows {
        println!("{row}");
    }
}

/// The live solve over a run: captures at every 10th pose, as the stage feeds it.
fn live_row(
    label: &str,
    est: &[piggyback_proto::pb::Pose2D],
    s: &[piggyback_loop_closure::landmarks::Sighting],
    landmarks: &LandmarkConfig,
) -> String {
    let mut lm = landmarks.clone();
    lm.live_every_captures = 10;
    lm.live_interval_of_run = 0.1;
    let cfg = LoopClosureConfig { landmarks: lm, ..LoopClosureConfig::default() };
    let mut run = piggyback_loop_closure::live::LiveRun::new("bench", est[0].t_ns);
    let (mut solves, mut total, mut longest, mut landmarks_last) = (0, 0.0f64, 0.0f64, 0);
    for k in (0..est.len()).step_by(10) {
        let seen: Vec<_> = s.iter().filter(|x| x.capture == k as u64).cloned().collect();
        run.on_capture(est[k].t_ns, Some(&est[k]), seen, &cfg);
        while run.ready() {
            let t0 = Instant::now();
            let sol = run.solve(&cfg).expect("live solve");
            let dt = t0.elapsed().as_secs_f64();
            (solves, total, longest) = (solves + 1, total + dt, longest.max(dt));
            if let Some(sol) = sol {
                landmarks_last = sol.report.landmarks;
            }
        }
    }
    let span = (est[est.len() - 1].t_ns - est[0].t_ns) as f64 * 1e-9;
    format!(
        "| {label} | {solves} | {landmarks_last} | {total:.3} | {longest:.3} | {:.2} % |",
        100.0 * total / span
    )
}
