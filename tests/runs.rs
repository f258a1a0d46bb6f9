//! Runs and loop closure end to end (issue 10), on simulator recordings made by the real binary:
//! a day of two cleaning runs gives two docked runs and two refined trajectories — the same
//! live (`run`) and offline (`replay`); a pause of a minute mid-run does not end the run; a
//! recording that stops before the robot is back ends its run as aborted and is not refined,
//! and the summary says so.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

mod common;

use std::path::Path;
use std::process::Command;

use common::*;
use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_recording::{Writer, WriterOptions};

/// `piggyback simulate` on a small shop, seed 2, no camera, with `extra` arguments.
fn simulate(out: &Path, extra: &[&str]) {
    simulate_seed(out, "2", extra);
}

fn simulate_seed(out: &Path, seed: &str, extra: &[&str]) {
    let o = Command::new(BIN)
        .args(["simulate", "--store", "small-shop", "--seed", seed, "--fps", "0", "-o"])
        .arg(out)
        .args(extra)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// `piggyback replay` with the built-in defaults; the summary.
fn replay(input: &Path, out: &Path) -> serde_json::Value {
    let o = Command::new(BIN)
        .arg("replay")
        .arg(input)
        .arg("--out")
        .arg(out)
        .current_dir(root())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    serde_json::from_slice(&std::fs::read(out.join("summary.json")).unwrap()).unwrap()
}

fn runs(summary: &serde_json::Value) -> Vec<serde_json::Value> {
    summary["runs"].as_array().unwrap().clone()
}

fn events(rec: &Path) -> Vec<(String, i32, u64)> {
    decoded::<pb::RunEvent>(rec, names::CONTROL.mcap)
        .into_iter()
        .map(|e| (e.run_id, e.kind, e.t_ns))
        .collect()
}

#[test]
fn a_day_of_two_runs_gives_two_refined_trajectories_live_and_replayed() {
    let dir = tempfile::tempdir().unwrap();
    let day = dir.path().join("day.mcap");
    simulate(&day, &["--minutes", "1.5", "--runs", "2", "--dock-rest-between", "60"]);
    let s = replay(&day, &dir.path().join("r"));
    let rs = runs(&s);
    assert_eq!(rs.len(), 2, "{s:#}");
    for (k, r) in rs.iter().enumerate() {
        assert_eq!(r["kind"], "docked", "{r:#}");
        assert_eq!(r["loop_closure"], "refined", "{r:#}");
        let refined = dir.path().join("r").join(format!("trajectory_refined.run{}.tum", k + 1));
        let tum = std::fs::read_to_string(&refined).unwrap();
        assert!(tum.lines().count() > 300, "{}", refined.display());
        assert!(dir.path().join("r").join(format!("trajectory.run{}.tum", k + 1)).exists());
        // closure brings the end back to the start
        let (open, closed) =
            (r["end_gap_m"].as_f64().unwrap(), r["refined_end_gap_m"].as_f64().unwrap());
        assert!(closed < open, "run {k}: end gap {open} m → {closed} m");
    }
    assert_ne!(rs[0]["run_id"], rs[1]["run_id"]);
    // the first leaves the dock after the simulator's rest (5–20 s), the second after the
    // 60 s between runs
    let (s0, e0, s1) = (
        rs[0]["start_ns"].as_u64().unwrap(),
        rs[0]["end_ns"].as_u64().unwrap(),
        rs[1]["start_ns"].as_u64().unwrap(),
    );
    let between = (s1 - e0) as f64 * 1e-9;
    assert!((20.0..75.0).contains(&between), "{between} s between the runs");
    assert!(e0 > s0);

    // Live: the daemon on the same recording finds the same runs and refines them the same.
    let rec = dir.path().join("live.mcap");
    let o = Command::new(BIN)
        .args(["run", "--config", "config/default.toml", "--rate", "max", "--no-fleet"])
        .args(["--bus-prefix", &unique_prefix("runs")])
        .arg("--source")
        .arg(&day)
        .arg("--record")
        .arg(&rec)
        .current_dir(root())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let offline = dir.path().join("r/outputs.mcap");
    let live_events = events(&rec);
    assert_eq!(live_events.len(), 4, "{live_events:?}");
    assert_eq!(live_events, events(&offline));
    assert_eq!(
        raw(&rec, names::TRAJECTORY_REFINED.mcap),
        raw(&offline, names::TRAJECTORY_REFINED.mcap),
        "the refined trajectories live and replayed"
    );
    let refined: Vec<pb::Trajectory> = decoded(&rec, names::TRAJECTORY_REFINED.mcap);
    assert_eq!(refined.len(), 2);
    assert!(refined.iter().all(|t| t.refined && t.poses.iter().all(|p| p.frame_id == "map")));
    // Foxglove sees both paths
    assert_eq!(recorded(&rec, names::foxglove::TRAJECTORY_REFINED), 2);
    assert_eq!(recorded(&rec, names::foxglove::TRAJECTORY), 2);
}

#[test]
fn a_minute_of_rest_mid_run_does_not_end_the_run() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("pause.mcap");
    simulate(&rec, &["--minutes", "2", "--pause", "40:60"]);
    let s = replay(&rec, &dir.path().join("r"));
    let rs = runs(&s);
    assert_eq!(rs.len(), 1, "{s:#}");
    assert_eq!(rs[0]["kind"], "docked", "{s:#}");
    assert_eq!(rs[0]["loop_closure"], "refined");
}

