//! `cargo run --release -p piggyback-sim --example sweep -- N`: N full-coverage runs (IMU and
//! truth only) over drawn stores, to check that plans and runs complete everywhere.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use piggyback_proto::split::{Split, split_seed};
use piggyback_sim::cli::batch_store;
use piggyback_sim::kinematics::{BodyState, ImuReading, PhoneState};
use piggyback_sim::sim::CameraConfig;
use piggyback_sim::{SimConfig, Simulation, Sink};

struct Check {
    store: piggyback_sim::Store,
    worst: f64,
}

impl Sink for Check {
    fn internal(&mut self, _t: f64, _b: &BodyState, _p: &PhoneState, _i: &ImuReading) {}
    fn truth(
        &mut self,
        _t: u64,
        r: &piggyback_sim::sim::RobotTruth,
        _p: &PhoneState,
    ) -> Result<(), piggyback_sim::SimError> {
        // Back to map coordinates: map = dock + R(dock yaw) world.
        let d = self.store.dock;
        let (s, c) = d.yaw.sin_cos();
        let p = nalgebra::Point2::new(d.x + c * r.x - s * r.y, d.y + s * r.x + c * r.y);
        self.worst = self.worst.min(self.store.clearance(p));
        Ok(())
    }
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let n: u64 = std::env::args().nth(1).and_then(|s| s.parse().ok()).unwrap_or(20);
    for i in 0..n {
        let seed = split_seed(Split::Test, i);
        let store = batch_store(seed);
        let mut cfg = SimConfig::new(store.clone(), seed);
        cfg.camera = CameraConfig { fps: 0, ..CameraConfig::default() };
        let sim = Simulation::new(cfg)?;
        let mut sink = Check { store, worst: f64::INFINITY };
        let s = sim.run(&mut sink, &mut |_| {})?;
        println!(
            "{i:3} {:18} {:7.1} min  path {:7.1} m  bumps {:2}  end offset {:.3} m  min clearance {:.3} m",
            sink.store.name,
            s.duration_s / 60.0,
            s.path_length_m,
            s.bumps,
            s.end_offset_m,
            sink.worst
        );
    }
    Ok(())
}
