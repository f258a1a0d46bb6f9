#![allow(clippy::unwrap_used, clippy::expect_used)]
//! The speedometer under the SDK's replay engine, in process (the same driver, clock and ticks
//! as live), and its executable started without a supervisor.

use std::process::Command;

use piggyback_proto::{names, pb};
use piggyback_sdk::input::Input;
use piggyback_sdk::replay::{Pipeline, ReplayOutput, RunSpec};
use piggyback_sdk::runner::{EXIT_PARKED, env};
use piggyback_stage_example::{NAME, SPEED, build};
use prost::Message;

const S: u64 = 1_000_000_000;
/// Run start: 1000 s, on the tick grid.
const T0_NS: u64 = 1000 * S;
/// Poses at 10 Hz.
const DT_NS: u64 = 100_000_000;
/// 10 s driving, then 2 s at rest.
const MOVING: u64 = 100;
const STOPPED: u64 = 20;
const SPEED_MPS: f64 = 0.3;
/// Heading of the straight line (not along an axis, so both coordinates move).
const YAW: f64 = 0.5;

/// Poses of the drive, starting at `t0_ns`.
fn drive(t0_ns: u64) -> Vec<Input> {
    (0..=MOVING + STOPPED)
        .map(|k| {
            let t_ns = t0_ns + k * DT_NS;
            let d = SPEED_MPS * (k.min(MOVING) * DT_NS) as f64 * 1e-9;
            let pose = pb::Pose2D {
                t_ns,
                x: 1.0 + d * YAW.cos(),
                y: -2.0 + d * YAW.sin(),
                yaw: YAW,
                covariance: vec![],
                frame_id: "odom".into(),
                yaw_rate_bias: None,
            };
            Input::Output { stream: &names::POSE, t_ns, seq: 0, data: pose.encode_to_vec() }
        })
        .collect()
}

fn replay(config: &str, inputs: Vec<Input>) -> (ReplayOutput, Vec<pb::Velocity2D>) {
    let stage = build(&config.parse().unwrap()).unwrap();
    let mut p = Pipeline::new(vec![(NAME.to_string(), stage)]).unwrap();
    let out = p.run_inputs(&RunSpec::new("run-1"), inputs).unwrap();
    assert_eq!(out.stage_errors, vec![(NAME.to_string(), 0, String::new())]);
    assert!(out.published.iter().all(|c| c.stage == NAME && c.message.stream.name == SPEED.name));
    let speeds: Vec<pb::Velocity2D> = out.decoded(&SPEED).unwrap();
    for (c, v) in out.published.iter().zip(&speeds) {
        assert_eq!(c.message.t_ns, v.t_ns);
        assert_eq!(v.vy, 0.0);
        assert!(v.covariance.iter().all(|c| *c == 0.0));
        assert_eq!(v.frame_id, "base_link");
    }
    (out, speeds)
}

fn times(speeds: &[pb::Velocity2D]) -> Vec<u64> {
    speeds.iter().map(|v| v.t_ns).collect()
}

#[test]
fn one_speed_per_window_on_the_tick_grid() {
    let (_, speeds) = replay("", drive(T0_NS));
    // Ticks at 1001 s ... 1012 s (the last pose, at 1012 s, crosses the last one).
    let expected: Vec<u64> = (1..=12).map(|i| T0_NS + i * S).collect();
    assert_eq!(times(&speeds), expected);
    for v in &speeds[..10] {
        assert!((v.vx - SPEED_MPS).abs() < 1e-6, "moving: {v:?}");
    }
    // The window after the stop holds the last 0.1 s of motion (the pose at 1010 s).
    assert!((speeds[10].vx - SPEED_MPS * 0.1).abs() < 1e-6, "{:?}", speeds[10]);
    assert!(speeds[11].vx.abs() < 1e-6, "stopped: {:?}", speeds[11]);
}

#[test]
fn a_longer_window_ticks_less_often() {
    let (_, speeds) = replay("window_s = 2", drive(T0_NS));
    let expected: Vec<u64> = (1..=6).map(|i| T0_NS + 2 * i * S).collect();
    assert_eq!(times(&speeds), expected);
    for v in &speeds[..5] {
        assert!((v.vx - SPEED_MPS).abs() < 1e-6, "moving: {v:?}");
    }
    assert!((speeds[5].vx - SPEED_MPS * 0.1 / 2.0).abs() < 1e-6, "{:?}", speeds[5]);
}

#[test]
fn a_run_starting_between_ticks_still_reads_the_speed() {
    // The first window covers only 0.55 s of poses: the speed is over the time covered.
    let (_, speeds) = replay("window_s = 1.0", drive(T0_NS + 450_000_000));
    assert_eq!(speeds.len(), 12);
    assert_eq!(speeds[0].t_ns, T0_NS + S);
    assert!(speeds.iter().all(|v| v.t_ns % S == 0));
    for v in &speeds[..10] {
        assert!((v.vx - SPEED_MPS).abs() < 1e-6, "moving: {v:?}");
    }
    assert!(speeds[11].vx.abs() < 1e-6, "stopped: {:?}", speeds[11]);
}

