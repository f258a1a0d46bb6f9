//! Simulation speed on one core: seconds of wall time per simulated hour, for the IMU and
//! ground truth alone and with the camera at two sizes, writing real MCAP files.
//!
//! `cargo bench -p piggyback-sim` (release). `SIM_BENCH_MINUTES` sets the simulated length of
//! each case (default 60); the figure is scaled to one hour.

use std::time::Instant;

use piggyback_sim::sim::CameraConfig;
use piggyback_sim::{SimConfig, store};

fn main() {
    let minutes: f64 = std::env::var("SIM_BENCH_MINUTES").ok().and_then(|v| v.parse().ok()).unwrap_or(60.0);
    let dir = std::env::temp_dir().join(format!("piggyback-sim-bench-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    let cases: [(&str, CameraConfig); 4] = [
        ("imu + truth, no camera", CameraConfig { fps: 0, ..CameraConfig::default() }),
        ("+ camera 10 Hz 160x120, depth 1 Hz", CameraConfig { fps: 10, long_side_px: 160, jpeg_quality: 70, depth_every: 10, depth_downsample: 4 }),
        ("+ camera 10 Hz 320x240, depth 1 Hz", CameraConfig { fps: 10, long_side_px: 320, jpeg_quality: 80, depth_every: 10, depth_downsample: 4 }),
        ("+ camera 10 Hz 320x240, depth 10 Hz", CameraConfig::default()),
    ];
    println!("simulated {minutes} min per case, store parallel-aisles, seed 7, one thread");
    println!("{:<40} {:>12} {:>16} {:>12}", "case", "wall s", "wall s / sim h", "MB / sim h");
    for (name, cam) in cases {
        let Some(st) = store::builtin("parallel-aisles") else { return };
        let mut cfg = SimConfig::new(st, 7);
        cfg.minutes = Some(minutes);
        cfg.camera = cam;
        let out = dir.join("bench.mcap");
        let t0 = Instant::now();
        let res = piggyback_sim::cli::run_one(&cfg, &out, &mut |_| {});
        let wall = t0.elapsed().as_secs_f64();
        match res {
            Ok(s) => {
                let per_h = wall * 3600.0 / s.duration_s;
                let mb = std::fs::metadata(&out).map(|m| m.len() as f64).unwrap_or(0.0) / 1e6 * 3600.0 / s.duration_s;
                println!("{name:<40} {wall:>12.2} {per_h:>16.2} {mb:>12.1}");
            }
            Err(e) => println!("{name:<40} failed: {e}"),
        }
    }
    let _ = std::fs::remove_dir_all(&dir);
}
