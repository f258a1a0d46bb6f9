//! End-to-end tests of the real `piggyback` binary: playback through the bus into a stage in its
//! own process, the fault ladder, the fleet bridge, the recorder, and bad input.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

mod common;

use std::process::Command;
use std::time::Duration;

use common::*;
use piggyback_proto::geometry::Pose;
use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_recording::Reader;
use prost::Message;
use zenoh::Wait;

fn read_probe(dir: &std::path::Path) -> serde_json::Value {
    let text = std::fs::read_to_string(dir.join("probe.json")).expect("probe report");
    serde_json::from_str(&text).expect("probe report is JSON")
}

#[test]
fn playback_reaches_a_stage_process_once_in_order_and_zero_copy() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src.mcap");
    write_recording(&src, 3000, 100_000);
    let cfg = write_config(dir.path(), "deliv", &src, "max", None);
    let mut d = spawn_daemon(&cfg, dir.path());
    let daemon_pid = d.id();
    let st = wait_exit(&mut d, Duration::from_secs(120));
    assert!(st.success(), "daemon exit {st}");

    let r = read_probe(dir.path());
    assert_eq!(r["imu_received"], 3000, "{r}");
    assert_eq!(r["imu_first_seq"], 0, "{r}");
    assert_eq!(r["imu_last_seq"], 2999, "{r}");
    assert_eq!(r["imu_seq_breaks"], 0, "{r}");
    assert_eq!(r["imu_time_breaks"], 0, "{r}");
    assert_eq!(r["frames_received"], 600, "{r}");
    // Every frame payload the stage read lay in shared memory: read in place, not copied.
    assert_eq!(r["frames_in_place"], 600, "{r}");
    assert_eq!(r["frame_bytes"], 600 * 100_000, "{r}");
    assert_ne!(r["pid"], daemon_pid, "the stage ran in its own process");

    let rec = dir.path().join("rec.mcap");
    assert!(Reader::open(&rec).unwrap().is_complete());
    assert_eq!(recorded(&rec, names::IMU.mcap), 3000);
    assert_eq!(recorded(&rec, names::FRAME.mcap), 600);
}

fn query_status(port: u16, key: &str) -> Option<pb::DaemonStatus> {
    let mut c = zenoh::Config::default();
    c.insert_json5("mode", "\"client\"").ok()?;
    c.insert_json5("connect/endpoints", &format!("[\"tcp/127.0.0.1:{port}\"]")).ok()?;
    c.insert_json5("scouting/multicast/enabled", "false").ok()?;
    let s = zenoh::open(c).wait().ok()?;
    let replies = s.get(key).timeout(Duration::from_secs(2)).wait().ok()?;
    let mut out = None;
    while let Ok(r) = replies.recv() {
        if let Ok(sample) = r.result() {
            out = pb::DaemonStatus::decode(sample.payload().to_bytes().as_ref()).ok();
        }
    }
    let _ = s.close().wait();
    out
}

#[test]
fn sigkilled_stage_is_restarted_and_the_gap_reported() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src.mcap");
    // 40 s of IMU played at 4× real time: 10 s of daemon.
    write_recording(&src, 2000, 20_000);
    let port = free_port();
    let cfg = write_config(dir.path(), "fault", &src, "4.0", Some(port));
    let mut d = spawn_daemon(&cfg, dir.path());
    let first = wait_child(d.id(), &[], Duration::from_secs(20)).expect("stage process started");
    std::thread::sleep(Duration::from_secs(3));
    // SIGKILL: no chance to clean up its shared memory.
    unsafe { libc::kill(first as i32, libc::SIGKILL) };
    // (how fast it comes back is a bench matter, not asserted on a shared machine)
    let second = wait_child(d.id(), &[first], Duration::from_secs(20)).expect("stage restarted");
    assert_ne!(first, second);
    // Ask the daemon until the new incarnation has reported its first sample (it recovers the
    // run from the recording first: how long that takes on a loaded machine is not asserted)
    let until = std::time::Instant::now() + Duration::from_secs(20);
    let probe = loop {
        let st = query_status(port, "piggyback/test-store/r1/status").expect("status over zenoh");
        let probe = st.stages.iter().find(|s| s.name == "probe").expect("probe in status").clone();
        if probe.samples_in > 0 || std::time::Instant::now() > until {
            break probe;
        }
        std::thread::sleep(Duration::from_millis(200));
    };
    assert_eq!(probe.restarts, 1, "{probe:?}");
    assert!(probe.gaps >= 1 && probe.samples_missed >= 1, "gap reported: {probe:?}");
    assert!(probe.last_error.contains("SIGKILL"), "{probe:?}");
    assert_eq!(probe.pid, second);
    let code = wait_exit(&mut d, Duration::from_secs(60));
    assert!(code.success(), "daemon exit {code}");
    // The new incarnation learnt the run it joined (run control keeps its last message for late
    // subscribers) and handled its end.
    let p = read_probe(dir.path());
    assert_eq!(p["runs_ended"], 1, "{p}");
    assert_eq!(p["pid"], second, "{p}");
    // The recorder never depended on the stage: the recording is complete and readable.
    let rec = dir.path().join("rec.mcap");
    let r = Reader::open(&rec).unwrap();
    assert!(r.is_complete());
    assert_eq!(recorded(&rec, names::IMU.mcap), 2000);
    let statuses: Vec<pb::DaemonStatus> = r
        .messages()
        .unwrap()
        .map(|m| m.unwrap())
        .filter(|m| &*m.topic == names::STATUS.mcap)
        .map(|m| m.decode(&rec).unwrap())
        .collect();
    let last = statuses.last().expect("status recorded");
    assert!(last.stages.iter().any(|s| s.name == "probe" && s.restarts == 1), "{last:?}");
}

#[test]
fn sigterm_shuts_down_in_order_and_flushes_the_recording() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src.mcap");
    write_recording(&src, 5000, 0);
    let cfg = write_config(dir.path(), "term", &src, "1.0", None);
    let mut d = spawn_daemon(&cfg, dir.path());
    wait_child(d.id(), &[], Duration::from_secs(20)).expect("stage up");
    std::thread::sleep(Duration::from_secs(2));
    unsafe { libc::kill(d.id() as i32, libc::SIGTERM) };
    let st = wait_exit(&mut d, Duration::from_secs(20));
    assert!(st.success(), "exit {st}");
    let rec = dir.path().join("rec.mcap");
    let r = Reader::open(&rec).unwrap();
    assert!(r.is_complete(), "index written on SIGTERM");
    let n = recorded(&rec, names::IMU.mcap);
    assert!(n > 20 && n < 5000, "recorded {n} samples of a 2 s run");
    // The stage saw the run aborted before it was stopped (the daemon, not the terminal, stops
    // the stages), and wrote its report.
    let p = read_probe(dir.path());
    assert!(p["imu_received"].as_u64().unwrap() > 0);
    assert_eq!(p["runs_ended"], 1, "{p}");
}