#[test]
fn a_recording_that_stops_before_the_dock_is_aborted_and_not_refined() {
    let dir = tempfile::tempdir().unwrap();
    let full = dir.path().join("full.mcap");
    simulate(&full, &["--minutes", "2"]);
    // the first 70 s only: the robot is still out cleaning
    let cut = dir.path().join("cut.mcap");
    let imu: Vec<pb::ImuSample> = decoded(&full, names::IMU.mcap);
    let mut w = Writer::create(&cut, WriterOptions::default()).unwrap();
    for s in imu.iter().take(70 * 50) {
        w.write(names::IMU.mcap, s.t_ns, s).unwrap();
    }
    w.finish().unwrap();
    let out = dir.path().join("r");
    let s = replay(&cut, &out);
    let rs = runs(&s);
    assert_eq!(rs.len(), 1, "{s:#}");
    assert_eq!(rs[0]["kind"], "aborted", "{s:#}");
    let why = rs[0]["loop_closure"].as_str().unwrap();
    assert!(why.starts_with("skipped") && why.contains("not back at the dock"), "{why}");
    assert!(out.join("trajectory.tum").exists());
    assert!(!out.join("trajectory_refined.tum").exists());
}

/// Issue 24: a robot parked beside its dock facing another way (seed 6: 178° off) is at rest
/// near its start — the segmentation says docked — but its dock return fails the heading test:
/// nothing is applied, and the summary and the recording's `closure` say why with the numbers;
/// a robot stopped mid-store by an end command (recorded on `/control` by the simulator) ends
/// its run `ended` on replay, and its report says it was skipped.
#[test]
fn a_parked_robot_is_not_closed_and_an_end_command_is_honoured() {
    let dir = tempfile::tempdir().unwrap();
    let parked = dir.path().join("parked.mcap");
    simulate_seed(&parked, "6", &["--minutes", "3", "--end", "parked"]);
    let out = dir.path().join("p");
    let rs = runs(&replay(&parked, &out));
    assert_eq!(rs.len(), 1);
    assert_eq!(rs[0]["kind"], "docked", "{:#}", rs[0]);
    let c = &rs[0]["closure"];
    assert_eq!(c["decision"], "not-closed", "{c:#}");
    let heading = &c["tests"][1];
    assert_eq!(heading["name"], "heading");
    assert_eq!(heading["passed"], false);
    assert!(heading["value"].as_f64().unwrap().abs().to_degrees() > 150.0, "{heading:#}");
    let why = rs[0]["loop_closure"].as_str().unwrap();
    assert!(why.starts_with("not-closed: heading test: ") && why.contains("not applied"), "{why}");
    assert!(!out.join("trajectory_refined.tum").exists());
    let reports: Vec<pb::ClosureReport> = decoded(&out.join("outputs.mcap"), names::CLOSURE.mcap);
    assert_eq!(reports.len(), 1);
    assert_eq!(reports[0].reason, c["reason"].as_str().unwrap());

    let cmd = dir.path().join("cmd.mcap");
    simulate(&cmd, &["--minutes", "3", "--end", "end-command"]);
    let rs = runs(&replay(&cmd, &dir.path().join("c")));
    assert_eq!(rs.len(), 1);
    assert_eq!(
        (rs[0]["kind"].as_str(), rs[0]["reason"].as_str()),
        (Some("ended"), Some("end command"))
    );
    assert_eq!(rs[0]["closure"]["decision"], "skipped", "{:#}", rs[0]);
}