#[test]
fn a_new_run_starts_a_new_window() {
    // Two runs through the same stage: the second one's first window does not reach back to
    // the first run's last pose, 100 m away.
    let stage = build(&toml::Table::new()).unwrap();
    let mut p = Pipeline::new(vec![(NAME.to_string(), stage)]).unwrap();
    p.run_inputs(&RunSpec::new("run-1"), drive(T0_NS)).unwrap();
    let far = pb::Pose2D { t_ns: T0_NS + 20 * S, x: 100.0, ..Default::default() };
    let mut second = vec![Input::Output {
        stream: &names::POSE,
        t_ns: T0_NS + 20 * S,
        seq: 0,
        data: far.encode_to_vec(),
    }];
    second.extend(drive(T0_NS + 21 * S));
    let out = p.run_inputs(&RunSpec::new("run-2"), second).unwrap();
    let speeds: Vec<pb::Velocity2D> = out.decoded(&SPEED).unwrap();
    assert_eq!(speeds[0].t_ns, T0_NS + 21 * S);
    // Between 1020 s and 1021 s the only pose is the far one: no path, no speed.
    assert_eq!(speeds[0].vx, 0.0);
}

#[test]
fn a_bad_pose_is_rejected_and_the_stage_goes_on() {
    let mut inputs = drive(T0_NS);
    inputs.insert(
        5,
        Input::Output {
            stream: &names::POSE,
            t_ns: T0_NS + 450_000_000,
            seq: 0,
            data: vec![0xff; 3],
        },
    );
    let stage = build(&toml::Table::new()).unwrap();
    let mut p = Pipeline::new(vec![(NAME.to_string(), stage)]).unwrap();
    let out = p.run_inputs(&RunSpec::new("run-1"), inputs).unwrap();
    let (_, rejected, last) = &out.stage_errors[0];
    assert_eq!(*rejected, 1);
    assert!(last.contains("not a piggyback.v1.Pose2D"), "{last}");
    assert_eq!(out.decoded::<pb::Velocity2D>(&SPEED).unwrap().len(), 12);
}

#[test]
fn a_bad_config_is_refused_naming_the_key() {
    for (config, key) in [
        ("window_s = 0", "window_s"),
        ("window_s = 0.0", "window_s"),
        ("window_s = -1", "window_s"),
        ("window_s = \"x\"", "window_s"),
        ("window_s = nan", "window_s"),
        ("window_s = inf", "window_s"),
        ("window_s = 1e30", "window_s"),
        ("window = 1.0", "window"),
        ("window_s = 1.0\nspeed_limit = 2.0", "speed_limit"),
    ] {
        let table: toml::Table = config.parse().unwrap();
        let e = build(&table).err().unwrap_or_else(|| panic!("{config:?} was accepted"));
        let text = piggyback_sdk::error_chain(e.as_ref());
        assert!(text.contains(key) && !text.contains('\n'), "{config:?}: {text}");
    }
    assert!(build(&"window_s = 0.25".parse().unwrap()).is_ok());
}

fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_piggyback-stage-example"));
    for var in [env::NAME, env::CONFIG, env::HISTORY, env::LOG_FORMAT, "RUST_LOG"] {
        c.env_remove(var);
    }
    c
}

#[test]
fn the_executable_needs_its_supervisor() {
    let out = bin().output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains("PIGGYBACK_STAGE_NAME"), "{stderr}");

    let out = bin().env(env::LOG_FORMAT, "json").output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    let line = stderr.lines().find(|l| l.contains("PIGGYBACK_STAGE_NAME")).expect("no log line");
    assert!(line.starts_with('{') && line.contains("\"level\":\"ERROR\""), "{line}");
}

#[test]
fn the_executable_parks_on_a_bad_config() {
    // The supervisor's hand-over with a bad `[stages.config]`: refused before the bus is
    // opened, with the parked status (the supervisor does not restart it).
    let path = std::path::Path::new(env!("CARGO_TARGET_TMPDIR")).join("stage-example-bad.toml");
    std::fs::write(
        &path,
        "[[stages]]\nname = \"speed\"\nkind = \"external\"\n\
         command = \"target/debug/piggyback-stage-example\"\n\
         [stages.config]\nwindow_s = -1.0\n",
    )
    .unwrap();
    let out = bin().env(env::NAME, "speed").env(env::CONFIG, &path).output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(EXIT_PARKED), "{stderr}");
    assert!(stderr.contains("window_s"), "{stderr}");
}