#[test]
fn python_clients_read_the_fleet_keys_and_the_recording() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src.mcap");
    write_recording(&src, 1500, 10_000);
    let port = free_port();
    let cfg = write_config(dir.path(), "py", &src, "2.0", Some(port));
    // A stage with results: the odometry (its constant-speed baseline: no model needed).
    let mut text = std::fs::read_to_string(&cfg).unwrap();
    text += "[[stages]]\nname = \"odometry\"\nkind = \"rae-odometry\"\nmode = \"process\"\n";
    text += "[stages.config]\nmethod = \"baseline\"\n";
    std::fs::write(&cfg, text).unwrap();
    let mut d = spawn_daemon(&cfg, dir.path());
    let out = Command::new(&py)
        .arg(root().join("tests/python/fleet_client.py"))
        .args([
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
            "--store",
            "test-store",
            "--robot",
            "r1",
        ])
        .args(["--seconds", "12", "--min-samples", "20"])
        .output()
        .expect("run the Python fleet client");
    let code = wait_exit(&mut d, Duration::from_secs(60));
    assert!(code.success());
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "fleet client failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_str(stdout.lines().last().unwrap_or("{}")).expect("JSON");
    assert_eq!(report["status"]["store"], "test-store", "{report}");
    assert!(report["status"]["stages"].as_array().is_some_and(|s| s.len() == 2), "{report}");
    // Decoded stage results arrived over zenoh, typed by the schema the daemon serves.
    assert!(report["received"]["pose"].as_u64().unwrap_or(0) >= 10, "{report}");
    assert!(report["last"]["pose"]["tNs"].is_string(), "{report}");

    let out = Command::new(&py)
        .arg(root().join("tests/python/read_mcap.py"))
        .arg(dir.path().join("rec.mcap"))
        .output()
        .expect("run the Python MCAP reader");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "MCAP reader failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let counts: serde_json::Value =
        serde_json::from_str(stdout.lines().last().unwrap_or("{}")).expect("JSON");
    assert_eq!(counts["errors"], 0, "{counts}");
    assert_eq!(counts["topics"]["/imu"], 1500, "{counts}");
    assert_eq!(counts["topics"]["/camera/image"], 300, "{counts}");
    assert!(counts["topics"]["/odometry/pose"].as_u64().unwrap_or(0) > 0, "{counts}");
    assert_eq!(counts["schemas"]["/foxglove/pose"], "foxglove.PoseInFrame", "{counts}");
    assert_eq!(counts["indexed"], true, "{counts}");
}

fn play(dir: &std::path::Path, src: &std::path::Path) -> (std::process::ExitStatus, String) {
    // the probe only (the built-in defaults' model path is relative to the repository root)
    let cfg = write_config(dir, "bad", src, "max", None);
    let out = Command::new(BIN)
        .arg("play")
        .arg(src)
        .arg("--config")
        .arg(&cfg)
        .args(["--rate", "max", "--no-fleet", "--bus-prefix", &unique_prefix("bad")])
        .arg("--record")
        .arg(dir.join("rec.mcap"))
        .current_dir(dir)
        .output()
        .expect("run piggyback play");
    (out.status, String::from_utf8_lossy(&out.stderr).to_string())
}

#[test]
fn truncated_recording_plays_up_to_the_damage() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src.mcap");
    write_recording(&src, 5000, 2000);
    let bytes = std::fs::read(&src).unwrap();
    std::fs::write(&src, &bytes[..bytes.len() / 2]).unwrap();
    let (st, err) = play(dir.path(), &src);
    assert!(st.success(), "{st}: {err}");
    assert!(err.contains("ends early"), "{err}");
    let n = recorded(&dir.path().join("rec.mcap"), names::IMU.mcap);
    assert!(n > 1000 && n < 5000, "played {n}");
}

#[test]
fn a_damaged_chunk_is_skipped_and_playback_goes_on_with_the_next() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src.mcap");
    write_recording(&src, 5000, 2000);
    let mut bytes = std::fs::read(&src).unwrap();
    // The top-level chunks (opcode 0x06), walked from the magic to the data end (0x0f).
    let mut chunks = Vec::new();
    let mut at = 8;
    while bytes[at] != 0x0f {
        if bytes[at] == 0x06 {
            chunks.push(at);
        }
        at += 9 + u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
    }
    assert!(chunks.len() >= 3, "{} chunks", chunks.len());
    // One flipped bit in the middle of the second chunk's compressed data.
    let mid = (chunks[1] + chunks[2]) / 2;
    bytes[mid] ^= 0x04;
    std::fs::write(&src, &bytes).unwrap();
    let (st, err) = play(dir.path(), &src);
    assert!(st.success(), "{st}: {err}");
    assert!(
        err.contains("src.mcap") && err.contains("damaged chunk") && err.contains("skipped"),
        "{err}"
    );
    let rec = dir.path().join("rec.mcap");
    let played = piggyback_recording::read_topic::<pb::ImuSample>(&rec, names::IMU.mcap);
    // The samples' place in the source (the bus numbers what it plays anew).
    let seqs: Vec<u64> =
        played.unwrap().iter().map(|s| (s.t_ns - 1_750_000_000_000_000_000) / 20_000_000).collect();
    // The first chunk's samples, a gap, then the rest of the recording to its last sample.
    assert_eq!(seqs.first(), Some(&0));
    assert_eq!(seqs.last(), Some(&4999), "playback stopped at the damage: {err}");
    assert!(seqs.len() > 1000 && seqs.len() < 5000, "played {}", seqs.len());
    assert_eq!(seqs.windows(2).filter(|w| w[1] != w[0] + 1).count(), 1, "one gap");
}

#[test]
fn huge_declared_record_length_is_skipped_without_allocating() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src.mcap");
    write_recording(&src, 100, 0);
    let mut bytes = std::fs::read(&src).unwrap();
    bytes[9..17].copy_from_slice(&(2u64 << 30).to_le_bytes());
    std::fs::write(&src, &bytes).unwrap();
    let (st, err) = play(dir.path(), &src);
    // The reader bounds every record by the file's own length: the 2 GiB header is damage at
    // the first record, nothing is allocated for it, and the summary's chunk index says where
    // the data goes on: every sample plays.
    assert!(st.success(), "{st}: {err}");
    assert!(err.contains("src.mcap") && err.contains("damaged record at byte 8"), "{err}");
    assert_eq!(recorded(&dir.path().join("rec.mcap"), names::IMU.mcap), 100);
    // Cut off its summary too (a crashed recorder): no chunk index, and the scan finds the chunk.
    let summary_start = bytes.len() - 200.min(bytes.len() / 2);
    let chunk = (17..bytes.len()).find(|&o| bytes[o] == 0x06).unwrap();
    assert!(chunk < summary_start);
    std::fs::write(&src, &bytes[..summary_start]).unwrap();
    let (st, err) = play(dir.path(), &src);
    assert!(st.success(), "{st}: {err}");
    assert_eq!(recorded(&dir.path().join("rec.mcap"), names::IMU.mcap), 100, "{err}");
    // Garbage after the magic and nothing readable: an input error (exit 4), as an empty CSV is.
    std::fs::write(&src, [&bytes[..8], &[0xA5u8; 4096][..]].concat()).unwrap();
    let (st, err) = play(dir.path(), &src);
    assert_eq!(st.code(), Some(4), "{st}: {err}");
    assert!(err.contains("src.mcap") && err.contains("ends early after 0"), "{err}");
    assert!(err.contains("no IMU samples"), "{err}");
}