/// Issue 24: a phone whose gyro bias moves after the start (warming up) drifts the heading far
/// beyond the dock tests' drift model (1°/min); the orientation filter sees the new bias at the
/// end rest, the odometry's poses carry it, and the dock tests take the drift it predicts out:
/// the seated run is closed, and its report says by how much.
#[test]
fn a_warming_phones_drift_is_explained_by_the_rests_and_the_seated_run_is_closed() {
    let dir = tempfile::tempdir().unwrap();
    let warm = dir.path().join("warm.mcap");
    let extra = ["--minutes", "4", "--end", "seated", "--gyro-warmup-deg-per-min", "15"];
    simulate_seed(&warm, "3", &extra);
    let rs = runs(&replay(&warm, &dir.path().join("w")));
    assert_eq!(rs.len(), 1);
    assert_eq!(rs[0]["kind"], "docked", "{:#}", rs[0]);
    let c = &rs[0]["closure"];
    assert_eq!(c["decision"], "closed", "{c:#}");
    let reason = c["reason"].as_str().unwrap();
    let predicted: f64 = reason
        .split("taken out of every test: ")
        .nth(1)
        .and_then(|r| r.split('°').next())
        .and_then(|d| d.parse().ok())
        .unwrap_or_else(|| panic!("no predicted drift in {reason}"));
    // the end heading is beyond what the drift model alone accepts (3σ of 1°/min and the
    // dock's 2° over this run of under 5 minutes: at most 15.4°), the rests explain it, and
    // what is left after the predicted drift is small
    let left = c["tests"][1]["value"].as_f64().unwrap().to_degrees();
    assert!((left + predicted).abs() > 16.0, "{reason}");
    assert!(left.abs() < 8.0, "{reason}");
}

#[test]
fn an_end_command_over_zenoh_ends_the_run_and_is_on_the_fleet() {
    use zenoh::Wait;
    let dir = tempfile::tempdir().unwrap();
    let port = free_port();
    let model = root().join("models/velocity-heading.onnx");
    let stages = format!(
        "[[stages]]\nname = \"odometry\"\nkind = \"rae-odometry\"\nmode = \"thread\"\n[stages.config]\nmodel = \"{}\"\n",
        model.display()
    );
    let cfg = write_config_with(
        dir.path(),
        "endcmd",
        &root().join("data/demo.mcap"),
        "10",
        Some(port),
        20000,
        &stages,
    );
    let mut daemon = spawn_daemon(&cfg, dir.path());
    // a monitor on loopback: subscribes to the run events, then ends the run
    let mut z = zenoh::Config::default();
    z.insert_json5("mode", "\"client\"").unwrap();
    z.insert_json5("connect/endpoints", &format!("[\"tcp/127.0.0.1:{port}\"]")).unwrap();
    z.insert_json5("scouting/multicast/enabled", "false").unwrap();
    let session = (0..100)
        .find_map(|_| {
            std::thread::sleep(std::time::Duration::from_millis(100));
            zenoh::open(z.clone()).wait().ok()
        })
        .expect("the daemon's zenoh peer on loopback");
    let events = session.declare_subscriber("piggyback/test-store/r1/event").wait().unwrap();
    // the run starts 14 s into the demo (1.4 s at rate 10): wait for its start on the fleet
    let started = events.recv_timeout(std::time::Duration::from_secs(60)).unwrap().unwrap();
    let ev =
        <pb::RunEvent as prost::Message>::decode(started.payload().to_bytes().as_ref()).unwrap();
    assert_eq!(ev.kind(), pb::run_event::Kind::Started, "{ev:?}");
    std::thread::sleep(std::time::Duration::from_secs(2));
    session.put("piggyback/test-store/r1/cmd/end", "operator: done for today").wait().unwrap();
    let ended = events.recv_timeout(std::time::Duration::from_secs(30)).unwrap().unwrap();
    let end =
        <pb::RunEvent as prost::Message>::decode(ended.payload().to_bytes().as_ref()).unwrap();
    assert_eq!(end.run_id, ev.run_id);
    assert_eq!(end.kind(), pb::run_event::Kind::Ended, "{end:?}");
    assert_eq!(end.reason, piggyback_sdk::runs::END_COMMAND);
    let status = wait_exit(&mut daemon, std::time::Duration::from_secs(120));
    assert!(status.success());
    session.close().wait().unwrap();
    // recorded: the run ended by the command long before the recording did, not docked
    let rec = dir.path().join("rec.mcap");
    let recorded_events: Vec<pb::RunEvent> = decoded(&rec, names::CONTROL.mcap);
    assert_eq!(recorded_events.len(), 2, "{recorded_events:?}");
    assert_eq!(recorded_events[1], end);
    let last_imu = decoded::<pb::ImuSample>(&rec, names::IMU.mcap).last().unwrap().t_ns;
    assert!(last_imu > end.t_ns + 60_000_000_000, "the run ended mid-recording");
    // a replay of the recording honours the recorded command: the same run, the same end
    let s = replay(&rec, &dir.path().join("r"));
    let rs = runs(&s);
    assert_eq!(rs.len(), 1, "{s:#}");
    assert_eq!(rs[0]["end_ns"].as_u64().unwrap(), end.t_ns);
    assert_eq!(rs[0]["kind"], "ended");
}

