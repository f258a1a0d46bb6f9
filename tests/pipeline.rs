//! End-to-end tests of the one pipeline (issue 9): the live daemon and `replay` give the same
//! outputs on a defective recording; a SIGKILLed odometry process continues its trajectory; a
//! third-party stage executable runs under the supervisor; every command follows one
//! exit-status table.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a panic is the failure report

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use common::*;
use piggyback_proto::geometry::{Pose, interpolate};
use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_recording::{Reader, Writer, WriterOptions};

/// The first `n` IMU samples of the bundled demo, with its truth.
fn demo_imu(n: usize) -> (Vec<pb::ImuSample>, Vec<pb::Pose2D>) {
    let demo = root().join("data/demo.mcap");
    let imu: Vec<pb::ImuSample> = decoded(&demo, names::IMU.mcap);
    let truth: Vec<pb::Pose2D> = decoded(&demo, names::TRUTH_ROBOT_POSE.mcap);
    (imu.into_iter().take(n).collect(), truth)
}

/// A daemon config running the shipped odometry (a process) on `src`; `extra` goes into its
/// `[stages.config]` (and may add stages after it).
/// The odometry as a process with the shipped heading model, then `extra`.
fn odometry_stages(extra: &str) -> String {
    let model = root().join("models/velocity-heading.onnx");
    format!(
        "[[stages]]\nname = \"odometry\"\nkind = \"rae-odometry\"\nmode = \"process\"\n[stages.config]\nmodel = \"{}\"\n{extra}",
        model.display()
    )
}

fn odometry_config(dir: &Path, tag: &str, src: &Path, rate: &str, extra: &str) -> PathBuf {
    write_config_with(dir, tag, src, rate, None, 20000, &odometry_stages(extra))
}

fn run_daemon(cfg: &Path, dir: &Path) -> String {
    let out =
        Command::new(BIN).args(["run", "--config"]).arg(cfg).current_dir(dir).output().unwrap();
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "{}: {err}", out.status);
    err
}

/// The default config's stages, their paths under the repo (models) and `dir` (outputs).
fn default_stages(dir: &Path) -> String {
    let default = std::fs::read_to_string(root().join("config/default.toml")).unwrap();
    default[default.find("[[stages]]").unwrap()..]
        .replace("\"models/", &format!("\"{}/models/", root().display()))
        .replace("\"out/", &format!("\"{}/out/", dir.display()))
}

/// `stages` with a perception stage before the mapping stage (`config`: the body of its
/// `[stages.config]`), and the mapping stage reading its answers: names and / or depth
/// `"perceived"`.
fn with_perception(stages: &str, config: &str, names: bool, depth: bool) -> String {
    let mapping = "[[stages]]\nname = \"mapping\"";
    assert!(stages.contains(mapping), "no mapping stage in {stages}");
    let mut s = stages.replacen(
        mapping,
        &format!(
            "[[stages]]\nname = \"perception\"\nkind = \"perception\"\nmode = \"thread\"\n[stages.config]\n{config}\n\n{mapping}"
        ),
        1,
    );
    if names {
        s = s.replace("names = \"recorded\"", "names = \"perceived\"");
    }
    if depth {
        s = s.replace("depth = \"recorded\"", "depth = \"perceived\"");
    }
    s
}

/// The perception stage's captioner at a local server, its queue in `queue` (`[captioner]`).
fn captioner_at(addr: impl std::fmt::Display, queue: &Path) -> String {
    format!(
        "[stages.config.captioner]\nendpoint = \"http://{addr}/v1/chat/completions\"\nmodel = \"recording\"\nqueue_dir = \"{}\"\napi_key_env = \"PIGGYBACK_NO_KEY_IN_TESTS\"\n",
        queue.display()
    )
}

/// The perception stage's depth from the generated stand-in model (`[depth_anything]`).
fn depth_model(extra: &str) -> String {
    format!(
        "[stages.config.depth_anything]\nmodel = \"{}\"\n{extra}",
        root().join("models/test/depth-tiny.onnx").display()
    )
}

/// Every stage output of `replayed` (`replay`'s outputs.mcap) is in the live recording, byte
/// for byte, message for message; returns the topics and their message counts.
fn assert_same_outputs(live: &Path, replayed: &Path) -> Vec<(String, usize)> {
    let mut topics: Vec<String> = Reader::open(replayed)
        .unwrap()
        .messages()
        .unwrap()
        .map(|m| m.unwrap().topic.to_string())
        .collect();
    topics.sort();
    topics.dedup();
    let mut counts = Vec::new();
    // in log-time order (ties in file order): a Foxglove mirror fed by two streams (`/tf`:
    // `map → odom` at a run's start from the run events, `odom → base_link` from the poses)
    // is written live in the order the recorder drains its subscriptions, which can put a
    // run's first pose before its start event in the file
    let timed = |path: &Path, topic: &str| {
        let r = Reader::open(path).unwrap();
        let mut m: Vec<(u64, Vec<u8>)> = r
            .messages()
            .unwrap()
            .map(Result::unwrap)
            .filter(|m| &*m.topic == topic)
            .map(|m| (m.log_time_ns, m.data))
            .collect();
        m.sort_by_key(|(t, _)| *t);
        m.into_iter().map(|(_, d)| d).collect::<Vec<_>>()
    };
    for topic in topics {
        let (a, b) = (timed(live, &topic), timed(replayed, &topic));
        assert_eq!(a.len(), b.len(), "{topic}: live {} vs replay {} messages", a.len(), b.len());
        let first_diff = a.iter().zip(&b).position(|(x, y)| x != y);
        assert_eq!(first_diff, None, "{topic}: live and replay differ (bytes)");
        counts.push((topic, a.len()));
    }
    counts
}