#[test]
fn unknown_schema_topic_is_skipped_with_a_warning() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src.mcap");
    {
        let f = std::fs::File::create(&src).unwrap();
        let mut w = mcap::Writer::new(std::io::BufWriter::new(f)).unwrap();
        let sid = w.add_schema("acme.Secret", "protobuf", b"\x0a\x00").unwrap();
        let cid = w.add_channel(sid, "/acme/secret", "protobuf", &Default::default()).unwrap();
        let fds = piggyback_proto::FILE_DESCRIPTOR_SET;
        let isid = w.add_schema(names::IMU.schema, "protobuf", fds).unwrap();
        let icid = w.add_channel(isid, names::IMU.mcap, "protobuf", &Default::default()).unwrap();
        for i in 0..100u64 {
            let t = 1_000_000_000 + i * 20_000_000;
            let hdr = |c| mcap::records::MessageHeader {
                channel_id: c,
                sequence: 0,
                log_time: t,
                publish_time: t,
            };
            w.write_to_known_channel(&hdr(cid), b"\x01\x02").unwrap();
            let s = pb::ImuSample {
                t_ns: t,
                seq: i,
                acc: Some(pb::Vector3 { z: 9.8, ..Default::default() }),
                gyr: Some(Default::default()),
            };
            w.write_to_known_channel(&hdr(icid), &s.encode_to_vec()).unwrap();
        }
        w.finish().unwrap();
    }
    let (st, err) = play(dir.path(), &src);
    assert!(st.success(), "{st}: {err}");
    assert!(err.contains("/acme/secret") && err.contains("acme.Secret"), "{err}");
    assert_eq!(recorded(&dir.path().join("rec.mcap"), names::IMU.mcap), 100);
}

#[test]
fn not_an_mcap_file_is_refused_with_exit_4() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("run.mcap");
    std::fs::write(&src, "t,ax,ay,az,gx,gy,gz\n").unwrap();
    let (st, err) = play(dir.path(), &src);
    assert_eq!(st.code(), Some(4), "{err}");
    assert!(err.contains("run.mcap") && err.contains("not an MCAP"), "{err}");
}

#[test]
fn config_check_lists_every_problem_and_exits_3() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.toml");
    std::fs::write(&p, "[daemon]\nstore = \"a b\"\nrobto = \"x\"\n[bus]\nimu_buffer = 0\n[[stages]]\nname = \"s\"\nkind = \"nope\"\n").unwrap();
    let out = Command::new(BIN).args(["config", "check"]).arg(&p).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert_eq!(out.status.code(), Some(3), "{text}");
    for needle in ["daemon", "robto", "bus.imu_buffer", "stages[0].kind"] {
        assert!(text.contains(needle), "{needle} not in:\n{text}");
    }
    let ok = Command::new(BIN)
        .args(["config", "check"])
        .arg("config/default.toml")
        .current_dir(root())
        .output()
        .unwrap();
    assert!(ok.status.success(), "{}", String::from_utf8_lossy(&ok.stdout));
}

#[test]
fn import_refuses_bad_csv_with_exit_4_and_writes_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let csv = dir.path().join("imu.csv");
    std::fs::write(&csv, "t,ax,ay,az,gx,gy\n0,0,0,9.8,0,0\n").unwrap();
    let out = dir.path().join("out.mcap");
    let o = Command::new(BIN).arg("import").arg(&csv).arg("-o").arg(&out).output().unwrap();
    assert_eq!(o.status.code(), Some(4));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("imu.csv: line 1: the header lacks column(s) [\"gz\"]"), "{err}");
    assert!(!out.exists());
}

#[test]
fn sigkilled_daemon_leaves_a_readable_recording_and_its_successor_cleans_up() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src.mcap");
    write_recording(&src, 5000, 5_000);
    let cfg = write_config(dir.path(), "crash", &src, "1.0", None);
    let mut d = spawn_daemon(&cfg, dir.path());
    wait_child(d.id(), &[], Duration::from_secs(20)).expect("stage up");
    std::thread::sleep(Duration::from_secs(3));
    d.kill().unwrap(); // SIGKILL
    let _ = d.wait();
    let rec = dir.path().join("rec.mcap");
    let r = Reader::open(&rec).unwrap();
    assert!(!r.is_complete(), "a killed recorder cannot have written the index");
    let mut imu = 0u64;
    let mut errors = 0;
    let mut last_status: Option<pb::DaemonStatus> = None;
    for m in r.messages().unwrap() {
        match m {
            Ok(m) if &*m.topic == names::IMU.mcap => {
                m.decode::<pb::ImuSample>(&rec).unwrap();
                imu += 1
            }
            Ok(m) if &*m.topic == names::STATUS.mcap => last_status = Some(m.decode(&rec).unwrap()),
            Ok(_) => {}
            Err(_) => errors += 1,
        }
    }
    assert!(errors <= 1, "at most the chunk in progress is lost");
    // Everything the source had published when the last surviving status was written survived
    // (the recorder drains its queues before it writes a status), give or take the samples
    // published while it wrote: the loss is bounded by the chunk in progress, not by wall time.
    let st = last_status.expect("a status survived (one a second, chunks every 200 ms)");
    assert!(imu + 50 >= st.imu_published, "{imu} recorded, {} published by then", st.imu_published);
    // The next daemon on the same bus prefix removes the dead one's shared memory and runs.
    let cfg2 = std::fs::read_to_string(&cfg).unwrap().replace("rate = 1.0", "rate = \"max\"");
    std::fs::write(&cfg, cfg2).unwrap();
    std::fs::remove_file(&rec).unwrap();
    let out = Command::new(BIN)
        .arg("run")
        .arg("--config")
        .arg(&cfg)
        .current_dir(dir.path())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert_eq!(recorded(&rec, names::IMU.mcap), 5000);
}

#[test]
fn the_same_stage_runs_as_a_daemon_thread() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src.mcap");
    write_recording(&src, 1000, 1000);
    let cfg = write_config(dir.path(), "thread", &src, "max", None);
    let text =
        std::fs::read_to_string(&cfg).unwrap().replace("mode = \"process\"", "mode = \"thread\"");
    std::fs::write(&cfg, text).unwrap();
    let mut d = spawn_daemon(&cfg, dir.path());
    let pid = d.id();
    assert!(wait_exit(&mut d, Duration::from_secs(60)).success());
    let r = read_probe(dir.path());
    assert_eq!(r["imu_received"], 1000, "{r}");
    assert_eq!(r["imu_seq_breaks"], 0, "{r}");
    assert_eq!(r["frames_in_place"], 200, "{r}");
    assert_eq!(r["pid"], pid, "ran inside the daemon");
}

#[test]
fn nan_and_backwards_samples_in_a_recording_are_dropped_and_logged() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src.mcap");
    {
        let mut w = piggyback_recording::Writer::create(&src, Default::default()).unwrap();
        for i in 0..100u64 {
            let mut t = 1_000_000_000 + i * 20_000_000;
            let mut acc = pb::Vector3 { x: 0.0, y: 0.0, z: 9.81 };
            if i == 10 {
                acc.y = f64::NAN;
            }
            if i == 20 {
                t -= 100_000_000; // goes back before sample 15
            }
            let s =
                pb::ImuSample { t_ns: t, seq: i, acc: Some(acc), gyr: Some(Default::default()) };
            // log time in file order: the glitch is in the sample's own stamp (a message whose
            // log time goes back is simply put in log-time order by the reader)
            w.write(names::IMU.mcap, 1_000_000_000 + i * 20_000_000, &s).unwrap();
        }
        w.finish().unwrap();
    }
    let (st, err) = play(dir.path(), &src);
    assert!(st.success(), "{st}: {err}");
    // one line per stretch, naming the position and the defect
    assert!(err.contains("message 10: 1 IMU sample(s) dropped: a NaN or infinite value"), "{err}");
    assert!(
        err.contains(
            "message 20: 1 IMU sample(s) dropped: a timestamp before the previous sample's"
        ),
        "{err}"
    );
    assert_eq!(recorded(&dir.path().join("rec.mcap"), names::IMU.mcap), 98);
}

