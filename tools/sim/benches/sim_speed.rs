//! Simulation speed on one core: seconds of wall time per simulated hour, for the IMU and
//! ground truth alone and with the camera at two sizes, writing real MCAP files.
//!
//! `cargo bench -p piggyback-sim` (release). `SIM_BENCH_MINUTES` sets the simulated length of
//! each case (default 60); the figure is scaled to one hour.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use std::time::Instant;

use piggyback_sim::sim::CameraConfig;
use piggyback_sim::{SimConfig, store};

/// CPU seconds (user + system) this process has used, from /proc (Linux; clock ticks of 1/100 s).
/// On a shared machine this is steadier than wall time.
fn cpu_s() -> Option<f64> {
    let stat = std::fs::read_to_string("/proc/self/stat").ok()?;
    let rest = stat.rsplit_once(')')?.1;
    let f: Vec<&str> = rest.split_whitespace().collect();
    let ticks: f64 = f.get(11)?.parse::<f64>().ok()? + f.get(12)?.parse::<f64>().ok()?;
    Some(ticks / 100.0)
}

fn main() {
    let minutes: f64 =
        std::env::var("SIM_BENCH_MINUTES").ok().and_then(|v| v.parse().ok()).unwrap_or(60.0);
    let dir = std::env::temp_dir().join(format!("piggyback-sim-bench-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    let cases: [(&str, CameraConfig); 4] = [
        ("imu + truth, no camera", CameraConfig { fps: 0, ..CameraConfig::default() }),
        (
            "+ camera 10 Hz 160x120, depth 1 Hz",
            CameraConfig {
                fps: 10,
                long_side_px: 160,
                jpeg_quality: 70,
                depth_every: 10,
                depth_downsample: 4,
            },
        ),
        (
            "+ camera 10 Hz 320x240, depth 1 Hz",
            CameraConfig {
                fps: 10,
                long_side_px: 320,
                jpeg_quality: 80,
                depth_every: 10,
                depth_downsample: 4,
            },
        ),
        ("+ camera 10 Hz 320x240, depth 10 Hz", CameraConfig::default()),
    ];
    println!("simulated {minutes} min per case, store parallel-aisles, seed 7, one thread");
    println!(
        "{:<40} {:>10} {:>15} {:>14} {:>11}",
        "case", "wall s", "wall s / sim h", "CPU s / sim h", "MB / sim h"
    );
    for (name, cam) in cases {
        let Some(st) = store::builtin("parallel-aisles") else { return };
        let mut cfg = SimConfig::new(st, 7);
        cfg.minutes = Some(minutes);
        cfg.camera = cam;
        let out = dir.join("bench.mcap");
        let c0 = cpu_s();
        let t0 = Instant::now();
        let res = piggyback_sim::cli::run_one(&cfg, &out, &mut |_| {});
        let wall = t0.elapsed().as_secs_f64();
        let cpu = match (c0, cpu_s()) {
            (Some(a), Some(b)) => b - a,
            _ => f64::NAN,
        };
        match res {
            Ok(s) => {
                let per_h = wall * 3600.0 / s.duration_s;
                let mb = std::fs::metadata(&out).map(|m| m.len() as f64).unwrap_or(0.0) / 1e6
                    * 3600.0
                    / s.duration_s;
                let cpu_h = cpu * 3600.0 / s.duration_s;
                println!("{name:<40} {wall:>10.2} {per_h:>15.2} {cpu_h:>14.2} {mb:>11.1}");
            }
            Err(e) => println!("{name:<40} failed: {e}"),
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