fn replay_with(src: &Path, cfg: &Path, out: &Path, dir: &Path) {
    let o = Command::new(BIN)
        .arg("replay")
        .arg(src)
        .arg("--out")
        .arg(out)
        .arg("--config")
        .arg(cfg)
        .current_dir(dir)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

/// Issue 27: one scheduler. The default pipeline — the odometry as a process, the loop
/// closure, the capture trigger (frames and poses) and the mapping stage (captures, the
/// camera's side channels and the loop-closed trajectory) as threads — gives the same bytes
/// live and replayed for every stage output, though live the odometry lags the frames
/// (played as fast as the stages take them) and each stage merges its inputs as they come;
/// and so does `replay` of the daemon's own recording of the run.
#[test]
fn live_and_replay_give_the_same_bytes_for_every_stage_on_the_demo() {
    let dir = tempfile::tempdir().unwrap();
    let demo = root().join("data/demo.mcap");
    let stages = default_stages(dir.path());
    let cfg = write_config_with(dir.path(), "same", &demo, "max", None, 20000, &stages);
    run_daemon(&cfg, dir.path());
    let out = dir.path().join("replayed");
    replay_with(&demo, &cfg, &out, dir.path());
    let rec = dir.path().join("rec.mcap");
    let counts = assert_same_outputs(&rec, &out.join("outputs.mcap"));
    // and the daemon's own recording replays to the same bytes (the recorder writes each
    // topic's queue in turn: the reader puts them back in log-time order)
    let again = dir.path().join("again");
    replay_with(&rec, &cfg, &again, dir.path());
    assert_eq!(assert_same_outputs(&rec, &again.join("outputs.mcap")), counts);
    let n = |t: &str| counts.iter().find(|(x, _)| x == t).map_or(0, |(_, n)| *n);
    assert!(n(names::POSE.mcap) > 1000, "{counts:?}");
    assert!(n(names::CAPTURE.mcap) > 20, "{counts:?}");
    assert_eq!(n(names::TRAJECTORY_REFINED.mcap), 1, "{counts:?}");
    assert!(n(names::MAP.mcap) >= 2, "the run's end map and the loop-closed one: {counts:?}");
    assert_declared_rates(&rec);
}

/// Issue 25: with the products as landmarks of the loop closure's graph (the stage reads the
/// captures and the recording's names and depth too), live and replay still give the same bytes
/// for every stage output, and the run report counts the landmarks.
#[test]
fn live_and_replay_give_the_same_bytes_with_products_as_landmarks() {
    let dir = tempfile::tempdir().unwrap();
    let demo = root().join("data/demo.mcap");
    // the default config's loop closure has them
    let stages = default_stages(dir.path());
    let parsed: toml::Table = toml::from_str(&stages).unwrap();
    let lc = parsed["stages"]
        .as_array()
        .unwrap()
        .iter()
        .find(|s| s["kind"].as_str() == Some("loop-closure"));
    assert_eq!(lc.unwrap()["config"]["landmarks"]["enabled"].as_bool(), Some(true), "{stages}");
    let cfg = write_config_with(dir.path(), "landmarks", &demo, "max", None, 20000, &stages);
    run_daemon(&cfg, dir.path());
    let out = dir.path().join("replayed");
    replay_with(&demo, &cfg, &out, dir.path());
    let rec = dir.path().join("rec.mcap");
    let counts = assert_same_outputs(&rec, &out.join("outputs.mcap"));
    let n = |t: &str| counts.iter().find(|(x, _)| x == t).map_or(0, |(_, n)| *n);
    assert_eq!(n(names::TRAJECTORY_REFINED.mcap), 1, "{counts:?}");
    let reports: Vec<pb::ClosureReport> = decoded(&rec, names::CLOSURE.mcap);
    let r = reports.last().unwrap();
    assert!(r.landmarks >= 5 && r.landmark_sightings > 2 * r.landmarks, "{r:?}");
    // the live solve during the run (every 10 captures): the run so far corrected, map → odom
    // (also on /tf), and the map of the captures it covered placed by it
    let live = n(names::TRAJECTORY_LIVE.mcap);
    assert!(live >= 1, "{counts:?}");
    assert_eq!(n(names::MAP_ODOM.mcap), live, "{counts:?}");
    let maps: Vec<pb::ObjectMap> = decoded(&rec, names::MAP.mcap);
    let placed = maps.iter().filter(|m| m.frame_id == "map" && !m.refined).count();
    assert_eq!(placed, live, "a map per live solve: {maps:?}");
    let t: Vec<pb::Trajectory> = decoded(&rec, names::TRAJECTORY_LIVE.mcap);
    assert!(t.iter().all(|t| !t.refined && t.poses.iter().all(|p| p.frame_id == "map")));
}

/// Every stream of a recording keeps the rate it declares (`names::Stream::rate_hz`, which
/// sizes its queues on the bus): at most that many messages in any second of data time, and a
/// stream of a few a run (0) at most half the shortest queue over the demo's one run.
fn assert_declared_rates(rec: &Path) {
    let r = Reader::open(rec).unwrap();
    let mut times: std::collections::HashMap<String, Vec<u64>> = Default::default();
    for m in r.messages().unwrap() {
        let m = m.unwrap();
        times.entry(m.topic.to_string()).or_default().push(m.log_time_ns);
    }
    for stream in names::ALL {
        let Some(t) = times.get_mut(stream.mcap) else { continue };
        t.sort_unstable();
        if stream.rate_hz == 0 {
            let most = piggyback_sdk::bus::MIN_OUTPUT_QUEUE / 2;
            assert!(t.len() <= most, "{}: {} in one run, more than {most}", stream.name, t.len());
            continue;
        }
        let (mut lo, mut most) = (0, 0);
        for hi in 0..t.len() {
            while t[hi] - t[lo] >= 1_000_000_000 {
                lo += 1;
            }
            most = most.max(hi - lo + 1);
        }
        assert!(most as u32 <= stream.rate_hz, "{}: {most} in a second", stream.name);
    }
}

#[test]
fn live_and_replay_outputs_are_identical_on_a_defective_recording() {
    let dir = tempfile::tempdir().unwrap();
    let (imu, _) = demo_imu(2500);
    let src = dir.path().join("defective.mcap");
    {
        // NaN, inf, a backwards sample, a duplicate, and a 2 s gap (100 samples missing)
        let mut w = Writer::create(&src, WriterOptions::default()).unwrap();
        for (i, s) in imu.iter().enumerate() {
            if (1200..1300).contains(&i) {
                continue;
            }
            let mut s = *s;
            match i {
                300 => s.acc.as_mut().unwrap().x = f64::NAN,
                600 => s.gyr.as_mut().unwrap().z = f64::INFINITY,
                900 => s.t_ns = imu[895].t_ns,   // backwards
                1500 => s.t_ns = imu[1499].t_ns, // duplicate of the previous
                _ => {}
            }
            // log time in file order (a foreign writer's clock glitch is in the sample stamp)
            w.write(names::IMU.mcap, imu[i].t_ns, &s).unwrap();
        }
        w.finish().unwrap();
    }
    // the odometry, and the loop closure reading its poses (a run that ends away from its
    // start: aborted, reported without closure)
    let closure =
        "[[stages]]\nname = \"loop-closure\"\nkind = \"loop-closure\"\nmode = \"thread\"\n";
    let cfg = odometry_config(dir.path(), "equiv", &src, "max", closure);
    let err = run_daemon(&cfg, dir.path());
    assert!(err.contains("dropped: a NaN or infinite value"), "{err}");
    let live = dir.path().join("rec.mcap");
    let out = dir.path().join("replayed");
    replay_with(&src, &cfg, &out, dir.path());
    let replayed = out.join("outputs.mcap");
    let counts = assert_same_outputs(&live, &replayed);
    for topic in [names::POSE.mcap, names::VELOCITY.mcap, names::CLOSURE.mcap] {
        let n = counts.iter().find(|(t, _)| t == topic).map_or(0, |(_, n)| *n);
        assert!(n >= 1, "{topic}: {counts:?}");
    }
    assert!(raw(&live, names::POSE.mcap).len() > 300);
    let live_traj: Vec<pb::Trajectory> = decoded(&live, names::TRAJECTORY.mcap);
    let replay_traj: Vec<pb::Trajectory> = decoded(&replayed, names::TRAJECTORY.mcap);
    assert_eq!(live_traj, replay_traj, "same run id, same poses");
    // the defects were counted, the same way, by both
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let v = &summary["validation"];
    assert_eq!(
        (v["non_finite"].as_u64(), v["backwards"].as_u64(), v["duplicates"].as_u64()),
        (Some(2), Some(1), Some(1)),
        "{v}"
    );
    assert_eq!(v["gaps"], 1, "{v}");
    let status: Vec<pb::DaemonStatus> = decoded(&live, names::STATUS.mcap);
    let input = status.last().unwrap().input.unwrap();
    assert_eq!(
        (input.non_finite, input.backwards, input.duplicates, input.gaps),
        (2, 1, 1, 1),
        "{input:?}"
    );
    // one clock: every channel of the live recording lies within the source's time span
    let (t0, t1) = (imu[0].t_ns, imu.last().unwrap().t_ns);
    for m in Reader::open(&live).unwrap().messages().unwrap() {
        let m = m.unwrap();
        assert!(
            m.log_time_ns >= t0 && m.log_time_ns <= t1 + 1_000_000_000,
            "{} at {}",
            m.topic,
            m.log_time_ns
        );
    }
}

#[test]
fn a_sigkilled_odometry_continues_its_trajectory_and_the_gap_is_in_status() {
    let dir = tempfile::tempdir().unwrap();
    let src = root().join("data/demo.mcap");
    let (_, truth) = demo_imu(0);
    // A tight hang timeout: the restarted stage rebuilds two minutes of the run from the
    // recording, which takes longer than this, and must not be taken for hung meanwhile (its
    // heartbeats come from their own thread, with progress).
    let cfg = write_config_with(dir.path(), "kill", &src, "4.0", None, 1500, &odometry_stages(""));
    let mut d = spawn_daemon(&cfg, dir.path());
    let first = wait_child(d.id(), &[], Duration::from_secs(30)).expect("odometry process");
    // late in the run: 30 s at 4x is two minutes of it (it ends 176 s in)
    std::thread::sleep(Duration::from_secs(30));
    unsafe { libc::kill(first as i32, libc::SIGKILL) };
    let second = wait_child(d.id(), &[first], Duration::from_secs(30)).expect("restarted");
    assert_ne!(first, second);
    assert!(wait_exit(&mut d, Duration::from_secs(180)).success());
    let rec = dir.path().join("rec.mcap");
    let poses: Vec<Pose> =
        decoded::<pb::Pose2D>(&rec, names::POSE.mcap).iter().map(Pose::from).collect();
    let truth: Vec<Pose> = truth.iter().map(Pose::from).collect();
    assert!(poses.len() > 1000, "{} poses", poses.len());
    // no jump larger than the motion during the gap (+ 0.5 m of odometry error)
    let mut largest_gap_s: f64 = 0.0;
    for w in poses.windows(2) {
        assert!(w[1].t_ns > w[0].t_ns, "times increase: no pose published twice");
        let jump = (w[1].xy() - w[0].xy()).norm();
        let (a, b) = (
            interpolate(&truth, w[0].t_ns, u64::MAX).unwrap(),
            interpolate(&truth, w[1].t_ns, u64::MAX).unwrap(),
        );
        let moved = (b.xy() - a.xy()).norm();
        largest_gap_s = largest_gap_s.max((w[1].t_ns - w[0].t_ns) as f64 * 1e-9);
        assert!(
            jump <= moved + 0.5,
            "jump {jump:.2} m over {:.2} s, truth moved {moved:.2} m",
            (w[1].t_ns - w[0].t_ns) as f64 * 1e-9
        );
    }
    // the run's trajectory still holds the whole run (rebuilt from the recording)
    let traj: Vec<pb::Trajectory> = decoded(&rec, names::TRAJECTORY.mcap);
    assert_eq!(traj.len(), 1);
    assert!(traj[0].poses.len() + 100 >= poses.len(), "{} of {}", traj[0].poses.len(), poses.len());
    let status: Vec<pb::DaemonStatus> = decoded(&rec, names::STATUS.mcap);
    let odo = status.last().unwrap().stages.iter().find(|s| s.name == "odometry").unwrap().clone();
    assert_eq!(odo.restarts, 1, "{odo:?}");
    assert!(odo.samples_recovered > 0, "state rebuilt from the recording: {odo:?}");
    // restart without a gap: the successor published the poses of the time its predecessor
    // was down, recomputed from the recording (issue 28)
    assert!(odo.outputs_recovered > 0, "{odo:?}");
    eprintln!(
        "largest gap between published poses: {largest_gap_s:.3} s; {} outputs recovered",
        odo.outputs_recovered
    );
    assert!(largest_gap_s < 0.25, "the published trajectory has a {largest_gap_s:.2} s gap");
    // the bus's gap in the IMU the successor did not see live is still reported
    assert!(odo.samples_missed > 0 || odo.gaps > 0 || odo.samples_recovered > 0, "{odo:?}");
}

#[test]
fn a_stage_rebuilding_half_an_hour_of_its_run_is_busy_not_hung() {
    // Default supervision (3 s hang timeout). The odometry is killed 25 minutes into a
    // 30-minute run; its successor replays those 25 minutes from the recording before it goes
    // on live, longer than the hang timeout on a debug build. Its heartbeats come from their
    // own thread and show progress, so it is restarted once, not killed again and again.
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("long.mcap");
    let sim = Command::new(BIN)
        .args(["simulate", "--minutes", "30", "--fps", "0", "-o"])
        .arg(&src)
        .output()
        .unwrap();
    assert!(sim.status.success(), "{}", String::from_utf8_lossy(&sim.stderr));
    let cfg = write_config_with(dir.path(), "long", &src, "60.0", None, 3000, &odometry_stages(""));
    let mut d = spawn_daemon(&cfg, dir.path());
    let first = wait_child(d.id(), &[], Duration::from_secs(30)).expect("odometry process");
    // 25 s at 60x: 25 minutes of the run
    std::thread::sleep(Duration::from_secs(25));
    unsafe { libc::kill(first as i32, libc::SIGKILL) };
    let second = wait_child(d.id(), &[first], Duration::from_secs(30)).expect("restarted");
    assert_ne!(first, second);
    assert!(wait_exit(&mut d, Duration::from_secs(300)).success());
    let rec = dir.path().join("rec.mcap");
    let status: Vec<pb::DaemonStatus> = decoded(&rec, names::STATUS.mcap);
    let odo = status.last().unwrap().stages.iter().find(|s| s.name == "odometry").unwrap().clone();
    assert_eq!(odo.restarts, 1, "rebuilding is not a hang: {odo:?}");
    // most of 25 minutes at 50 Hz came back from the recording
    assert!(odo.samples_recovered > 20 * 60 * 50, "{odo:?}");
    // (at 60x the rest of the run may all be in the recording by the time it caught up)
    assert!(odo.progress >= odo.samples_recovered, "progress counts the replayed events: {odo:?}");
    let traj: Vec<pb::Trajectory> = decoded(&rec, names::TRAJECTORY.mcap);
    assert_eq!(traj.len(), 1, "the run ended with its whole trajectory");
}

fn example_stage_bin() -> PathBuf {
    let p = Path::new(BIN).with_file_name("piggyback-stage-example");
    assert!(
        p.exists(),
        "{} missing: build the workspace (`cargo test --workspace` builds it)",
        p.display()
    );
    p
}

#[test]
fn a_third_party_stage_executable_runs_under_the_supervisor_and_its_stream_is_recorded() {
    let dir = tempfile::tempdir().unwrap();
    let src = root().join("data/demo.mcap");
    let extra = format!(
        "method = \"baseline\"\n[[stages]]\nname = \"speedometer\"\nkind = \"external\"\ncommand = \"{}\"\n[stages.config]\nwindow_s = 1.0\n",
        example_stage_bin().display()
    );
    let cfg = odometry_config(dir.path(), "ext", &src, "max", &extra);
    run_daemon(&cfg, dir.path());
    let rec = dir.path().join("rec.mcap");
    let speeds: Vec<pb::Velocity2D> = decoded(&rec, "/example/speed");
    // one a second of the demo's run (162 s: it starts when the robot leaves its dock, 14 s in)
    assert!(speeds.len() > 140 && speeds.len() < 175, "{} speeds", speeds.len());
    assert!(speeds.iter().all(|v| v.vx.is_finite() && v.vx >= 0.0 && v.vx < 1.0));
    let status: Vec<pb::DaemonStatus> = decoded(&rec, names::STATUS.mcap);
    let st =
        status.last().unwrap().stages.iter().find(|s| s.name == "speedometer").unwrap().clone();
    assert!(st.outputs.iter().any(|o| o.mcap == "/example/speed"), "{st:?}");
    assert_eq!(st.restarts, 0, "{st:?}");
}

struct Case {
    args: Vec<String>,
    code: i32,
    says: &'static str,
}

#[test]
fn every_command_follows_one_exit_status_table() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let bad_cfg = d.join("bad.toml");
    std::fs::write(&bad_cfg, "[daemon]\nrobto = 1\n").unwrap();
    let bad_csv = d.join("bad.csv");
    std::fs::write(&bad_csv, "t,ax,ay,az,gx,gy,gz\n0,0,0,9.8,0,0,0\n0.02,0,abc,9.8,0,0,0\n")
        .unwrap();
    let missing = d.join("missing.mcap");
    let demo = root().join("data/demo.mcap");
    let s = |x: &Path| x.display().to_string();
    let cfgs = |c: &str| vec!["--config".to_string(), c.to_string()];
    let out = s(&d.join("o"));
    let mut cases = vec![
        Case { args: vec!["replay".into()], code: 2, says: "required" },
        Case { args: vec!["frobnicate".into()], code: 2, says: "unrecognized" },
        Case {
            args: vec![
                "dataset".into(),
                "export".into(),
                s(&demo),
                "-o".into(),
                out.clone(),
                "--split".into(),
                "bogus".into(),
            ],
            code: 2,
            says: "train",
        },
        Case { args: vec!["config".into(), "check".into(), s(&bad_cfg)], code: 3, says: "robto" },
        // a missing option clap cannot see (one of -o / --batch): usage, as clap's own
        Case { args: vec!["simulate".into()], code: 2, says: "-o" },
    ];
    for cmd in [
        vec!["replay", "X", "--out", "O"],
        vec!["eval", "X"],
        vec!["dataset", "export", "X", "-o", "O"],
        vec!["run"],
        vec!["play", "X"],
    ] {
        let mut args: Vec<String> = cmd
            .iter()
            .map(|a| match *a {
                "X" => s(&demo),
                "O" => out.clone(),
                o => o.to_string(),
            })
            .collect();
        args.extend(cfgs(&s(&bad_cfg)));
        args.extend(
            ["--no-fleet".to_string()].into_iter().filter(|_| cmd[0] == "run" || cmd[0] == "play"),
        );
        cases.push(Case { args, code: 3, says: "robto" });
    }
    // a missing input: 4, from every command that reads one
    for cmd in [
        vec!["replay", "M", "--out", "O"],
        vec!["play", "M", "--no-fleet"],
        vec!["import", "M", "-o", "O"],
    ] {
        let args = cmd
            .iter()
            .map(|a| match *a {
                "M" => s(&missing),
                "O" => s(&d.join("o.mcap")),
                o => o.to_string(),
            })
            .collect();
        cases.push(Case { args, code: 4, says: "missing.mcap" });
    }
    // the same bad CSV: the same verdict (file, line, column) from import, play and replay
    for cmd in [
        vec!["import", "B", "-o", "O"],
        vec!["play", "B", "--no-fleet"],
        vec!["replay", "B", "--out", "O"],
    ] {
        let args = cmd
            .iter()
            .map(|a| match *a {
                "B" => s(&bad_csv),
                "O" => s(&d.join("o2.mcap")),
                o => o.to_string(),
            })
            .collect();
        cases.push(Case {
            args,
            code: 4,
            says: "bad.csv: line 3: column \"ay\" is \"abc\", not a number",
        });
    }
    // a runtime failure: 1 (the output folder cannot be created)
    cases.push(Case {
        args: vec!["replay".into(), s(&demo), "--out".into(), "/proc/piggyback-no/o".into()],
        code: 1,
        says: "/proc/piggyback-no",
    });
    cases.push(Case {
        args: vec!["config".into(), "check".into(), "config/default.toml".into()],
        code: 0,
        says: "ok",
    });
    for c in &cases {
        let o = Command::new(BIN)
            .args(&c.args)
            .args(
                ["--bus-prefix", &unique_prefix("exit")]
                    .iter()
                    .filter(|_| matches!(c.args[0].as_str(), "run" | "play")),
            )
            .current_dir(root())
            .output()
            .unwrap();
        let text =
            format!("{}{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
        assert_eq!(o.status.code(), Some(c.code), "{:?}: {text}", c.args);
        assert!(text.contains(c.says), "{:?} should say {:?}: {text}", c.args, c.says);
        assert!(
            !d.join("o.mcap").exists() && !d.join("o2.mcap").exists(),
            "a refused input writes nothing"
        );
    }
}

#[test]
fn replay_of_a_csv_without_config_runs_the_shipped_model() {
    let dir = tempfile::tempdir().unwrap();
    // 50 s of the demo: 14 s on the dock, then the run
    let (imu, _) = demo_imu(2500);
    let csv = dir.path().join("phone.csv");
    let mut text = String::from("t,ax,ay,az,gx,gy,gz\n");
    for s in &imu {
        let (a, g) = (s.acc.unwrap(), s.gyr.unwrap());
        text += &format!(
            "{}.{:09},{},{},{},{},{},{}\n",
            s.t_ns / 1_000_000_000,
            s.t_ns % 1_000_000_000,
            a.x,
            a.y,
            a.z,
            g.x,
            g.y,
            g.z
        );
    }
    std::fs::write(&csv, text).unwrap();
    let out = dir.path().join("d");
    let o = Command::new(BIN)
        .arg("replay")
        .arg(&csv)
        .arg("--out")
        .arg(&out)
        .current_dir(root())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(
        err.contains("velocity-heading.onnx"),
        "the built-in defaults run the shipped model: {err}"
    );
    let tum = std::fs::read_to_string(out.join("trajectory.tum")).unwrap();
    assert!(tum.lines().filter(|l| !l.starts_with('#')).count() >= 280, "{tum}");
    // a CSV with no usable window is an error, not an empty success
    std::fs::write(&csv, "t,ax,ay,az,gx,gy,gz\n0,0,0,9.8,0,0,0\n").unwrap();
    let o = Command::new(BIN)
        .arg("replay")
        .arg(&csv)
        .arg("--out")
        .arg(dir.path().join("e"))
        .current_dir(root())
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(4), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(String::from_utf8_lossy(&o.stderr).contains("no pose"));
}

/// `piggyback replay data/demo.mcap --config CFG --out OUT` from the repository root.
fn replay_demo(cfg: &Path, out: &Path) -> std::process::Output {
    Command::new(BIN)
        .args(["replay", "data/demo.mcap", "--config"])
        .arg(cfg)
        .arg("--out")
        .arg(out)
        .current_dir(root())
        .output()
        .unwrap()
}

/// The mapping stage with its depth from a Depth Anything model in the perception stage (the generated stand-in,
/// `models/test/depth-tiny.onnx`: depth = the picture's red value × scale) on the stored
/// captures of the demo: replay writes a map whose items say where their depth came from.
#[test]
fn replay_maps_with_depth_from_a_model_on_the_stored_pictures() {
    let dir = tempfile::tempdir().unwrap();
    let cfg = std::fs::read_to_string(root().join("config/default.toml")).unwrap();
    let depth = format!("depth = \"depth-anything\"\n{}", depth_model("scale = 3.0"));
    let cfg = with_perception(&cfg, &depth, false, true);
    let path = dir.path().join("cfg.toml");
    std::fs::write(&path, cfg).unwrap();
    let check = Command::new(BIN)
        .args(["config", "check"])
        .arg(&path)
        .current_dir(root())
        .output()
        .unwrap();
    assert!(
        check.status.success(),
        "{}{}",
        String::from_utf8_lossy(&check.stdout),
        String::from_utf8_lossy(&check.stderr)
    );
    let out = dir.path().join("out");
    let o = replay_demo(&path, &out);
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    assert!(err.contains("depth model loaded"), "{err}");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("map.json")).unwrap()).unwrap();
    let items = json["items"].as_array().unwrap();
    assert!(items.len() >= 10, "{json}");
    assert!(
        items.iter().all(|i| i["depth_source"] == "depth-anything-v2:depth-tiny.onnx"),
        "{json}"
    );
    // a model that is not a depth model is refused at start, by config check and by replay
    let bad = std::fs::read_to_string(&path)
        .unwrap()
        .replace("models/test/depth-tiny.onnx", "models/velocity-heading.onnx");
    std::fs::write(&path, bad).unwrap();
    let o = replay_demo(&path, &dir.path().join("out2"));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains("velocity-heading.onnx") && err.contains("[1, 3, H, W]"), "{err}");
    assert!(!dir.path().join("out2").exists(), "a refused config writes nothing");
}