#[test]
fn main_job_runs_the_shipped_network_on_the_bundled_recording() {
    // The README's main job (`run --config config/default.toml` from the repository root),
    // played as fast as the stages take it, without the fleet, into a temporary recording.
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("main.mcap");
    let out = Command::new(BIN)
        .args(["run", "--config", "config/default.toml", "--rate", "max", "--no-fleet"])
        .args(["--bus-prefix", &unique_prefix("main")])
        .arg("--record")
        .arg(&rec)
        .current_dir(root())
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{err}");
    assert!(
        err.contains("velocity network loaded") && err.contains("velocity-heading.onnx"),
        "the default config runs the shipped model:\n{err}"
    );
    assert!(!err.contains("using the constant-speed baseline"), "{err}");
    // the run starts when the robot leaves its dock, 14 s into the 3-minute demo, and ends at
    // the end of the recording: every window of its 162 s (stride 5) gives a pose and, the
    // window being warm from the rest on the dock, a velocity
    let poses = recorded(&rec, names::POSE.mcap);
    let velocities = recorded(&rec, names::VELOCITY.mcap);
    assert!(poses >= 1600, "{poses} poses");
    assert!(velocities >= 1600 && velocities <= poses, "{velocities} velocities of {poses}");
    assert_eq!(recorded(&rec, names::TRAJECTORY.mcap), 1);
    // the demo robot is back on its dock at the end: the run is loop-closed
    let runs: Vec<pb::RunEvent> = decoded(&rec, names::CONTROL.mcap);
    assert_eq!(
        runs.iter().map(|e| e.kind()).collect::<Vec<_>>(),
        [pb::run_event::Kind::Started, pb::run_event::Kind::Docked],
        "{runs:?}"
    );
    // after its dock tests, recorded with their numbers: the end gap narrows (the dock position
    // is held as loosely as a docking manoeuvre's odometry is known, σ 3 m)
    let reports: Vec<pb::ClosureReport> = decoded(&rec, names::CLOSURE.mcap);
    assert_eq!(reports.len(), 1, "{reports:?}");
    assert_eq!(reports[0].decision, "closed", "{}", reports[0].reason);
    assert!(reports[0].tests.len() == 3 && reports[0].tests.iter().all(|t| t.passed));
    let refined: Vec<pb::Trajectory> = decoded(&rec, names::TRAJECTORY_REFINED.mcap);
    let live: Vec<pb::Trajectory> = decoded(&rec, names::TRAJECTORY.mcap);
    assert_eq!(refined.len(), 1);
    let gap = |p: &[pb::Pose2D]| (p[p.len() - 1].x - p[0].x).hypot(p[p.len() - 1].y - p[0].y);
    assert!(gap(&refined[0].poses) < gap(&live[0].poses), "{:?}", reports[0]);
    assert!((reports[0].gap_after_m - gap(&refined[0].poses)).abs() < 1e-9);
    // and the trajectory is right: the project's own metric (section IV-C) against the demo's
    // truth. The shipped heading model scores RTE-metric 0.82 m on the 1 m grid here, the
    // constant-speed baseline 1.74 m: a regression to the baseline's level breaks this bound.
    let est: Vec<Pose> =
        decoded::<pb::Pose2D>(&rec, names::POSE.mcap).iter().map(Pose::from).collect();
    assert!(est.iter().all(|p| p.x.is_finite() && p.y.is_finite()));
    let truth = piggyback_recording::read_truth(root().join("data/demo.mcap")).unwrap();
    let m = piggyback_eval::evaluate(&est, &truth, &piggyback_eval::EvalConfig::default()).unwrap();
    let one_m = m.iter().find(|g| (g.grid_m - 1.0).abs() < 1e-9).unwrap();
    assert!(one_m.rte_metric_m < 1.2, "RTE-metric@1m {} m: {m:?}", one_m.rte_metric_m);
    assert!(one_m.coverage > 0.9, "{m:?}");

    // the pictures: one every metre and quarter turn of the ~29 m estimated path, each stored
    let captures: Vec<pb::Capture> = decoded(&rec, names::CAPTURE.mcap);
    assert!((25..=60).contains(&captures.len()), "{} captures", captures.len());
    for c in &captures {
        assert_eq!(c.id, c.frame_t_ns);
        let jpeg = std::fs::read(root().join("out/captures").join(&c.image)).unwrap();
        assert_eq!(&jpeg[..2], &[0xff, 0xd8], "{} is a JPEG", c.image);
    }
    // in Foxglove: every frame and each capture's picture as images, the map as a scene
    assert_eq!(recorded(&rec, names::foxglove::CAMERA), recorded(&rec, names::FRAME.mcap));
    assert_eq!(recorded(&rec, names::foxglove::CAPTURE), captures.len());
    assert_eq!(recorded(&rec, names::foxglove::MAP), recorded(&rec, names::MAP.mcap));
    // and the map: live while the run goes, then placed by the loop-closed trajectory
    let maps: Vec<pb::ObjectMap> = decoded(&rec, names::MAP.mcap);
    let last = maps.last().expect("a map");
    assert!(last.refined && last.frame_id == "map", "{last:?}");
    assert_eq!(last.captures as usize, captures.len());
    assert!(last.items.len() >= 20, "{} items", last.items.len());
    // each item near its true place (the demo's products by name; the odometry's error is in it)
    let truth: Vec<pb::ProductList> =
        decoded(&root().join("data/demo.mcap"), names::TRUTH_PRODUCTS.mcap);
    let mut errors: Vec<f64> = last
        .items
        .iter()
        .filter_map(|it| {
            let t = truth[0].products.iter().find(|p| p.name.to_lowercase() == it.name)?;
            let p = t.position.as_ref()?;
            Some((it.x - p.x).hypot(it.y - p.y))
        })
        .collect();
    errors.sort_by(f64::total_cmp);
    assert!(errors.len() >= 10, "{errors:?}");
    let median = errors[errors.len() / 2];
    assert!(median < 1.5, "median item error {median} m: {errors:?}");

    // replay gives the same captures and the same map, and writes them as files
    let out_dir = dir.path().join("replayed");
    let o = Command::new(BIN)
        .args(["replay", "data/demo.mcap", "--config", "config/default.toml", "--out"])
        .arg(&out_dir)
        .current_dir(root())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let replayed: Vec<pb::Capture> = decoded(&out_dir.join("outputs.mcap"), names::CAPTURE.mcap);
    let ids = |v: &[pb::Capture]| v.iter().map(|c| c.id).collect::<Vec<_>>();
    assert_eq!(ids(&captures), ids(&replayed), "live and replay capture the same frames");
    let tum = std::fs::read_to_string(out_dir.join("captures.tum")).unwrap();
    assert_eq!(tum.lines().filter(|l| !l.starts_with('#')).count(), captures.len());
    for c in &replayed {
        assert!(out_dir.join("captures").join(&c.image).exists(), "{}", c.image);
    }
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_dir.join("map.json")).unwrap()).unwrap();
    assert_eq!(json["format"], "piggyback-map/1");
    assert_eq!(json["frame_id"], "map");
    let names_of = |items: &[serde_json::Value]| {
        items.iter().map(|i| i["name"].as_str().unwrap_or("").to_string()).collect::<Vec<_>>()
    };
    let live_names: Vec<String> = last.items.iter().map(|i| i.name.clone()).collect();
    assert_eq!(names_of(json["items"].as_array().unwrap()), live_names);
}

