//! Run schedules: several cleaning runs back to back (docked rest between them) and pauses
//! mid-run away from the dock, checked in the truth, in the summary's run/pause truth and in the
//! IMU (at rest: tiny gyro, gravity on the accelerometer, no motor vibration).
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use nalgebra::Vector3;
use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_recording::Reader;
use piggyback_sim::cli::run_one;
use piggyback_sim::imu::ImuOutput;
use piggyback_sim::kinematics::PhoneState;
use piggyback_sim::sim::{CameraConfig, RobotTruth};
use piggyback_sim::{Pause, SimConfig, SimError, Simulation, Sink, store};

const G: f64 = 9.80665;

/// (true time s, acc, gyr)
type Imu = Vec<(f64, Vector3<f64>, Vector3<f64>)>;
/// (true time s, x, y) of `base_link` in `world` (the dock at the origin)
type Truth = Vec<(f64, f64, f64)>;

#[derive(Default)]
struct Collect {
    imu: Imu,
    truth: Truth,
    t0_ns: u64,
}

impl Sink for Collect {
    fn start(
        &mut self,
        params: &piggyback_sim::RunParams,
        _store: &piggyback_sim::Store,
        _products: &[(String, Vector3<f64>, Vector3<f64>)],
    ) -> Result<(), SimError> {
        self.t0_ns = params.t0_ns;
        Ok(())
    }
    fn imu(&mut self, s: &ImuOutput) -> Result<(), SimError> {
        self.imu.push((s.true_time_s, s.acc, s.gyr));
        Ok(())
    }
    fn truth(&mut self, t_ns: u64, r: &RobotTruth, _p: &PhoneState) -> Result<(), SimError> {
        self.truth.push(((t_ns - self.t0_ns) as f64 * 1e-9, r.x, r.y));
        Ok(())
    }
}

fn config(seed: u64) -> SimConfig {
    let mut c = SimConfig::new(store::builtin("small-shop").unwrap(), seed);
    c.minutes = Some(1.5);
    c.camera = CameraConfig { fps: 0, ..CameraConfig::default() };
    c.foxglove_truth = false;
    c
}

/// IMU statistics over true time [a, b]: (max |gyr|, mean |acc|, max per-axis σ of acc, n).
fn imu_stats(imu: &Imu, a: f64, b: f64) -> (f64, f64, f64, usize) {
    let w: Vec<_> = imu.iter().filter(|s| s.0 >= a && s.0 <= b).collect();
    let n = w.len();
    assert!(n > 10, "only {n} IMU samples in [{a:.1}, {b:.1}] s");
    let gmax = w.iter().map(|s| s.2.norm()).fold(0.0, f64::max);
    let mean = w.iter().fold(Vector3::zeros(), |m, s| m + s.1) / n as f64;
    let var = w.iter().fold(Vector3::zeros(), |v, s| v + (s.1 - mean).component_mul(&(s.1 - mean)))
        / n as f64;
    (gmax, mean.norm(), var.map(f64::sqrt).max(), n)
}

/// The robot at rest in [a, b] per the IMU: no rotation beyond the gyro's bias, gravity only,
/// no vibration.
fn assert_imu_rest(imu: &Imu, a: f64, b: f64, what: &str) -> f64 {
    let (gmax, amean, asd, n) = imu_stats(imu, a, b);
    assert!(gmax < 0.02, "{what}: gyro up to {gmax:.4} rad/s at rest ({n} samples)");
    assert!((amean - G).abs() < 0.35, "{what}: |acc| {amean:.3} m/s² at rest");
    assert!(asd < 0.05, "{what}: acc σ {asd:.4} m/s² at rest (vibration?)");
    asd
}

/// The robot moving in [a, b]: turns on the gyro and it leaves the dock by more than a metre.
fn assert_moving(imu: &Imu, truth: &Truth, a: f64, b: f64, what: &str) {
    let (gmax, _, asd, _) = imu_stats(imu, a, b);
    assert!(gmax > 0.3, "{what}: gyro at most {gmax:.3} rad/s while cleaning");
    assert!(asd > 0.05, "{what}: acc σ only {asd:.4} m/s² while cleaning");
    let far =
        truth.iter().filter(|p| p.0 >= a && p.0 <= b).map(|p| p.1.hypot(p.2)).fold(0.0, f64::max);
    assert!(far > 1.0, "{what}: at most {far:.2} m from the dock");
}

/// Largest displacement of the truth in [a, b] from its position at a, and the least distance
/// from the dock in that window.
fn truth_spread(truth: &Truth, a: f64, b: f64) -> (f64, f64) {
    let w: Vec<_> = truth.iter().filter(|p| p.0 >= a && p.0 <= b).collect();
    assert!(w.len() > 10, "no truth in [{a:.1}, {b:.1}] s");
    let (x0, y0) = (w[0].1, w[0].2);
    let spread = w.iter().map(|p| (p.1 - x0).hypot(p.2 - y0)).fold(0.0, f64::max);
    let near = w.iter().map(|p| p.1.hypot(p.2)).fold(f64::INFINITY, f64::min);
    (spread, near)
}