/// A chat-completions server on 127.0.0.1 that names what the simulator says each picture
/// shows: it finds the request's picture among the recording's frames and answers with that
/// frame's visible products (names and boxes) as the JSON the captioner asks for.
fn recording_namer(
    recording: &Path,
) -> (std::net::SocketAddr, std::sync::Arc<std::sync::atomic::AtomicUsize>) {
    slow_recording_namer(recording, Duration::ZERO)
}

/// [`recording_namer`] taking `delay` over each answer (a model at work).
fn slow_recording_namer(
    recording: &Path,
    delay: Duration,
) -> (std::net::SocketAddr, std::sync::Arc<std::sync::atomic::AtomicUsize>) {
    use std::collections::HashMap;
    use std::io::{BufRead, BufReader, Read, Write};
    let frames: Vec<pb::Frame> = decoded(recording, names::FRAME.mcap);
    let seen: Vec<pb::VisibleProducts> = decoded(recording, names::PRODUCTS_SEEN.mcap);
    let by_time: HashMap<u64, &pb::VisibleProducts> = seen.iter().map(|v| (v.t_ns, v)).collect();
    let mut answers: HashMap<String, String> = HashMap::new();
    for f in &frames {
        let items: Vec<serde_json::Value> = by_time
            .get(&f.t_ns)
            .map(|v| {
                v.products
                    .iter()
                    .map(|p| serde_json::json!({"name": p.name, "box": [p.x_min, p.y_min, p.x_max, p.y_max]}))
                    .collect()
            })
            .unwrap_or_default();
        let key = piggyback_mapping::captioner::base64(&f.data);
        answers.insert(key, serde_json::json!({"items": items}).to_string());
    }
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = l.local_addr().unwrap();
    let count = std::sync::Arc::new(std::sync::atomic::AtomicUsize::new(0));
    let c2 = count.clone();
    std::thread::spawn(move || {
        let answers = std::sync::Arc::new(answers);
        for conn in l.incoming().flatten() {
            let (answers, count) = (answers.clone(), c2.clone());
            std::thread::spawn(move || {
                let mut r = BufReader::new(conn.try_clone().unwrap());
                loop {
                    let mut len = 0usize;
                    loop {
                        let mut line = String::new();
                        if r.read_line(&mut line).unwrap_or(0) == 0 {
                            return;
                        }
                        if let Some(v) = line.to_ascii_lowercase().strip_prefix("content-length:") {
                            len = v.trim().parse().unwrap_or(0);
                        }
                        if line == "\r\n" {
                            break;
                        }
                    }
                    let mut body = vec![0u8; len];
                    r.read_exact(&mut body).unwrap();
                    std::thread::sleep(delay);
                    count.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
                    let req: serde_json::Value = serde_json::from_slice(&body).unwrap();
                    let url =
                        req["messages"][0]["content"][1]["image_url"]["url"].as_str().unwrap_or("");
                    let b64 = url.split_once("base64,").map_or("", |(_, b)| b);
                    let content =
                        answers.get(b64).cloned().unwrap_or_else(|| "{\"items\": []}".into());
                    let reply = serde_json::json!({"choices": [{"message": {"content": content}}]})
                        .to_string();
                    let text = format!(
                        "HTTP/1.1 200 OK\r\nContent-Type: application/json\r\nContent-Length: {}\r\n\r\n{reply}",
                        reply.len()
                    );
                    if conn.try_clone().unwrap().write_all(text.as_bytes()).is_err() {
                        return;
                    }
                }
            });
        }
    });
    (addr, count)
}