#[test]
fn where_is_the_item_a_query_across_the_fleet_finds_it_in_the_robots_map() {
    // the main job on the demo, staying up after its run with its map; a fleet query on loopback
    let port = free_port();
    let mut d = Command::new(BIN)
        .args(["run", "--config", "config/default.toml", "--rate", "max", "--stay", "--no-record"])
        .args(["--bus-prefix", &unique_prefix("query")])
        .args(["--listen", &format!("tcp/127.0.0.1:{port}")])
        .current_dir(root())
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    // `None` while the daemon is not listening yet
    let try_ask = |item: &str, store: &str| -> Option<serde_json::Value> {
        let o = Command::new(BIN)
            .args(["query", item, "--store", store, "--json", "--timeout-ms", "1000"])
            .args(["--connect", &format!("tcp/127.0.0.1:{port}")])
            .output()
            .unwrap();
        o.status.success().then(|| serde_json::from_slice(&o.stdout).unwrap())
    };
    // (exit status, JSON printed)
    let ask = |item: &str, store: &str| -> (Option<i32>, String) {
        let o = Command::new(BIN)
            .args(["query", item, "--store", store, "--json", "--timeout-ms", "1000"])
            .args(["--connect", &format!("tcp/127.0.0.1:{port}")])
            .output()
            .unwrap();
        (o.status.code(), String::from_utf8_lossy(&o.stdout).trim().to_string())
    };
    // a plural, upper case: the map's "copperleaf battery 1l" (the demo's product)
    let t0 = std::time::Instant::now();
    let found = loop {
        let v = try_ask("Copperleaf Batteries 1L", "demo-store").unwrap_or_default();
        let answered = |a: &Vec<serde_json::Value>| {
            a.iter().any(|m| m["refined"] == true && m["store_map"].is_null())
                && a.iter().any(|m| !m["store_map"].is_null())
        };
        if v.as_array().is_some_and(answered) {
            break v;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(90),
            "no loop-closed map and store map answered: {v}"
        );
        std::thread::sleep(Duration::from_millis(500));
    };
    // the store map's answer first (the one every run makes better): the demo's one run made it
    let s = &found[0];
    assert_eq!(s["item"], "copperleaf battery 1l", "{found}");
    let facts = &s["store_map"];
    assert_eq!((facts["status"].as_str(), facts["runs_seen"].as_u64()), (Some("new"), Some(1)));
    assert_eq!(facts["runs"], 1, "{s}");
    let m = found.as_array().unwrap().iter().find(|m| m["store_map"].is_null()).unwrap();
    // one run: the store map's place is that run's
    let gap = (s["x"].as_f64().unwrap() - m["x"].as_f64().unwrap())
        .hypot(s["y"].as_f64().unwrap() - m["y"].as_f64().unwrap());
    assert!(gap < 0.01, "store map {s} against the run's map {m}");
    assert_eq!((m["store"].as_str(), m["robot"].as_str()), (Some("demo-store"), Some("robot-1")));
    assert_eq!(m["item"], "copperleaf battery 1l");
    assert!(m["observations"].as_u64().unwrap() >= 2);
    // near its true place on the demo's shelves
    let truth: Vec<pb::ProductList> =
        decoded(&root().join("data/demo.mcap"), names::TRUTH_PRODUCTS.mcap);
    let norm = piggyback_mapping::names::normalize;
    let p = truth[0].products.iter().find(|p| norm(&p.name) == "copperleaf battery 1l");
    let p = p.unwrap().position.unwrap();
    let err = (m["x"].as_f64().unwrap() - p.x).hypot(m["y"].as_f64().unwrap() - p.y);
    assert!(err < 2.0, "{err} m from its true place: {m}");
    // the monitor's look at the fleet: this robot, its run, captures, map and stages
    let o = Command::new(BIN)
        .args(["monitor", "--once", "--json", "--connect", &format!("tcp/127.0.0.1:{port}")])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let robots: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    let r = &robots[0];
    assert_eq!(robots.as_array().unwrap().len(), 1, "{robots}");
    assert_eq!((r["store"].as_str(), r["robot"].as_str()), (Some("demo-store"), Some("robot-1")));
    assert!(r["captures"].as_u64().unwrap() >= 20, "{r}");
    assert!(r["map_items"].as_u64().unwrap() >= 20, "{r}");
    assert_eq!(r["stages_running"], r["stages"], "{r}");
    assert!(r["distance_m"].as_f64().unwrap() > 20.0, "{r}");
    assert_eq!(r["trajectory_refined"], true, "{r}");
    // and its store map: the demo's one run, all of it new
    assert_eq!(r["store_map_items"], r["map_items"], "{r}");
    assert_eq!(r["store_map_runs"], 1, "{r}");
    let changes = r["store_changes"].as_str().unwrap();
    assert!(changes.ends_with(&format!("aligned, {} new", r["map_items"])), "{r}");
    // another store has no robot to answer: 4; an item nobody saw is not found: 1, as grep
    assert_eq!(ask("Copperleaf Batteries 1L", "store-12").0, Some(4));
    assert_eq!(ask("toothpaste", "demo-store"), (Some(1), "[]".to_string()));
    // one word of a name finds it
    let (code, json) = ask("battery", "demo-store");
    assert_eq!(code, Some(0));
    assert!(json.contains("copperleaf battery 1l"), "{json}");
    unsafe { libc::kill(d.id() as i32, libc::SIGTERM) };
    assert!(wait_exit(&mut d, Duration::from_secs(30)).success());
}