/// The longest stretch (s) over which the truth stands still (under 1 mm/s) at more than
/// `min_dist` m from the dock.
fn longest_rest_away(truth: &Truth, min_dist: f64) -> f64 {
    let (mut best, mut start): (f64, Option<f64>) = (0.0, None);
    for w in truth.windows(2) {
        let v = (w[1].1 - w[0].1).hypot(w[1].2 - w[0].2) / (w[1].0 - w[0].0);
        if v < 1e-3 && w[1].1.hypot(w[1].2) > min_dist {
            let s = *start.get_or_insert(w[0].0);
            best = best.max(w[1].0 - s);
        } else {
            start = None;
        }
    }
    best
}

#[test]
fn two_runs_back_to_back_with_a_docked_rest_between() {
    let mut cfg = config(5);
    cfg.runs = 2;
    cfg.dock_rest_between_s = 60.0;
    let sim = Simulation::new(cfg).unwrap();
    let mut sink = Collect::default();
    let s = sim.run(&mut sink, &mut |_| {}).unwrap();
    assert_eq!(s.runs.len(), 2, "{:?}", s.runs);
    assert!(s.pauses.is_empty());
    let (r0, r1) = (s.runs[0], s.runs[1]);
    let t0 = sim.params.t0_ns;
    for r in &s.runs {
        assert!(r.end_s > r.start_s + 30.0, "{r:?}");
        assert_eq!(r.start_ns, t0 + (r.start_s * 1e9).round() as u64);
        assert_eq!(r.end_ns, t0 + (r.end_s * 1e9).round() as u64);
    }
    // The first run leaves after the first dock rest; each run fits its 90 s.
    assert!((r0.start_s - sim.params.rest_start_s).abs() < 0.01, "{r0:?}");
    // Each run fits its 90 s (the way home is estimated, so give it a few seconds); the second
    // run's 90 s start when it leaves the dock.
    assert!(r0.end_s <= 90.0 + 8.0, "{r0:?}");
    assert!(r1.end_s - r1.start_s > 45.0, "{r1:?}");
    assert!(s.duration_s <= r1.start_s + 90.0 + 8.0, "{r1:?} {}", s.duration_s);
    let gap = r1.start_s - r0.end_s;
    assert!((gap - 60.0).abs() < 0.01, "rest between runs {gap:.3} s");
    // Back on the dock at the end, resting the drawn end rest.
    assert!((s.duration_s - r1.end_s - sim.params.rest_end_s).abs() < 0.02);
    assert!(s.end_offset_m < 0.05 && s.passes >= 2);

    // Between the runs: on the dock (truth) and at rest (IMU).
    let (spread, _) = truth_spread(&sink.truth, r0.end_s + 1.0, r1.start_s);
    let far_between = sink
        .truth
        .iter()
        .filter(|p| p.0 >= r0.end_s && p.0 <= r1.start_s)
        .map(|p| p.1.hypot(p.2))
        .fold(0.0, f64::max);
    assert!(far_between < 0.05, "{far_between:.3} m from the dock between runs");
    assert!(spread < 1e-3, "moved {spread:.5} m on the dock");
    assert_imu_rest(&sink.imu, r0.end_s + 2.0, r1.start_s - 0.2, "between runs");
    // The first rest, the last rest, for comparison.
    assert_imu_rest(&sink.imu, 0.3, r0.start_s - 0.2, "before the first run");
    assert_imu_rest(&sink.imu, r1.end_s + 2.0, s.duration_s - 0.2, "after the last run");
    // Moving during each run.
    assert_moving(&sink.imu, &sink.truth, r0.start_s, r0.end_s, "run 1");
    assert_moving(&sink.imu, &sink.truth, r1.start_s, r1.end_s, "run 2");
}