/// The README's perception set-up, end to end: `replay` of the demo with the captioner pointed
/// at a local server (answering from the recording's names) and the depth from the generated
/// model writes a map named by the captioner; a second replay asks nothing again.
#[test]
fn replay_maps_with_a_captioner_and_a_depth_model() {
    let dir = tempfile::tempdir().unwrap();
    let demo = root().join("data/demo.mcap");
    let (addr, asked) = recording_namer(&demo);
    let cfg = std::fs::read_to_string(root().join("config/default.toml")).unwrap();
    let queue = dir.path().join("queue");
    let both = format!(
        "names = \"captioner\"\ndepth = \"depth-anything\"\n{}{}",
        depth_model(""),
        captioner_at(addr, &queue)
    );
    let cfg = with_perception(&cfg, &both, true, true);
    let path = dir.path().join("cfg.toml");
    std::fs::write(&path, cfg).unwrap();
    let replay = |out: &Path| {
        let o = replay_demo(&path, out);
        let err = String::from_utf8_lossy(&o.stderr).to_string();
        assert!(o.status.success(), "{err}");
        let json: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("map.json")).unwrap()).unwrap();
        json
    };
    let json = replay(&dir.path().join("a"));
    let items = json["items"].as_array().unwrap();
    assert!(items.len() >= 10, "{json}");
    assert!(items.iter().all(|i| i["name_source"] == "openai-chat:recording"), "{json}");
    assert!(items.iter().all(|i| i["depth_source"] == "depth-anything-v2:depth-tiny.onnx"));
    let n = asked.load(std::sync::atomic::Ordering::SeqCst);
    assert!(n >= 20, "{n} requests");
    // every answer kept with its capture; the same map again without asking
    assert_eq!(std::fs::read_dir(queue.join("done")).unwrap().count(), n);
    assert_eq!(std::fs::read_dir(queue.join("pending")).unwrap().count(), 0);
    let again = replay(&dir.path().join("b"));
    assert_eq!(asked.load(std::sync::atomic::Ordering::SeqCst), n, "nothing asked again");
    assert_eq!(again["items"], json["items"]);
}