/// Issue 30: `piggyback calibrate` on the demo, given the field of view and the position the
/// simulator used, finds the camera's rotation on the robot from the IMU alone: against the
/// recording's own `camera_info` (the simulator's truth, which calibrate does not read), the
/// intrinsics are the same and the rotation is within 2°. `--write` puts it into a config that
/// `config check` passes and the mapping stage reads.
#[test]
fn calibrate_finds_the_demo_cameras_rotation_from_the_imu() {
    use nalgebra::{Quaternion, UnitQuaternion};
    let demo = root().join("data/demo.mcap");
    let infos: Vec<pb::CameraInfo> = decoded(&demo, names::CAMERA_INFO.mcap);
    let truth = &infos[0];
    let hfov = 2.0 * (f64::from(truth.width) / 2.0 / truth.fx).atan().to_degrees();
    let t = truth.base_t_optical.unwrap();
    let dir = tempfile::tempdir().unwrap();
    let cfg = dir.path().join("robot.toml");
    let default = std::fs::read_to_string(root().join("config/default.toml")).unwrap();
    std::fs::write(&cfg, default.replace("\"models/", &format!("\"{}/models/", root().display())))
        .unwrap();
    let o = Command::new(BIN)
        .arg("calibrate")
        .arg(&demo)
        .args(["--hfov-deg", &hfov.to_string()])
        .arg(format!("--position-m={},{},{}", t.x, t.y, t.z))
        .arg("--config")
        .arg(&cfg)
        .args(["--write", "--json"])
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let c: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(c["width"], truth.width);
    assert!((c["fx"].as_f64().unwrap() - truth.fx).abs() < 1e-6 * truth.fx, "{c}");
    let q = |v: [f64; 4]| UnitQuaternion::from_quaternion(Quaternion::new(v[3], v[0], v[1], v[2]));
    let got: Vec<f64> =
        c["base_q_optical_xyzw"].as_array().unwrap().iter().map(|x| x.as_f64().unwrap()).collect();
    let tq = truth.base_q_optical.unwrap();
    let angle =
        q([got[0], got[1], got[2], got[3]]).angle_to(&q([tq.x, tq.y, tq.z, tq.w])).to_degrees();
    let (gq, tq) = (q([got[0], got[1], got[2], got[3]]), q([tq.x, tq.y, tq.z, tq.w]));
    let z = nalgebra::Vector3::z();
    assert!(
        angle < 2.0,
        "calibrated rotation {angle:.2}° from the truth (optical axis {:?} vs {:?}, picture down {:?} vs {:?}): {c}",
        gq * z,
        tq * z,
        gq * nalgebra::Vector3::y(),
        tq * nalgebra::Vector3::y()
    );
    // the written config passes the check, with the camera in its mapping stage
    let o = Command::new(BIN).args(["config", "check"]).arg(&cfg).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stdout));
    let text = std::fs::read_to_string(&cfg).unwrap();
    assert!(text.contains("[stages.config.camera]"), "{text}");
    assert!(text.starts_with("# piggyback daemon configuration"), "the file's comments went");
}

/// Issue 27: `eval --mapping` without model flags runs the rows it can and names the ones it
/// cannot (the paper's RAE-LC needs a rotation-equivariant model), as Table I does.
#[test]
fn eval_mapping_without_models_names_and_skips_the_rows_it_cannot_run() {
    let o = Command::new(BIN)
        .args(["eval", "--mapping"])
        .arg(root().join("data/demo.mcap"))
        .current_dir(root())
        .output()
        .unwrap();
    let out = String::from_utf8_lossy(&o.stdout);
    assert!(o.status.success(), "{}: {}", o.status, String::from_utf8_lossy(&o.stderr));
    assert!(out.contains("| Ground-truth poses |"), "{out}");
    assert!(out.contains("| Baseline"), "{out}");
    assert!(out.contains("not run: RAE-LC (K=5):"), "{out}");
    assert!(!out.contains("| RAE-LC"), "{out}");
}

/// RTE of the first grid of `row` in the `eval --json` report at `json`.
fn table_rte(json: &std::path::Path, row: &str) -> f64 {
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(json).unwrap()).unwrap();
    report["table"]
        .as_array()
        .unwrap()
        .iter()
        .find(|r| r["method"] == row)
        .unwrap_or_else(|| panic!("no row {row}: {report}"))["grids"][0]["rte_m"]
        .as_f64()
        .unwrap()
}

/// Issue 25: `eval --landmarks` adds Table I's row with the products as landmarks of the pose
/// graph, its captures from the config's capture stage; on the demo (3 minutes, one docked run)
/// it is measured at RTE@1 m 0.14 m against the pose graph's 0.44 m.
#[test]
fn eval_landmarks_adds_the_landmark_row_to_table_i() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("eval.json");
    let o = Command::new(BIN)
        .arg("eval")
        .arg(root().join("data/demo.mcap"))
        .args(["--config", "config/default.toml", "--model", "models/velocity-hacf.onnx"])
        .args(["--heading-model", "models/velocity-heading.onnx", "--heading-only"])
        .args(["--landmarks", "--grid", "1.0", "--json"])
        .arg(&json)
        .current_dir(root())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let graph = table_rte(&json, "Heading-frame network (K=1) + pose graph");
    let landmarks = table_rte(&json, "Heading-frame network (K=1) + pose graph + landmarks");
    assert!(landmarks < 0.6 * graph, "landmarks {landmarks} m, pose graph {graph} m");
    // --landmarks needs the loop-closed rows
    let o = Command::new(BIN)
        .args(["eval", "data/demo.mcap", "--landmarks", "--no-loop-closure"])
        .current_dir(root())
        .output()
        .unwrap();
    assert!(!o.status.success());
}

/// Issue 27: `replay --ensemble K` reaches the odometry's typed config (no TOML surgery): K
/// rotated copies of each window, which a heading-frame model refuses by name and the
/// rotation-equivariant one runs.
#[test]
fn replay_ensemble_reaches_the_odometry_config() {
    let dir = tempfile::tempdir().unwrap();
    let replay = |extra: &[&str], out: &str| {
        Command::new(BIN)
            .arg("replay")
            .arg(root().join("data/demo.mcap"))
            .arg("--out")
            .arg(dir.path().join(out))
            .args(extra)
            .env("PIGGYBACK_LOG_FORMAT", "json")
            .current_dir(root())
            .output()
            .unwrap()
    };
    let o = replay(&["--ensemble", "3"], "heading");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(!o.status.success(), "{err}");
    assert!(err.contains("set ensemble.k = 1"), "{err}");
    let cfg = dir.path().join("hacf.toml");
    let text = std::fs::read_to_string(root().join("config/default.toml"))
        .unwrap()
        .replace("models/velocity-heading.onnx", "models/velocity-hacf.onnx");
    std::fs::write(&cfg, text).unwrap();
    let cfg = cfg.display().to_string();
    let o = replay(&["--ensemble", "3", "--config", &cfg], "hacf");
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{err}");
    // the network runs the three rotated copies as one batch
    assert!(err.contains("\"batch\":3"), "{err}");
}

