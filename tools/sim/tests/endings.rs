//! How a run ends (`--end`): seated with the drawn docking yaw applied, parked away from the
//! dock facing another way, stopped mid-store by a recorded end command, docked on the second
//! try — each checked in the truth (`/truth/robot_pose`, `world` = the robot's start pose on the
//! dock) and, for the end command, on `/control`.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a panic is the failure report

use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_recording::{Reader, Writer, read_topic};
use piggyback_sim::sim::CameraConfig;
use piggyback_sim::{EndingSpec, RunEnding, SimConfig, Simulation, simulate, store};

struct Ended {
    /// Last true pose (x, y, yaw) in `world`.
    end: (f64, f64, f64),
    /// What the run drew.
    params: piggyback_sim::RunParams,
    /// The `/control` events written.
    control: Vec<pb::RunEvent>,
    /// Every true pose (x, y, yaw), 50 Hz.
    truth: Vec<(f64, f64, f64)>,
}

fn run(ending: RunEnding, seed: u64) -> Ended {
    let mut c = SimConfig::new(store::builtin("small-shop").unwrap(), seed);
    c.minutes = Some(2.0);
    c.camera = CameraConfig { fps: 0, ..CameraConfig::default() };
    c.foxglove_truth = false;
    c.ending = EndingSpec::Kind(ending);
    let params = Simulation::new(c.clone()).unwrap().params;
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("run.mcap");
    let mut w = Writer::create(&path, Default::default()).unwrap();
    simulate(&c, &mut w, &mut |_| {}).unwrap();
    w.finish().unwrap();
    let truth: Vec<(f64, f64, f64)> = read_topic::<pb::Pose2D>(&path, names::TRUTH_ROBOT_POSE.mcap)
        .unwrap()
        .iter()
        .map(|p| (p.x, p.y, p.yaw))
        .collect();
    let control = read_topic::<pb::RunEvent>(&path, names::CONTROL.mcap).unwrap();
    let meta = Reader::open(&path).unwrap().metadata().unwrap();
    assert!(
        meta["piggyback.sim"]["params"].contains(&format!("\"kind\":\"{}\"", ending.as_str())),
        "{}",
        meta["piggyback.sim"]["params"]
    );
    Ended { end: *truth.last().unwrap(), params, control, truth }
}

#[test]
fn seated_runs_end_on_the_dock_with_the_drawn_docking_yaw() {
    for seed in [1, 2, 3] {
        let e = run(RunEnding::Seated, seed);
        let (x, y, yaw) = e.end;
        let want = e.params.dock_error[1];
        assert!(x.hypot(y) < 0.03, "seed {seed}: {:.3} m from the dock", x.hypot(y));
        // the turn on the spot stops within its 0.6° tolerance
        assert!((yaw - want).abs() < 0.7f64.to_radians(), "seed {seed}: {yaw} vs {want}");
        assert!(e.control.is_empty());
    }
}

#[test]
fn parked_runs_end_away_from_the_dock_facing_as_drawn() {
    for seed in [1, 2, 3] {
        let e = run(RunEnding::Parked, seed);
        let (x, y, yaw) = e.end;
        let d = x.hypot(y);
        assert!((0.29..=1.51).contains(&d), "seed {seed}: parked {d:.2} m from the dock");
        let want = e.params.ending.parked_yaw_deg.to_radians();
        let off = piggyback_proto::geometry::wrap_angle(yaw - want);
        assert!(off.abs() < 0.7f64.to_radians(), "seed {seed}: heading {yaw} vs {want}");
        assert!(e.control.is_empty());
    }
}

#[test]
fn an_end_command_stops_the_robot_mid_store_and_is_recorded() {
    let e = run(RunEnding::EndCommand, 4);
    let (x, y, _) = e.end;
    assert!(x.hypot(y) > 0.5, "stopped {:.2} m from the dock", x.hypot(y));
    assert_eq!(e.control.len(), 1, "{:?}", e.control);
    let ev = &e.control[0];
    assert_eq!(ev.kind(), pb::run_event::Kind::Ended);
    assert_eq!(ev.reason, names::END_COMMAND);
    // the robot stands still from a few seconds before the command to the end
    let n = e.truth.len();
    let still = &e.truth[n - 10 * 8..];
    assert!(still.iter().all(|p| (p.0 - x).hypot(p.1 - y) < 0.01));
}

#[test]
fn a_retry_backs_on_twice_and_ends_seated() {
    let e = run(RunEnding::Retry, 5);
    let (x, y, _) = e.end;
    assert!(x.hypot(y) < 0.03, "{:.3} m from the dock", x.hypot(y));
    // on the way: close to the dock (the first try, 12 cm short), out past 0.4 m again, back
    let n = e.truth.len();
    let near = |p: &(f64, f64, f64)| p.0.hypot(p.1);
    let last_far = e.truth.iter().rposition(|p| near(p) > 0.4).unwrap();
    let first_try = e.truth[..last_far].iter().rposition(|p| near(p) < 0.2);
    assert!(first_try.is_some(), "no first try within 0.2 m before the last approach ({n} poses)");
}