/// Issue 30: two daemons on one machine with one bus prefix would silently share their IMU,
/// frames, poses and maps. The second refuses to start (exit 3, naming the key and the fix);
/// without a prefix in the config each derives its own from its store and robot.
#[test]
fn a_second_daemon_on_the_same_bus_prefix_refuses_to_start() {
    let dir = tempfile::tempdir().unwrap();
    let demo = root().join("data/demo.mcap");
    let cfg = write_config(dir.path(), "clash", &demo, "1", None);
    let mut first = spawn_daemon(&cfg, dir.path());
    // the first holds the prefix once its lock file names it
    let text = std::fs::read_to_string(&cfg).unwrap();
    let prefix = text.lines().find_map(|l| l.strip_prefix("prefix = \"")).unwrap();
    let prefix = prefix.trim_end_matches('"');
    let lock = std::env::temp_dir().join(format!("piggyback-bus-{prefix}.lock"));
    let until = std::time::Instant::now() + Duration::from_secs(30);
    while std::fs::read_to_string(&lock).map_or(true, |s| s.trim() != first.id().to_string()) {
        assert!(std::time::Instant::now() < until, "the first daemon never claimed {prefix}");
        std::thread::sleep(Duration::from_millis(50));
    }
    let o = Command::new(BIN)
        .args(["run", "--no-record", "--no-fleet", "--config"])
        .arg(&cfg)
        .current_dir(dir.path())
        .output()
        .unwrap();
    let _ = first.kill();
    let _ = first.wait();
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(3), "{err}");
    assert!(err.contains(&format!("bus.prefix {prefix:?} is in use")), "{err}");
    assert!(err.contains(&format!("pid {}", first.id())), "{err}");
    assert!(err.contains("[bus] prefix"), "{err}");
    // the built-in config has no prefix: it is derived from the store and robot
    let o = Command::new(BIN).args(["config", "defaults"]).output().unwrap();
    assert!(String::from_utf8_lossy(&o.stdout).contains("prefix = \"\""));
}