/// Issue 26: a store's two robots (`simulate --batch --robots 2`: the second docked at the far
/// wall, its recordings in its own dock's frame), two days of 4-minute runs, through `eval
/// --store-map`: every run is aligned to the one store map — the second robot's by its
/// products, a quarter turn and metres from the first's frame — and the store map, in the first
/// robot's frame, is scored against each run's truth moved there (measured: the second robot's
/// first run leaves it 0.48 m off, the last 0.21 m, against the first run's map 0.47 m).
#[test]
fn two_robots_of_a_store_make_one_store_map() {
    let dir = tempfile::tempdir().unwrap();
    let week = dir.path().join("week");
    let o = Command::new(BIN)
        .args(["simulate", "--batch", "--split", "test", "--store", "small-shop"])
        .args(["--first-index", "700", "--count", "4", "--robots", "2", "--day", "0"])
        .args(["--minutes", "4", "--image-size", "96", "--jpeg-quality", "40", "--end", "seated"])
        .arg("--out-dir")
        .arg(&week)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(week.join("manifest.json")).unwrap()).unwrap();
    let robots: Vec<u64> = manifest
        .as_array()
        .unwrap()
        .iter()
        .map(|e| e.get("robot").and_then(serde_json::Value::as_u64).unwrap_or(1))
        .collect();
    assert_eq!(robots, [1, 2, 1, 2]);
    let json = dir.path().join("store-map.json");
    let o = Command::new(BIN)
        .args(["eval", "--store-map"])
        .args((700..704).map(|i| week.join(format!("test-000{i}.mcap"))))
        .args(["--config", "config/default.toml"])
        .args(["--heading-model", "models/velocity-heading.onnx", "--json"])
        .arg(&json)
        .current_dir(root())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let runs = report["runs"].as_array().unwrap();
    assert_eq!(runs.len(), 4);
    let f = |r: &serde_json::Value, k: &str| r[k].as_f64().unwrap();
    for (k, r) in runs.iter().enumerate() {
        assert_eq!(r["aligned"], true, "run {k}: {r}");
        // the alignment's motion: "…, moved (x, y) m; …"
        let reason = r["reason"].as_str().unwrap();
        if k > 0 {
            let moved = reason.split("moved (").nth(1).and_then(|t| t.split(") m").next());
            let xy: Vec<f64> =
                moved.unwrap().split(", ").map(|v| v.parse::<f64>().unwrap()).collect();
            let far = xy[0].hypot(xy[1]);
            if robots[k] == 2 {
                assert!(far > 3.0, "run {k}: the second robot's dock is far: {reason}");
            } else {
                assert!(far < 1.0, "run {k}: from the store map's dock: {reason}");
            }
        }
        // in the first robot's frame: the second robot's truth moved there
        assert!(f(r, "store_error_m") < 0.8, "run {k}: {r}");
    }
    assert!(f(&runs[3], "store_error_m") < f(&runs[0], "run_error_m"), "{runs:?}");
}

/// Issue 26: `piggyback store-map export` on the file a daemon's store-map stage keeps: GeoJSON
/// and CSV a store manager opens, a PNG of the floor; a wrong file or store named as such.
#[test]
fn store_map_export_writes_geojson_csv_and_a_picture() {
    use piggyback_store_map::{RunInput, RunItem, Shot, StoreConfig, StoreMap};
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("store-map.redb");
    let mut m = StoreMap::new("store-12");
    let items: Vec<RunItem> = (0..12)
        .map(|k| RunItem {
            name: if k == 0 { "oat milk, barista".into() } else { format!("product {k}") },
            x: 1.0 + 1.5 * (k % 6) as f64,
            y: 2.0 + 3.0 * (k / 6) as f64,
            spread_m: 0.1,
            pictures: 4,
            sku: String::new(),
            shots: Vec::new(),
        })
        .collect();
    let caps = [Shot { x: 0.0, y: 0.0, yaw: 0.0 }];
    m.update(
        &RunInput { run_id: "r1", t_ns: 7, items: &items, captures: &caps, aisles: None },
        &StoreConfig::default(),
    );
    piggyback_store_map::persist::Maps::open(&file).unwrap().put(&m).unwrap();
    let out = dir.path().join("exports");
    // the store's aisles: the two shelf lines, their fronts at x = 0
    let aisles = dir.path().join("aisles.csv");
    std::fs::write(&aisles, "aisle,front_x,front_y,back_x,back_y\nA1,0,2,10,2\nA2,0,5,10,5\n")
        .unwrap();
    let o = Command::new(BIN)
        .args(["store-map", "export", "--file"])
        .arg(&file)
        .arg("--aisles")
        .arg(&aisles)
        .arg("--out")
        .arg(&out)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let geo: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("store-12.geojson")).unwrap())
            .unwrap();
    assert_eq!(geo["type"], "FeatureCollection");
    let f = geo["features"].as_array().unwrap();
    assert_eq!(f.len(), 12);
    assert_eq!(f[0]["properties"]["name"], "oat milk, barista");
    assert_eq!(f[0]["geometry"]["coordinates"], serde_json::json!([1.0, 2.0]));
    let csv = std::fs::read_to_string(out.join("store-12.csv")).unwrap();
    assert_eq!(csv.lines().count(), 13, "{csv}");
    assert!(csv.starts_with("name,sku,aisle,aisle_m,x_m,y_m,spread_m,status,"), "{csv}");
    assert!(csv.contains("\n\"oat milk, barista\",,A1,1.00,1.000,2.000,"), "quoted: {csv}");
    assert!(csv.contains("\nproduct 7,,A2,2.50,2.500,5.000,"), "{csv}");
    assert_eq!(f[7]["properties"]["aisle"], "A2");
    let png = std::fs::read(out.join("store-12.png")).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    // no such file, no such store: bad input (4), named
    let run = |args: &[&str]| {
        let o = Command::new(BIN).args(args).output().unwrap();
        (o.status.code(), String::from_utf8_lossy(&o.stderr).into_owned())
    };
    let missing = dir.path().join("nope.redb");
    let (code, err) =
        run(&["store-map", "export", "--file", missing.to_str().unwrap(), "--out", "x"]);
    assert_eq!(code, Some(4), "{err}");
    assert!(err.contains("nope.redb: no such file"), "{err}");
    let (code, err) = run(&[
        "store-map",
        "export",
        "--file",
        file.to_str().unwrap(),
        "--store",
        "store-13",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, Some(4), "{err}");
    assert!(err.contains("no store map of store \"store-13\" (it has: store-12)"), "{err}");
    // an aisles file without the columns: bad input, the file and the fix named
    std::fs::write(&aisles, "name,x,y\n").unwrap();
    let (code, err) = run(&[
        "store-map",
        "export",
        "--file",
        file.to_str().unwrap(),
        "--aisles",
        aisles.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert_eq!(code, Some(4), "{err}");
    assert!(err.contains("aisles.csv") && err.contains("it needs aisle,front_x"), "{err}");
}

/// Issue 29: training's trajectory score (`training/trajectory_score.py`, what `train.py
/// --val-runs` scores every candidate with) runs `piggyback eval --row` and reads its JSON: on
/// the demo it gives exactly Table I's RAE (K=5) row; `--row` keeps only that row and names a
/// row that does not exist.
#[test]
fn the_training_trajectory_score_is_the_eval_row() {
    let Some(py) = python() else { return };
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("eval.json");
    let eval = |row: &str| {
        Command::new(BIN)
            .arg("eval")
            .arg(root().join("data/demo.mcap"))
            .args(["--model", "models/velocity-hacf.onnx", "--no-loop-closure", "--grid", "1.0"])
            .args(["--row", row, "--json"])
            .arg(&json)
            .current_dir(root())
            .output()
            .unwrap()
    };
    let o = eval("RAE (K=5)");
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    let table = report["table"].as_array().unwrap();
    assert_eq!(table.len(), 1, "{report}");
    assert_eq!(table[0]["method"], "RAE (K=5)");
    let direct = table[0]["grids"][0]["rte_m"].as_f64().unwrap();
    assert!(direct > 0.0 && direct.is_finite());

    let o = Command::new(py)
        .arg("training/trajectory_score.py")
        .args(["--piggyback", BIN, "--model", "models/velocity-hacf.onnx", "--kind", "hacf"])
        .arg(root().join("data/demo.mcap"))
        .current_dir(root())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let score: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(score["row"], "RAE (K=5)");
    assert_eq!(score["runs"], 1);
    assert_eq!(score["rte_m"].as_f64(), Some(direct));

    let o = eval("RAE (K=7)");
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("no such row") && err.contains("\"RoNIN (K=1)\""), "{err}");
}

/// `eval --velocities`: velocities computed outside the stage (here the truth's, as `dataset
/// export` writes the targets, keyed by the windows' times) run through the same filter. They
/// must give a better path than the shipped network, and a folder without a recording's file
/// stops the eval naming that file.
#[test]
fn velocities_computed_elsewhere_are_scored_by_the_same_filter() {
    let dir = tempfile::tempdir().unwrap();
    let windows = dir.path().join("windows");
    let o = Command::new(BIN)
        .args(["dataset", "export", "data/demo.mcap", "--stride", "5", "--split", "test", "-o"])
        .arg(&windows)
        .current_dir(root())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let bytes = |name: &str| std::fs::read(windows.join(name)).unwrap();
    let targets: Vec<f32> = bytes("demo.targets.f32")
        .chunks(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    let times: Vec<u64> = bytes("demo.t_end_ns.u64")
        .chunks(8)
        .map(|b| u64::from_le_bytes(b.try_into().unwrap()))
        .collect();
    assert_eq!(targets.len(), 2 * times.len());
    assert!(times.len() > 1000 && times.windows(2).all(|w| w[1] > w[0]));
    let truth = dir.path().join("truth");
    std::fs::create_dir_all(&truth).unwrap();
    let mut csv = String::from("t_ns,vx,vy,cov_xx,cov_xy,cov_yy\n");
    for (t, v) in times.iter().zip(targets.chunks(2)) {
        csv.push_str(&format!("{t},{},{},0.0001,0,0.0001\n", v[0], v[1]));
    }
    std::fs::write(truth.join("demo.velocities.csv"), csv).unwrap();

    let json = dir.path().join("eval.json");
    let o = Command::new(BIN)
        .args(["eval", "data/demo.mcap", "--model", "models/velocity-hacf.onnx"])
        .args([
            "--no-loop-closure",
            "--grid",
            "1.0",
            "--row",
            "RAE (K=5)",
            "--row",
            "Velocities: truth",
        ])
        .arg("--velocities")
        .arg(&truth)
        .arg("--json")
        .arg(&json)
        .current_dir(root())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let (network, recorded) =
        (table_rte(&json, "RAE (K=5)"), table_rte(&json, "Velocities: truth"));
    // the truth's velocities still carry VQF's heading drift and the window's lag
    assert!(recorded < 0.5 * network && recorded > 0.0, "truth {recorded} m, network {network} m");

    // a file made for another time: every step predict-only, and the run's log says so
    let elsewhere = dir.path().join("elsewhere");
    std::fs::create_dir_all(&elsewhere).unwrap();
    let shifted: String = std::fs::read_to_string(truth.join("demo.velocities.csv"))
        .unwrap()
        .lines()
        .enumerate()
        .map(|(i, l)| match l.split_once(',') {
            Some((t, rest)) if i > 0 => {
                format!("{},{rest}\n", t.parse::<u64>().unwrap() + 3_600_000_000_000)
            }
            _ => format!("{l}\n"),
        })
        .collect();
    std::fs::write(elsewhere.join("demo.velocities.csv"), shifted).unwrap();
    let o = Command::new(BIN)
        .args(["eval", "data/demo.mcap", "--no-loop-closure", "--grid", "1.0"])
        .args(["--row", "Velocities: elsewhere", "--velocities"])
        .arg(&elsewhere)
        .current_dir(root())
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("had no line for more than a tenth of the run's poses"), "{err}");

    let empty = dir.path().join("empty");
    std::fs::create_dir_all(&empty).unwrap();
    let o = Command::new(BIN)
        .args(["eval", "data/demo.mcap", "--no-loop-closure", "--velocities"])
        .arg(&empty)
        .current_dir(root())
        .output()
        .unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("demo.velocities.csv") && err.contains("cannot read the velocity file"),
        "{err}"
    );
}