#[test]
fn a_pause_mid_run_is_rest_away_from_the_dock_and_does_not_end_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("pause.mcap");
    let mut cfg = config(2);
    cfg.pauses = vec![Pause { at_s: 40.0, duration_s: 60.0 }];
    let s = run_one(&cfg, &path, &mut |_| {}).unwrap();
    assert_eq!(s.runs.len(), 1, "a pause must not end the run: {:?}", s.runs);
    assert_eq!(s.pauses.len(), 1);
    let (run, pz) = (s.runs[0], s.pauses[0]);
    // At 40 s this seed's robot is cleaning, more than a metre from the dock.
    assert!((40.0..40.01).contains(&pz.start_s), "{pz:?}");
    assert!((pz.end_s - pz.start_s - 60.0).abs() < 1e-9, "{pz:?}");
    assert!(run.start_s < pz.start_s && run.end_s > pz.end_s + 10.0, "{run:?} {pz:?}");
    // The pause lengthens the run's 90 s (the way home is estimated: a few seconds over).
    assert!(s.duration_s > 140.0 && s.duration_s <= 158.0, "{}", s.duration_s);

    // Read the recording back: truth, IMU and the run truth in the metadata.
    let r = Reader::open(&path).unwrap();
    let meta = r.metadata().unwrap();
    let sim = &meta["piggyback.sim"];
    let params: serde_json::Value = serde_json::from_str(&sim["params"]).unwrap();
    let t0 = params["t0_ns"].as_u64().unwrap();
    assert_eq!(params["pauses"][0]["at_s"], 40.0);
    let runs: serde_json::Value = serde_json::from_str(&sim["runs"]).unwrap();
    let pauses: serde_json::Value = serde_json::from_str(&sim["pauses"]).unwrap();
    assert_eq!(runs.as_array().unwrap().len(), 1);
    assert_eq!(runs[0]["start_ns"].as_u64().unwrap(), run.start_ns);
    assert_eq!(runs[0]["end_ns"].as_u64().unwrap(), run.end_ns);
    assert_eq!(pauses[0]["start_ns"].as_u64().unwrap(), pz.start_ns);
    assert_eq!(pauses[0]["end_ns"].as_u64().unwrap(), pz.end_ns);
    let (mut imu, mut truth): (Imu, Truth) = (Vec::new(), Vec::new());
    for m in r.messages().unwrap() {
        let m = m.unwrap();
        if &*m.topic == names::IMU.mcap {
            let v: pb::ImuSample = m.decode(r.path()).unwrap();
            let (a, g) = (v.acc.unwrap(), v.gyr.unwrap());
            // Phone clock: ≤ 20 ppm off true time, a few ms here.
            imu.push((
                (v.t_ns - t0) as f64 * 1e-9,
                Vector3::new(a.x, a.y, a.z),
                Vector3::new(g.x, g.y, g.z),
            ));
        } else if &*m.topic == names::TRUTH_ROBOT_POSE.mcap {
            let v: pb::Pose2D = m.decode(r.path()).unwrap();
            truth.push(((v.t_ns - t0) as f64 * 1e-9, v.x, v.y));
        }
    }

    // Truth: standing still for ≈ 60 s, well away from the dock (a turn in place next to the
    // pause also keeps the position, so allow a few seconds more).
    let rest = longest_rest_away(&truth, 0.5);
    assert!((57.0..=65.0).contains(&rest), "longest rest away from the dock {rest:.2} s");
    let (spread, near) = truth_spread(&truth, pz.start_s + 3.0, pz.end_s);
    assert!(spread < 1e-3, "moved {spread:.5} m during the pause");
    assert!(near > 0.5, "paused {near:.2} m from the dock");
    // IMU: the same kind of rest as on the dock (no vibration), moving before and after.
    let sd_pause = assert_imu_rest(&imu, pz.start_s + 3.0, pz.end_s - 0.3, "pause");
    let sd_dock = assert_imu_rest(&imu, 0.3, run.start_s - 0.2, "dock");
    assert!(
        sd_pause < 2.0 * sd_dock && sd_dock < 2.0 * sd_pause,
        "acc σ in the pause {sd_pause:.4} vs on the dock {sd_dock:.4}"
    );
    assert_moving(&imu, &truth, run.start_s, pz.start_s, "before the pause");
    assert_moving(&imu, &truth, pz.end_s, run.end_s, "after the pause");
}

#[test]
fn the_default_schedule_is_one_run_without_pauses() {
    let mut cfg = config(3);
    cfg.minutes = Some(0.5);
    // A pause asked for after the end never happens; a bad schedule is refused.
    cfg.pauses = vec![Pause { at_s: 1e6, duration_s: 5.0 }];
    let sim = Simulation::new(cfg.clone()).unwrap();
    let s = sim.run(&mut Collect::default(), &mut |_| {}).unwrap();
    assert_eq!(s.runs.len(), 1);
    assert!(s.pauses.is_empty());
    assert!((s.runs[0].start_s - sim.params.rest_start_s).abs() < 0.01);
    assert!((s.duration_s - s.runs[0].end_s - sim.params.rest_end_s).abs() < 0.02);
    let mut bad = cfg.clone();
    bad.runs = 0;
    assert!(Simulation::new(bad).is_err());
    let mut bad = cfg;
    bad.pauses = vec![Pause { at_s: 10.0, duration_s: 0.0 }];
    assert!(Simulation::new(bad).is_err());
}