/// Issue 27: at a run's end the perception stage waits for the captioner's answers still out,
/// and the mapping stage for them — here a model taking 1.5 s per picture, two at a time, so the
/// wait lasts well past the 3 s hang timeout. Neither is taken for hung or marked failed, and
/// the run's map has every capture.
#[test]
fn mapping_waiting_for_a_slow_model_at_the_run_end_is_not_taken_for_hung() {
    let dir = tempfile::tempdir().unwrap();
    let demo = root().join("data/demo.mcap");
    let (addr, asked) = slow_recording_namer(&demo, Duration::from_millis(1500));
    let captioner =
        format!("names = \"captioner\"\n{}", captioner_at(addr, &dir.path().join("queue")));
    let stages = with_perception(&default_stages(dir.path()), &captioner, true, false);
    let cfg = write_config_with(dir.path(), "slowmodel", &demo, "max", None, 3000, &stages);
    let began = std::time::Instant::now();
    run_daemon(&cfg, dir.path());
    let rec = dir.path().join("rec.mcap");
    let captures = recorded(&rec, names::CAPTURE.mcap);
    let n = asked.load(std::sync::atomic::Ordering::SeqCst);
    assert!(n >= captures && captures >= 20, "{n} answers for {captures} captures");
    // the answers alone took longer than the hang timeout past any run of the demo at max rate
    assert!(began.elapsed() > Duration::from_secs(15), "{:?}", began.elapsed());
    let status: Vec<pb::DaemonStatus> = decoded(&rec, names::STATUS.mcap);
    let last = status.last().unwrap();
    for name in ["perception", "mapping"] {
        let st = last.stages.iter().find(|s| s.name == name).unwrap();
        assert_ne!(st.state(), pb::stage_status::State::Failed, "{st:?}");
    }
    assert!(!last.last_error.contains("hung"), "{}", last.last_error);
    assert!(status.iter().all(|s| !s.last_error.contains("hung")), "taken for hung once");
    let maps: Vec<pb::ObjectMap> = decoded(&rec, names::MAP.mcap);
    let end_map = maps.iter().rev().find(|m| !m.refined).or(maps.last()).unwrap();
    assert_eq!(end_map.captures_mapped as usize, captures, "every capture in the run's map");
}