/// The odometry's mount-yaw estimate (in `summary.json`'s stage figures) recovers the phone's
/// mount on the robot within 1°: mounts from −20° to +20° on the same robot and store (measured
/// here: at most 0.22° off; on the README's 20 held-out test runs 0.20° RMS, at most 0.39°).
#[test]
fn the_mount_yaw_estimate_follows_the_phone_mount() {
    let dir = tempfile::tempdir().unwrap();
    let mut estimates = Vec::new();
    let mounts = [-20.0f64, -10.0, 0.0, 10.0, 20.0];
    for mount in mounts {
        let rec = dir.path().join(format!("mount{mount}.mcap"));
        simulate(&rec, &["--minutes", "8", "--mount-yaw-deg", &mount.to_string()]);
        let summary = replay(&rec, &dir.path().join(format!("out{mount}")));
        let stages = summary["stages"].as_array().unwrap();
        // each stage under its own kind (the replay runs them in the order of their data)
        for s in stages {
            let kind = match s["name"].as_str() {
                Some("odometry") => "rae-odometry",
                Some("capture") => "capture-trigger",
                Some("loop-closure") => "loop-closure",
                Some("mapping") => "mapping",
                _ => continue,
            };
            assert_eq!(s["kind"], kind, "{s}");
        }
        let odometry = stages.iter().find(|s| s["kind"] == "rae-odometry").unwrap();
        let f = &odometry["figures"];
        let (est, sigma) = (
            f["mount_yaw_estimate_deg"].as_f64().unwrap(),
            f["mount_yaw_sigma_deg"].as_f64().unwrap(),
        );
        println!("mount {mount}°: estimate {est:.2}° ± {sigma:.2}°, {}", f);
        assert!((est - mount).abs() < 1.0, "mount {mount}°: estimate {est}°");
        // the estimate is in use: its standard deviation is below the 1° it needs
        assert!(sigma > 0.0 && sigma < 1.0, "{sigma}");
        assert_eq!(f["mount_yaw_deg"].as_f64().unwrap(), est);
        estimates.push(est);
    }
    // the estimates are as far apart as the mounts
    assert!((estimates[4] - estimates[0] - 40.0).abs() < 1.0, "{estimates:?}");
}

/// The heading prior, end to end (`piggyback eval --heading-prior`) on two recordings of the
/// same robot and store: cleaning in lanes it corrects the heading (RMS against the truth
/// drops), and on a random-bounce robot it stays quiet — its row is the open row, to the bit.
/// (Position is not asserted: on this lane run RTE-metric moves 0.88 → 0.92 m, as on some of
/// the README's held-out runs, where the prior is therefore off by default.)
#[test]
fn the_heading_prior_corrects_lanes_and_stays_quiet_on_a_bounce_robot() {
    let dir = tempfile::tempdir().unwrap();
    let (lanes, bounce) = (dir.path().join("lanes.mcap"), dir.path().join("bounce.mcap"));
    simulate(&lanes, &["--minutes", "10"]);
    simulate(&bounce, &["--minutes", "10", "--pattern", "bounce"]);
    let json = dir.path().join("eval.json");
    let o = Command::new(BIN)
        .arg("eval")
        .args([&lanes, &bounce])
        .args(["--config", "config/default.toml", "--model", "models/velocity-hacf.onnx"])
        .args(["--heading-model", "models/velocity-heading.onnx", "--heading-only"])
        .args(["--heading-prior", "--no-loop-closure", "--grid", "1.0", "--json"])
        .arg(&json)
        .current_dir(root())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let open = "Heading-frame network (K=1)";
    let prior = "Heading-frame network (K=1) + heading prior";
    // a row of the report's `section` ([recording, row, value...]) for one recording
    let find = |section: &str, rec: &Path, row: &str| {
        report[section]
            .as_array()
            .unwrap()
            .iter()
            .find(|r| r[0].as_str() == rec.to_str() && r[1].as_str() == Some(row))
            .unwrap_or_else(|| panic!("no {section} row {row} for {}", rec.display()))
            .clone()
    };
    let heading_rms = |rec: &Path, row: &str| find("heading", rec, row)[2].as_f64().unwrap();
    let metrics = |rec: &Path, row: &str| find("runs", rec, row)[2].clone();
    let (before, after) = (heading_rms(&lanes, open), heading_rms(&lanes, prior));
    println!("lanes: heading RMS {before:.2}° → {after:.2}°");
    assert!(after < 0.8 * before, "lanes: heading RMS {before}° → {after}°");
    assert_eq!(heading_rms(&bounce, open), heading_rms(&bounce, prior), "bounce: the prior fired");
    assert_eq!(metrics(&bounce, open), metrics(&bounce, prior));
}
