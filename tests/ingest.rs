//! End-to-end tests of the live sources (issue 15): a recording streamed over zenoh by the
//! reference publisher gives `replay`'s trajectory; a 400 Hz recording gives the 50 Hz one's
//! within tolerance; Sensor Logger HTTP pushes give the trajectory of the zip import of the same
//! readings, and bad requests are refused without harm. All on loopback.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test code: a panic is the failure report

mod common;

use std::io::{Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;

use common::*;
use piggyback_proto::names;
use piggyback_proto::pb;

fn simulate(dir: &Path, name: &str, args: &[&str]) -> PathBuf {
    let out = dir.join(name);
    let o = Command::new(BIN)
        .arg("simulate")
        .args(args)
        .arg("-o")
        .arg(&out)
        .current_dir(dir)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    out
}

/// A config running the shipped odometry on a `kind` source (`extra` goes into `[source]`).
fn live_config(dir: &Path, tag: &str, kind: &str, extra: &str, port: u16) -> PathBuf {
    let model = root().join("models/velocity-heading.onnx");
    let stages = format!(
        "[[stages]]\nname = \"odometry\"\nkind = \"rae-odometry\"\nmode = \"thread\"\n[stages.config]\nmodel = \"{}\"\n",
        model.display()
    );
    let cfg =
        write_config_with(dir, tag, Path::new("unused.mcap"), "1", Some(port), 20000, &stages);
    let text = std::fs::read_to_string(&cfg).unwrap();
    let text = text
        .replace("[source]\n", &format!("[source]\nkind = \"{kind}\"\n"))
        .replace("[bus]\n", &format!("{extra}\n[bus]\n"));
    std::fs::write(&cfg, text).unwrap();
    cfg
}

fn replay(input: &Path, cfg: &Path, out: &Path) -> serde_json::Value {
    let o = Command::new(BIN)
        .arg("replay")
        .arg(input)
        .arg("--out")
        .arg(out)
        .arg("--config")
        .arg(cfg)
        .arg("--no-loop-closure")
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap()
}

fn last_ingest(rec: &Path) -> pb::IngestStatus {
    let status: Vec<pb::DaemonStatus> = decoded(rec, names::STATUS.mcap);
    status.iter().rev().find_map(|s| s.ingest.clone()).expect("an ingest status")
}

fn assert_same_poses(live: &Path, replayed: &Path) {
    let (a, b) = (raw(live, names::POSE.mcap), raw(replayed, names::POSE.mcap));
    assert!(a.len() > 150, "{} live poses", a.len());
    assert_eq!(a.len(), b.len(), "live {} vs replay {} poses", a.len(), b.len());
    let first_diff = a.iter().zip(&b).position(|(x, y)| x != y);
    if let Some(i) = first_diff {
        use prost::Message;
        let (x, y) =
            (pb::Pose2D::decode(&a[i][..]).unwrap(), pb::Pose2D::decode(&b[i][..]).unwrap());
        panic!("live and replay poses differ from pose {i}: {x:?} vs {y:?}");
    }
}

#[test]
fn a_recording_streamed_over_zenoh_at_real_time_gives_the_replay_trajectory() {
    let dir = tempfile::tempdir().unwrap();
    let src = simulate(
        dir.path(),
        "sim.mcap",
        &["--minutes", "0.5", "--seed", "11", "--fps", "5", "--image-size", "96"],
    );
    let port = free_port();
    let cfg = live_config(dir.path(), "zin", "zenoh", "", port);
    let mut daemon = spawn_daemon(&cfg, dir.path());
    let o = Command::new(BIN)
        .arg("stream")
        .arg(&src)
        .args(["--store", "test-store", "--robot", "r1", "--rate", "1", "--json"])
        .arg("--connect")
        .arg(format!("tcp/127.0.0.1:{port}"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let sent: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    // it ran at real time: the wall time covers the data's span
    let (span, wall) = (sent["span_s"].as_f64().unwrap(), sent["wall_s"].as_f64().unwrap());
    assert!(span > 20.0 && wall >= span * 0.98, "{sent}");
    let st = wait_exit(&mut daemon, Duration::from_secs(120));
    assert!(st.success(), "{st}");
    let live = dir.path().join("rec.mcap");
    let out = dir.path().join("replayed");
    replay(&src, &cfg, &out);
    assert_same_poses(&live, &out.join("outputs.mcap"));
    // every frame made it, and the feed's figures are in status
    let frames_in = recorded(&src, names::FRAME.mcap);
    assert!(frames_in > 50);
    assert_eq!(recorded(&live, names::FRAME.mcap), frames_in);
    let ing = last_ingest(&live);
    assert_eq!(ing.transport, "zenoh");
    assert_eq!(ing.batches, sent["batches"].as_u64().unwrap(), "{ing:?}");
    assert_eq!((ing.late, ing.duplicate_batches, ing.rejected), (0, 0, 0), "{ing:?}");
    assert_eq!(ing.rate_mode, "native");
    assert_eq!(ing.frames as usize, frames_in);
    // the sender's clock is the recording's: streamed at 1×, receiver − sender is about
    // (the wall clock − the last sample's time) at the end
    let imu: Vec<pb::ImuSample> = decoded(&src, names::IMU.mcap);
    let now_s =
        std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs_f64();
    let want = now_s - imu.last().unwrap().t_ns as f64 * 1e-9;
    assert!((ing.clock_offset_s - want).abs() < 30.0, "{} vs {want}: {ing:?}", ing.clock_offset_s);
}

#[test]
fn a_phone_clock_set_an_hour_ahead_and_back_mid_stream_keeps_the_trajectory() {
    // issue 28, faults on purpose: the phone's clock set by an hour mid-run, and back
    let dir = tempfile::tempdir().unwrap();
    let src = simulate(dir.path(), "sim.mcap", &["--minutes", "0.5", "--seed", "12", "--fps", "0"]);
    let port = free_port();
    let cfg = live_config(dir.path(), "zstep", "zenoh", "", port);
    let mut daemon = spawn_daemon(&cfg, dir.path());
    let o = Command::new(BIN)
        .arg("stream")
        .arg(&src)
        .args(["--store", "test-store", "--robot", "r1", "--rate", "1"])
        .args(["--clock-step", "10:3600", "--clock-step", "20:-3600"])
        .arg("--connect")
        .arg(format!("tcp/127.0.0.1:{port}"))
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let st = wait_exit(&mut daemon, Duration::from_secs(120));
    assert!(st.success(), "{st}");
    let live = dir.path().join("rec.mcap");
    let ing = last_ingest(&live);
    assert_eq!(ing.clock_steps, 2, "both steps seen: {ing:?}");
    // no hour's gap and no hour of samples dropped as going back: the stream goes on
    let status: Vec<pb::DaemonStatus> = decoded(&live, names::STATUS.mcap);
    let input = status.iter().rev().find_map(|s| s.input).expect("the input's figures");
    assert!(input.longest_gap_s < 0.1, "{input:?}");
    let (sent, got) = (recorded(&src, names::IMU.mcap), recorded(&live, names::IMU.mcap));
    assert!(got + 10 >= sent && got <= sent, "{got} of {sent} samples: {input:?} {ing:?}");
    let span = |rec: &Path| {
        let imu: Vec<pb::ImuSample> = decoded(rec, names::IMU.mcap);
        (imu.last().unwrap().t_ns - imu[0].t_ns) as f64 * 1e-9
    };
    let (sent_s, got_s) = (span(&src), span(&live));
    assert!(
        (got_s - sent_s).abs() < 0.5,
        "the stream's time spans the file's: {got_s} vs {sent_s} s"
    );
    // and the trajectory is the unstepped one's, to the transport's jitter
    let out = dir.path().join("replayed");
    replay(&src, &cfg, &out);
    let (a, b): (Vec<pb::Pose2D>, Vec<pb::Pose2D>) =
        (decoded(&live, names::POSE.mcap), decoded(&out.join("outputs.mcap"), names::POSE.mcap));
    assert!(a.len() > 100 && a.len().abs_diff(b.len()) <= 2, "{} vs {} poses", a.len(), b.len());
    let (p, q) = (a.last().unwrap(), b.last().unwrap());
    let d = ((p.x - q.x).powi(2) + (p.y - q.y).powi(2)).sqrt();
    assert!(d < 0.05, "the end differs by {d:.3} m: {p:?} vs {q:?}");
}

#[test]
fn a_400_hz_recording_is_resampled_to_the_50_hz_trajectory_within_tolerance() {
    let dir = tempfile::tempdir().unwrap();
    let common = ["--minutes", "3", "--seed", "5", "--fps", "0"];
    let a = simulate(dir.path(), "a50.mcap", &common);
    let mut args = common.to_vec();
    args.extend(["--imu-rate-hz", "400"]);
    let b = simulate(dir.path(), "a400.mcap", &args);
    // the same draw: every 50 Hz sample is in the 400 Hz run, unchanged
    let s50: Vec<pb::ImuSample> = decoded(&a, names::IMU.mcap);
    let s400: Vec<pb::ImuSample> = decoded(&b, names::IMU.mcap);
    assert!(s400.len() > 7 * s50.len(), "{} vs {}", s400.len(), s50.len());
    let by_t: std::collections::HashMap<u64, &pb::ImuSample> =
        s400.iter().map(|s| (s.t_ns, s)).collect();
    for s in &s50 {
        let o = by_t.get(&s.t_ns).expect("the 50 Hz sample's time in the 400 Hz run");
        assert_eq!((o.acc, o.gyr), (s.acc, s.gyr));
    }
    let cfg = live_config(dir.path(), "r400", "mcap", "", free_port());
    let ra = replay(&a, &cfg, &dir.path().join("o50"));
    let rb = replay(&b, &cfg, &dir.path().join("o400"));
    assert_eq!(ra["imu_rate"]["mode"], "native", "{}", ra["imu_rate"]);
    assert_eq!(rb["imu_rate"]["mode"], "filtered", "{}", rb["imu_rate"]);
    let tum = |p: PathBuf| -> Vec<[f64; 3]> {
        std::fs::read_to_string(p)
            .unwrap()
            .lines()
            .filter(|l| !l.starts_with('#'))
            .map(|l| {
                let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
                [v[0], v[1], v[2]]
            })
            .collect()
    };
    let (ta, tb) =
        (tum(dir.path().join("o50/trajectory.tum")), tum(dir.path().join("o400/trajectory.tum")));
    let length: f64 = ta.windows(2).map(|w| (w[1][1] - w[0][1]).hypot(w[1][2] - w[0][2])).sum();
    assert!(length > 10.0, "{length}");
    // the 400 Hz trajectory at the 50 Hz one's times
    let mut worst: f64 = 0.0;
    let mut j = 0;
    for p in &ta {
        while j + 1 < tb.len() && tb[j + 1][0] <= p[0] {
            j += 1;
        }
        if j + 1 >= tb.len() || tb[j][0] > p[0] {
            continue;
        }
        let f = (p[0] - tb[j][0]) / (tb[j + 1][0] - tb[j][0]);
        let x = tb[j][1] + f * (tb[j + 1][1] - tb[j][1]);
        let y = tb[j][2] + f * (tb[j + 1][2] - tb[j][2]);
        worst = worst.max((p[1] - x).hypot(p[2] - y));
    }
    // measured 1.19 m over 25 m (4.8 %): the filter removes the aliased vibration that the
    // phone's plain decimation keeps, which the network partly reads as speed
    assert!(worst < 0.08 * length, "worst {worst:.2} m over {length:.1} m");
}

/// One Sensor Logger push body (the app's shape), the IMU of `samples` as its two streams
/// with their own timestamps: raw accelerometer at the sample time, gyroscope 2 ms later.
fn push_body(id: usize, samples: &[pb::ImuSample]) -> String {
    let mut payload = Vec::new();
    for s in samples {
        let (a, g) = (s.acc.unwrap(), s.gyr.unwrap());
        payload.push(format!(
            r#"{{"name":"accelerometeruncalibrated","time":{},"accuracy":3,"values":{{"z":{},"y":{},"x":{}}}}}"#,
            s.t_ns, a.z, a.y, a.x
        ));
        payload.push(format!(
            r#"{{"name":"gyroscope","time":{},"values":{{"x":{},"y":{},"z":{}}}}}"#,
            s.t_ns + 2_000_000,
            g.x,
            g.y,
            g.z
        ));
    }
    format!(
        r#"{{"messageId":{id},"sessionId":"test-session","deviceId":"test-phone","payload":[{}]}}"#,
        payload.join(",")
    )
}

/// The same readings as a Sensor Logger zip export.
fn export_zip(path: &Path, samples: &[pb::ImuSample]) {
    let f = std::fs::File::create(path).unwrap();
    let mut z = zip::ZipWriter::new(f);
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated);
    let t0 = samples[0].t_ns;
    z.start_file("AccelerometerUncalibrated.csv", opts).unwrap();
    writeln!(z, "time,seconds_elapsed,z,y,x").unwrap();
    for s in samples {
        let a = s.acc.unwrap();
        let el = (s.t_ns - t0) as f64 * 1e-9;
        writeln!(z, "{},{el},{},{},{}", s.t_ns, a.z, a.y, a.x).unwrap();
    }
    z.start_file("Gyroscope.csv", opts).unwrap();
    writeln!(z, "time,seconds_elapsed,z,y,x").unwrap();
    for s in samples {
        let g = s.gyr.unwrap();
        let el = (s.t_ns + 2_000_000 - t0) as f64 * 1e-9;
        writeln!(z, "{},{el},{},{},{}", s.t_ns + 2_000_000, g.z, g.y, g.x).unwrap();
    }
    z.start_file("Metadata.csv", opts).unwrap();
    writeln!(z, "version,device name,recording time,platform,appVersion,standardisation").unwrap();
    writeln!(z, "3,test-phone,2026-12-15_10-00-00,android,1.63,false").unwrap();
    z.finish().unwrap();
}

/// A simulated minute of a phone's 100 Hz IMU (seed `seed`, no camera), as its samples.
fn phone_imu(dir: &Path, seed: &str) -> Vec<pb::ImuSample> {
    let src = simulate(
        dir,
        "phone.mcap",
        &["--minutes", "1", "--seed", seed, "--fps", "0", "--imu-rate-hz", "100"],
    );
    decoded(&src, names::IMU.mcap)
}

/// Waits up to 20 s for the daemon's HTTP push endpoint on loopback `port`.
fn wait_for_endpoint(port: u16) {
    let up = (0..400).any(|_| {
        std::thread::sleep(Duration::from_millis(50));
        TcpStream::connect(("127.0.0.1", port)).is_ok()
    });
    assert!(up, "the endpoint did not come up");
}

/// One HTTP/1.1 request on loopback; the status code of the answer.
fn http(port: u16, head: &str, body: &[u8]) -> u16 {
    let mut s = TcpStream::connect(("127.0.0.1", port)).unwrap();
    s.set_read_timeout(Some(Duration::from_secs(20))).unwrap();
    s.write_all(head.as_bytes()).unwrap();
    let _ = s.write_all(body);
    let mut buf = [0u8; 64];
    let mut got = Vec::new();
    while got.len() < 12 {
        let n = s.read(&mut buf).unwrap();
        if n == 0 {
            break;
        }
        got.extend_from_slice(&buf[..n]);
    }
    let text = String::from_utf8_lossy(&got).to_string();
    text.split_whitespace()
        .nth(1)
        .and_then(|c| c.parse().ok())
        .unwrap_or_else(|| panic!("{text:?}"))
}

fn post(port: u16, path: &str, auth: &str, body: &[u8]) -> u16 {
    let head = format!(
        "POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n{auth}Content-Length: {}\r\nConnection: close\r\n\r\n",
        body.len()
    );
    http(port, &head, body)
}

#[test]
fn sensor_logger_pushes_give_the_zip_imports_trajectory_and_bad_requests_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let samples = phone_imu(dir.path(), "7");
    // the export, imported and replayed
    let zip = dir.path().join("export.zip");
    export_zip(&zip, &samples);
    let imported = dir.path().join("imported.mcap");
    let o = Command::new(BIN).arg("import").arg(&zip).arg("-o").arg(&imported).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let token = "0123456789abcdef0123456789abcdef";
    std::fs::write(dir.path().join("token"), format!("{token}\n")).unwrap();
    let port = free_port();
    let http_port = free_port();
    let cfg = live_config(
        dir.path(),
        "http",
        "http",
        &format!(
            "[source.http]\nlisten = \"127.0.0.1:{http_port}\"\ntoken_file = \"{}\"\nmax_body_bytes = 4000000",
            dir.path().join("token").display()
        ),
        port,
    );
    let mut daemon = spawn_daemon(&cfg, dir.path());
    wait_for_endpoint(http_port);
    // refusals first: none of them may hurt the stream that follows
    let body = push_body(0, &samples[..10]);
    assert_eq!(post(http_port, "/push", "", body.as_bytes()), 401);
    assert_eq!(post(http_port, "/push?token=wrong", "", body.as_bytes()), 401);
    assert_eq!(post(http_port, "/push", "Authorization: Bearer nope\r\n", body.as_bytes()), 401);
    assert_eq!(
        post(http_port, &format!("/push?token={token}"), "", b"{\"messageId\": 1, \"payl"),
        400
    );
    // a 100 MB body is refused from its header, unread (only 1 KB is ever sent)
    let head = format!(
        "POST /push?token={token} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 104857600\r\nConnection: close\r\n\r\n"
    );
    let t = std::time::Instant::now();
    assert_eq!(http(http_port, &head, &[b' '; 1024]), 413);
    assert!(t.elapsed() < Duration::from_secs(5));
    // a client without the token announcing a petabyte and sending none of it: refused at once
    // (the body is neither read nor drained), and the endpoint serves on
    let head = "POST /push HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 1000000000000000\r\n\r\n";
    let t = std::time::Instant::now();
    assert_eq!(http(http_port, head, b""), 401);
    assert!(t.elapsed() < Duration::from_secs(5));
    assert_eq!(http(http_port, "GET / HTTP/1.1\r\nHost: x\r\n\r\n", b""), 405);
    // eight requests mid-body take every slot: a ninth is told to come back (503, Retry-After),
    // and once they are gone the endpoint serves again
    let partial = format!(
        "POST /push?token={token} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 100\r\n\r\n{{\"messageId\""
    );
    let held: Vec<TcpStream> = (0..8)
        .map(|_| {
            let mut s = TcpStream::connect(("127.0.0.1", http_port)).unwrap();
            s.write_all(partial.as_bytes()).unwrap();
            s
        })
        .collect();
    std::thread::sleep(Duration::from_millis(300)); // their heads are read
    let busy = "POST /push HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: 0\r\n\r\n";
    assert_eq!(http(http_port, busy, b""), 503);
    drop(held);
    let freed = (0..50).any(|_| {
        std::thread::sleep(Duration::from_millis(100));
        http(http_port, "GET / HTTP/1.1\r\nHost: x\r\n\r\n", b"") == 405
    });
    assert!(freed, "the slots came back");
    // the stream: 0.5 s batches, some sent twice (a retry), with the token in the URL
    let mut retries = 0;
    for (i, chunk) in samples.chunks(50).enumerate() {
        let body = push_body(i, chunk);
        let path = format!("/push?token={token}");
        assert_eq!(post(http_port, &path, "", body.as_bytes()), 200);
        if i % 7 == 3 {
            assert_eq!(post(http_port, &path, "", body.as_bytes()), 200);
            retries += 1;
        }
    }
    assert_eq!(
        post(http_port, "/push/end", &format!("Authorization: Bearer {token}\r\n"), b""),
        200
    );
    let st = wait_exit(&mut daemon, Duration::from_secs(120));
    assert!(st.success(), "{st}");
    let live = dir.path().join("rec.mcap");
    let out = dir.path().join("replayed");
    let summary = replay(&imported, &cfg, &out);
    {
        let a: Vec<pb::ImuSample> = decoded(&live, names::IMU.mcap);
        let b: Vec<pb::ImuSample> = decoded(&imported, names::IMU.mcap);
        assert_eq!(a.len(), b.len());
        // the same samples (the bus numbers them its own way)
        let same =
            |x: &pb::ImuSample, y: &pb::ImuSample| (x.t_ns, x.acc, x.gyr) == (y.t_ns, y.acc, y.gyr);
        if let Some(i) = a.iter().zip(&b).position(|(x, y)| !same(x, y)) {
            panic!("IMU sample {i}: pushed {:?} vs imported {:?}", a[i], b[i]);
        }
    }
    assert_eq!(summary["imu_rate"]["mode"], "native", "{}", summary["imu_rate"]);
    assert_same_poses(&live, &out.join("outputs.mcap"));
    let ing = last_ingest(&live);
    assert_eq!(ing.transport, "http");
    // six refused requests, the busy one, and the eight that went away mid-body
    assert_eq!(ing.rejected, 6 + 1 + 8, "{ing:?}");
    assert_eq!(ing.late, 0, "{ing:?}");
    assert_eq!(ing.duplicate_batches, retries, "{ing:?}");
}

/// Issue 30: a phone whose push loses a 0.2 s batch in its first second, and sends a reading
/// the decoder cannot use, keeps its odometry: the stage runs through
/// the whole stream (before, the lost batch read as 41 Hz and parked it for the daemon's life),
/// the lost batch is a gap in the status, the bad reading one rejected reading (not its batch),
/// and the status gives the phone's own 100 Hz.
#[test]
fn a_push_stream_with_a_lost_batch_keeps_its_odometry() {
    let dir = tempfile::tempdir().unwrap();
    let samples = phone_imu(dir.path(), "8");
    let port = free_port();
    let http_port = free_port();
    let cfg = live_config(
        dir.path(),
        "http-lost",
        "http",
        &format!("[source.http]\nlisten = \"127.0.0.1:{http_port}\""),
        port,
    );
    let mut daemon = spawn_daemon(&cfg, dir.path());
    wait_for_endpoint(http_port);
    for (i, chunk) in samples.chunks(20).enumerate() {
        if i == 2 {
            continue; // 0.4–0.6 s never arrives
        }
        let mut body = push_body(i, chunk);
        if i == 5 {
            // one reading without its z (the rest of the batch is used)
            body = body.replacen(r#""values":{"z":"#, r#""values":{"q":"#, 1);
        }
        assert_eq!(post(http_port, "/push", "", body.as_bytes()), 200, "batch {i}");
    }
    assert_eq!(post(http_port, "/push/end", "", b""), 200);
    let st = wait_exit(&mut daemon, Duration::from_secs(120));
    assert!(st.success(), "{st}");
    let rec = dir.path().join("rec.mcap");
    let status: Vec<pb::DaemonStatus> = decoded(&rec, names::STATUS.mcap);
    let last = status.last().expect("a status");
    let odo = last.stages.iter().find(|s| s.name == "odometry").expect("the odometry stage");
    assert_ne!(odo.state(), pb::stage_status::State::Parked, "{odo:?}");
    assert!(odo.last_error.is_empty(), "{odo:?}");
    // poses over the whole minute, not only the first second
    let poses: Vec<pb::Pose2D> = decoded(&rec, names::POSE.mcap);
    let span_s = poses.last().unwrap().t_ns.saturating_sub(poses[0].t_ns) as f64 * 1e-9;
    assert!(span_s > 50.0, "poses over {span_s:.1} s: {odo:?} {:?} {:?}", last.input, last.ingest);
    let ing = last_ingest(&rec);
    assert!((ing.sender_rate_hz - 100.0).abs() < 1.0, "{ing:?}");
    assert_eq!(ing.rejected, 1, "{ing:?}");
    assert!(last.input.unwrap().gaps >= 1, "{:?}", last.input);
}