/// Issue 28, faults on purpose: the captioner's server is down for the whole run (nothing
/// listens on its port). The run goes on: every pose and capture is recorded, the run is
/// loop-closed, the maps come out (without the unanswered captures) once the perception stage
/// lets the outage go (`answer_wait_s`), neither it nor the mapping stage is failed or taken for
/// hung, and every capture waits in the captioner's queue for the next start (nothing asked
/// for is lost).
#[test]
fn the_captioner_down_for_a_whole_run_loses_no_pose_and_no_capture() {
    let dir = tempfile::tempdir().unwrap();
    let demo = root().join("data/demo.mcap");
    let down = free_port(); // nothing listens there
    let queue = dir.path().join("queue");
    let captioner = format!(
        "names = \"captioner\"\nanswer_wait_s = 4.0\n{}connect_timeout_s = 0.5\nbackoff_initial_s = 0.2\nbackoff_max_s = 1.0",
        captioner_at(format!("127.0.0.1:{down}"), &queue)
    );
    let stages = with_perception(&default_stages(dir.path()), &captioner, true, false);
    let cfg = write_config_with(dir.path(), "captdown", &demo, "max", None, 3000, &stages);
    let err = run_daemon(&cfg, dir.path());
    let rec = dir.path().join("rec.mcap");
    // the odometry and the captures as without the captioner: the demo's whole run
    let (poses, captures) = (recorded(&rec, names::POSE.mcap), recorded(&rec, names::CAPTURE.mcap));
    assert!(poses > 1000 && captures >= 20, "{poses} poses, {captures} captures");
    let trajs: Vec<pb::Trajectory> = decoded(&rec, names::TRAJECTORY_REFINED.mcap);
    assert!(!trajs.is_empty(), "the run is loop-closed");
    // the maps come out, with no capture answered
    let maps: Vec<pb::ObjectMap> = decoded(&rec, names::MAP.mcap);
    let end_map = maps.iter().rev().find(|m| !m.refined).expect("the run's map");
    assert_eq!((end_map.captures_mapped, end_map.items.len()), (0, 0), "{end_map:?}");
    assert!(maps.iter().any(|m| m.refined), "the loop-closed map");
    // the perception and mapping stages are neither failed nor hung
    let status: Vec<pb::DaemonStatus> = decoded(&rec, names::STATUS.mcap);
    for name in ["perception", "mapping"] {
        let st = status.last().unwrap().stages.iter().find(|s| s.name == name).unwrap();
        assert_ne!(st.state(), pb::stage_status::State::Failed, "{st:?}");
    }
    assert!(status.iter().all(|s| !s.last_error.contains("hung")), "taken for hung once");
    assert!(err.contains("no answer for answer_wait_s"), "the outage is logged: {err}");
    // and the operator sees why in the robot's status (`piggyback monitor`)
    let said = status.iter().flat_map(|s| &s.stages).filter(|s| s.name == "perception");
    let said: Vec<&str> = said.map(|s| s.last_error.as_str()).filter(|e| !e.is_empty()).collect();
    assert!(said.iter().any(|e| e.contains("captioner")), "{said:?}");
    // every capture waits in the queue for the next start
    let pending = std::fs::read_dir(queue.join("pending")).map_or(0, |d| d.count());
    assert_eq!(pending, captures, "every capture pending in the captioner's queue");
}

/// Issue 28: a stage that reads frames but not the IMU (capture, mapping) waited on the IMU's
/// watermark, which only the source's heartbeat moves; the source, blocked on that stage's full
/// frame queue, could not beat: the run stalled for the publisher's `block_timeout` and frames
/// were dropped for the stage. With a frame queue of 2 it happened on every run at full speed.
#[test]
fn a_short_frame_queue_at_full_speed_neither_stalls_nor_drops_a_frame() {
    let dir = tempfile::tempdir().unwrap();
    let demo = root().join("data/demo.mcap");
    let stages = default_stages(dir.path());
    let cfg = write_config_with(dir.path(), "fq2", &demo, "max", None, 3000, &stages);
    let text =
        std::fs::read_to_string(&cfg).unwrap().replace("[bus]\n", "[bus]\nframe_buffer = 2\n");
    std::fs::write(&cfg, text).unwrap();
    let err = run_daemon(&cfg, dir.path());
    for bad in ["stayed full", "sequence gap"] {
        assert!(!err.contains(bad), "{bad}: {err}");
    }
    let rec = dir.path().join("rec.mcap");
    let (poses, captures) = (recorded(&rec, names::POSE.mcap), recorded(&rec, names::CAPTURE.mcap));
    assert!(poses > 1000 && captures >= 30, "{poses} poses, {captures} captures");
}