/// `dataset export` reads a recording as a daemon source does: a phone's 400 Hz IMU goes
/// through the resampler onto the stage's 50 Hz (on its 20-ms grid), and gives the windows and
/// targets of the same draw recorded at 50 Hz.
#[test]
fn a_400_hz_phone_is_exported_through_the_resampler() {
    let dir = tempfile::tempdir().unwrap();
    let export = |hz: &str| {
        let rec = dir.path().join(format!("r{hz}.mcap"));
        let o = Command::new(BIN)
            .args(["simulate", "--minutes", "1", "--seed", "5", "--fps", "0", "--imu-rate-hz", hz])
            .arg("-o")
            .arg(&rec)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let out = dir.path().join(format!("w{hz}"));
        let o = Command::new(BIN)
            .args(["dataset", "export", "--split", "train", "-o"])
            .arg(&out)
            .arg(&rec)
            .current_dir(root())
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let read = |name: String| std::fs::read(out.join(name)).unwrap();
        let times: Vec<u64> = read(format!("r{hz}.t_end_ns.u64"))
            .chunks(8)
            .map(|b| u64::from_le_bytes(b.try_into().unwrap()))
            .collect();
        let targets: Vec<f32> = read(format!("r{hz}.targets.f32"))
            .chunks(4)
            .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
            .collect();
        (times, targets)
    };
    let (t400, y400) = export("400");
    let (t50, y50) = export("50");
    assert!(t400.len() > 200 && t400.len() == t50.len(), "{} vs {}", t400.len(), t50.len());
    assert!(t400.iter().all(|t| t % 20_000_000 == 0), "the resampler's grid");
    let worst = y400.iter().zip(&y50).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(worst < 0.03, "targets differ by up to {worst} m/s");
}

/// `training/reproduce.sh`'s torch-free steps, tiny: the widened simulator's runs (bounce at
/// 100 Hz, diagonal aisles at 200 Hz, turned docks and lanes at 400 Hz) are simulated and
/// exported through the resampler into one window set the trainer reads.
#[test]
fn the_training_command_simulates_and_exports_the_widened_runs() {
    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    for step in ["simulate", "export"] {
        let o = Command::new("bash")
            .arg("training/reproduce.sh")
            .arg(&data)
            .env("STEP", step)
            .env("PIGGYBACK", BIN)
            .env("PY", "no-python-here")
            .envs([("TRAIN_RUNS", "2"), ("VAL_RUNS", "1"), ("EVAL_RUNS", "1"), ("WIDE", "1")])
            .envs([("WIDE_RUNS", "1"), ("RUN_MINUTES", "1"), ("JOBS", "2")])
            .current_dir(root())
            .output()
            .unwrap();
        assert!(o.status.success(), "{step}: {}", String::from_utf8_lossy(&o.stderr));
    }
    let manifest: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data.join("windows/manifest.json")).unwrap())
            .unwrap();
    let runs = manifest["runs"].as_array().unwrap();
    let split = |s: &str| runs.iter().filter(|r| r["split"] == s).count();
    // 2 lane runs + 2 bounce + 1 diagonal-aisle + 1 turned dock + 1 at 400 Hz; 1 + 4 bounce
    assert_eq!((split("train"), split("val")), (7, 5), "{manifest}");
    assert!(runs.iter().all(|r| r["windows"].as_u64().unwrap() > 100), "{manifest}");
    assert!(std::fs::read_dir(data.join("eval")).unwrap().count() >= 1);
}
