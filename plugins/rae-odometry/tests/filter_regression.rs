//! The odometry filter with its heading state, every new measurement switched off (no
//! non-holonomic constraint, no zero-velocity or zero-yaw-rate update at rest, no heading prior,
//! the mount yaw taken as zero) and the orientation filter's rest thresholds as they were,
//! reproduces the trajectory the four-state filter gave before the heading state existed: the
//! shipped heading-frame network on the bundled recording, saved as a golden file
//! (`fixtures/demo-heading-4state.txt`: `t_ns x y yaw` per pose, written by the code before the
//! change; `PIGGYBACK_WRITE_GOLDEN=1` rewrites it).
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use std::path::PathBuf;

use piggyback_rae_odometry::config::OdometryConfig;
use piggyback_rae_odometry::replay::run_odometry;

fn root() -> PathBuf {
    PathBuf::from(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}

/// Today's behaviour, spelled out: the settings every new default must be switched back from.
fn before_the_heading_state() -> OdometryConfig {
    let mut cfg = OdometryConfig {
        model: Some(root().join("models/velocity-heading.onnx")),
        ..OdometryConfig::default()
    };
    cfg.preprocess.orientation.rest_th_acc = 0.5;
    cfg.preprocess.orientation.rest_th_gyr = 2.0;
    cfg.mount.estimate = false;
    cfg.constraints = Default::default();
    cfg.heading_prior.enabled = false;
    cfg
}

#[test]
fn the_filter_with_a_heading_state_and_every_new_measurement_off_reproduces_the_golden_run() {
    let cfg = before_the_heading_state();
    assert!(!cfg.heading_state());
    let run = run_odometry(&root().join("data/demo.mcap"), &cfg, "demo", &mut |_| {}).unwrap();
    let golden = PathBuf::from(concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/fixtures/demo-heading-4state.txt"
    ));
    if std::env::var_os("PIGGYBACK_WRITE_GOLDEN").is_some() {
        let text: String = run
            .poses
            .iter()
            .map(|p| format!("{} {:?} {:?} {:?}\n", p.t_ns, p.x, p.y, p.yaw))
            .collect();
        std::fs::write(&golden, text).unwrap();
    }
    let text = std::fs::read_to_string(&golden).unwrap();
    let want: Vec<[f64; 4]> = text
        .lines()
        .map(|l| {
            let v: Vec<f64> = l.split(' ').map(|s| s.parse().unwrap()).collect();
            [v[0], v[1], v[2], v[3]]
        })
        .collect();
    assert!(want.len() > 1000, "{} poses in the golden file", want.len());
    // The bundled demo was regenerated once since (issue 24: the simulator now applies the
    // drawn docking yaw, a turn on the spot after backing onto the dock, 24 s before the end
    // of the recording); every sample before that turn is the same, so the poses up to 40 s
    // before the golden run's end are compared.
    let until = want[want.len() - 1][0] - 40e9;
    let want: Vec<[f64; 4]> = want.into_iter().filter(|w| w[0] <= until).collect();
    assert!(run.poses.len() >= want.len() && want.len() > 1000);
    let mut worst = 0.0f64;
    for (p, w) in run.poses.iter().zip(&want) {
        assert_eq!(p.t_ns as f64, w[0]);
        let yaw = piggyback_proto::geometry::wrap_angle(p.yaw - w[3]).abs();
        worst = worst.max((p.x - w[1]).abs()).max((p.y - w[2]).abs()).max(yaw);
    }
    // (not bit for bit: the network's kernels may differ between CPUs by float rounding)
    assert!(worst < 1e-5, "largest difference {worst} (m or rad)");
    // and with the heading block carried (the prior on, but never confident enough to measure
    // on this short run), the positions do not move either
    let mut carried = cfg.clone();
    carried.heading_prior.enabled = true;
    carried.heading_prior.min_segments = usize::MAX;
    assert!(carried.heading_state());
    let run = run_odometry(&root().join("data/demo.mcap"), &carried, "demo", &mut |_| {}).unwrap();
    assert!(run.poses.len() >= want.len());
    for (p, w) in run.poses.iter().zip(&want) {
        assert!((p.x - w[1]).abs() < 1e-5 && (p.y - w[2]).abs() < 1e-5, "{p:?} vs {w:?}");
    }
}