/// Issue 30: a live recording replays to a map. The daemon's recording carries the camera's
/// side channels its source played (camera_info, depth, products_seen) and the camera
/// calibration of its config (a phone sends none: `piggyback calibrate` writes it into the
/// mapping stage), so `replay` of the recording, with a config that has no `[camera]`, places
/// the captures and maps the items the live run mapped.
#[test]
fn a_live_recording_replays_to_the_live_map() {
    let dir = tempfile::tempdir().unwrap();
    let demo = root().join("data/demo.mcap");
    let stages = default_stages(dir.path());
    // the mapping stage calibrated as calibrate writes it (a distinct fx, to tell it apart
    // from the simulator's camera_info in the recording)
    let info: Vec<pb::CameraInfo> = decoded(&demo, names::CAMERA_INFO.mcap);
    let (i, t, q) = (&info[0], info[0].base_t_optical.unwrap(), info[0].base_q_optical.unwrap());
    let camera = format!(
        "[stages.config.camera]\nbase_t_optical_m = [{}, {}, {}]\nbase_q_optical_xyzw = [{}, {}, {}, {}]\nintrinsics = {{ width = {}, height = {}, fx = {}, fy = {}, cx = {}, cy = {} }}\n",
        t.x,
        t.y,
        t.z,
        q.x,
        q.y,
        q.z,
        q.w,
        i.width,
        i.height,
        i.fx + 0.5,
        i.fy + 0.5,
        i.cx,
        i.cy
    );
    let at = stages.find("kind = \"mapping\"").unwrap();
    let end = stages[at..].find("\n[[stages]]").map_or(stages.len(), |e| at + e);
    let calibrated = format!("{}\n{camera}{}", &stages[..end], &stages[end..]);
    let cfg = write_config_with(dir.path(), "live-map", &demo, "max", None, 20000, &calibrated);
    run_daemon(&cfg, dir.path());
    let rec = dir.path().join("rec.mcap");
    for topic in [names::DEPTH.mcap, names::PRODUCTS_SEEN.mcap] {
        assert_eq!(recorded(&rec, topic), recorded(&demo, topic), "{topic}");
    }
    let infos: Vec<pb::CameraInfo> = decoded(&rec, names::CAMERA_INFO.mcap);
    assert!(infos.iter().any(|c| (c.fx - (i.fx + 0.5)).abs() < 1e-9), "the config's camera");
    assert_eq!(infos.len(), recorded(&demo, names::CAMERA_INFO.mcap) + 1);
    let live: Vec<pb::ObjectMap> = decoded(&rec, names::MAP.mcap);
    // the loop-closed map: the daemon stops only once every stage is complete for good (its
    // watermark), so the map the loop closure's trajectory makes after the run's end is in
    let live_refined = live.iter().rev().find(|m| m.refined).expect("the loop-closed map");
    // replayed with the default pipeline: no [camera] in it
    let plain = write_config_with(dir.path(), "plain", &demo, "max", None, 20000, &stages);
    let out = dir.path().join("replayed");
    let o = Command::new(BIN)
        .arg("replay")
        .arg(&rec)
        .arg("--out")
        .arg(&out)
        .arg("--config")
        .arg(&plain)
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let map: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("map.json")).unwrap()).unwrap();
    let items = map["items"].as_array().unwrap();
    assert_eq!(map["frame_id"], "map", "placed by the loop-closed trajectory");
    assert!(
        items.len() * 10 >= live_refined.items.len() * 9,
        "{} of {} items",
        items.len(),
        live_refined.items.len()
    );
}

/// Issue 30: what perception returned is in the recording. The daemon runs the demo with the
/// perception stage asking the captioner (a local server) and a depth model; its recording
/// carries every answer (`/mapping/products`, `/mapping/depth`), and `replay` of it without the
/// perception stage, the mapping stage on `"perceived"`, maps the live run's items again
/// without asking anyone.
///
/// Issue 27: and `replay` of the demo with the live config, asking the server again, gives the
/// live run's bytes for every stage output — captures, what perception returned, every map —
/// however fast the answers came live.
#[test]
fn a_live_runs_perception_is_recorded_and_replays_without_asking_again() {
    let dir = tempfile::tempdir().unwrap();
    let demo = root().join("data/demo.mcap");
    let (addr, asked) = recording_namer(&demo);
    let stages = default_stages(dir.path());
    let live_stages = |queue: &str| {
        let both = format!(
            "names = \"captioner\"\ndepth = \"depth-anything\"\n{}{}",
            depth_model(""),
            captioner_at(addr, &dir.path().join(queue))
        );
        with_perception(&stages, &both, true, true)
    };
    let cfg =
        write_config_with(dir.path(), "perceived", &demo, "max", None, 20000, &live_stages("q1"));
    run_daemon(&cfg, dir.path());
    let n = asked.load(std::sync::atomic::Ordering::SeqCst);
    let rec = dir.path().join("rec.mcap");
    let captures = recorded(&rec, names::CAPTURE.mcap);
    assert!(n >= 20, "{n} requests");
    assert_eq!(recorded(&rec, names::PERCEIVED_PRODUCTS.mcap), captures);
    assert_eq!(recorded(&rec, names::PERCEIVED_DEPTH.mcap), captures);
    let live: Vec<pb::ObjectMap> = decoded(&rec, names::MAP.mcap);
    let live_refined = live.iter().rev().find(|m| m.refined).expect("the loop-closed map");
    // replayed from the demo with the live config (another queue: the server is asked again)
    let again =
        write_config_with(dir.path(), "again", &demo, "max", None, 20000, &live_stages("q2"));
    let out = dir.path().join("again");
    replay_with(&demo, &again, &out, dir.path());
    assert_eq!(asked.load(std::sync::atomic::Ordering::SeqCst), 2 * n, "asked once more each");
    let counts = assert_same_outputs(&rec, &out.join("outputs.mcap"));
    assert!(counts.iter().any(|(t, k)| t == names::PERCEIVED_DEPTH.mcap && *k == captures));
    // replayed from the live recording, from what perception returned
    let replay_stages = stages
        .replace("names = \"recorded\"", "names = \"perceived\"")
        .replace("depth = \"recorded\"", "depth = \"perceived\"");
    let rcfg = write_config_with(dir.path(), "replay", &demo, "max", None, 20000, &replay_stages);
    let out = dir.path().join("replayed");
    replay_with(&rec, &rcfg, &out, dir.path());
    assert_eq!(asked.load(std::sync::atomic::Ordering::SeqCst), 2 * n, "nothing asked again");
    // the same captures, each mapped from its recorded answer: the live run's map
    assert_eq!(raw(&out.join("outputs.mcap"), names::CAPTURE.mcap), raw(&rec, names::CAPTURE.mcap));
    let maps: Vec<pb::ObjectMap> = decoded(&out.join("outputs.mcap"), names::MAP.mcap);
    let last = maps.iter().rev().find(|m| m.refined).expect("a refined replayed map");
    assert_eq!(last.captures_mapped, live_refined.captures_mapped);
    let placed = |m: &pb::ObjectMap| -> Vec<(String, i64, i64)> {
        let mut v: Vec<_> = m
            .items
            .iter()
            .map(|i| (i.name.clone(), (i.x * 1e6).round() as i64, (i.y * 1e6).round() as i64))
            .collect();
        v.sort();
        v
    };
    assert_eq!(placed(last), placed(live_refined));
    // each item says which captioner named it, also replayed from its recording
    assert!(last.items.iter().all(|i| i.name_source == "openai-chat:recording"), "{last:?}");
}
