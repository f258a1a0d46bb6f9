//! Shared helpers of the end-to-end tests: recordings, configs, the real binary, loopback ports.
#![allow(dead_code)]
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use piggyback_proto::names;
use piggyback_proto::pb;
use piggyback_recording::{Reader, Writer, WriterOptions};

pub const BIN: &str = env!("CARGO_BIN_EXE_piggyback");

/// The workspace root.
pub fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A free TCP port on 127.0.0.1.
pub fn free_port() -> u16 {
    // never the same port twice in one test binary: the port is free when handed out, not
    // after, and two tests running at once could be handed one port (then one's HTTP client
    // talks to the other's zenoh listener, which closes without an answer)
    static HANDED: std::sync::Mutex<Vec<u16>> = std::sync::Mutex::new(Vec::new());
    loop {
        let p = TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .map(|a| a.port())
            .expect("a free loopback port");
        let mut handed = HANDED.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
        if !handed.contains(&p) {
            handed.push(p);
            return p;
        }
    }
}

/// A free TCP port on 127.0.0.1 below the ephemeral range (Linux: 32768 and up), for a server
/// a test stops and starts again on the same port: while it is down, no other test's
/// [`free_port`] can be handed the port, and no other test's `reusable_port` either (each is
/// handed once per test binary: a port free while one test's router was down was once handed
/// to another test, whose router then answered the first test's queries).
pub fn reusable_port() -> u16 {
    static HANDED: std::sync::Mutex<Vec<u16>> = std::sync::Mutex::new(Vec::new());
    let mut handed = HANDED.lock().unwrap_or_else(std::sync::PoisonError::into_inner);
    let start = 20_000 + (std::process::id() % 5_000) as u16 * 2;
    let p = (start..32_000)
        .chain(20_000..start)
        .find(|p| !handed.contains(p) && TcpListener::bind(("127.0.0.1", *p)).is_ok())
        .expect("a free loopback port below the ephemeral range");
    handed.push(p);
    p
}

/// A bus prefix no other test or daemon uses (tests run in parallel).
pub fn unique_prefix(tag: &str) -> String {
    static N: std::sync::atomic::AtomicUsize = std::sync::atomic::AtomicUsize::new(0);
    let n = N.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    format!("pbt_{tag}_{}_{n}_", std::process::id())
}

/// Writes a synthetic recording: `n_imu` IMU samples at 50 Hz and a frame every 5th sample,
/// each frame `frame_bytes` long with a recognisable pattern.
pub fn write_recording(path: &Path, n_imu: u64, frame_bytes: usize) -> Vec<pb::ImuSample> {
    let mut w = Writer::create(path, WriterOptions::default()).expect("create recording");
    let t0 = 1_750_000_000_000_000_000u64;
    let mut out = Vec::new();
    for i in 0..n_imu {
        let t = t0 + i * 20_000_000;
        let s = pb::ImuSample {
            t_ns: t,
            seq: i,
            acc: Some(pb::Vector3 { x: 0.01 * (i as f64 * 0.1).sin(), y: 0.0, z: 9.81 }),
            gyr: Some(pb::Vector3 { x: 0.0, y: 0.0, z: 0.05 }),
        };
        w.write(names::IMU.mcap, t, &s).expect("write imu");
        out.push(s);
        if frame_bytes > 0 && i % 5 == 0 {
            let data: Vec<u8> = (0..frame_bytes).map(|k| ((k as u64 + i) % 251) as u8).collect();
            let f = pb::Frame {
                t_ns: t,
                seq: i / 5,
                width: 320,
                height: 240,
                encoding: pb::ImageEncoding::Jpeg as i32,
                data,
            };
            w.write(names::FRAME.mcap, t, &f).expect("write frame");
        }
    }
    w.finish().expect("finish recording");
    out
}

/// A daemon config for a test: own bus prefix, fleet on a free loopback port (or off), the
/// probe stage as a process.
pub fn write_config(
    dir: &Path,
    tag: &str,
    source: &Path,
    rate: &str,
    fleet_port: Option<u16>,
) -> PathBuf {
    let stages = format!(
        "[[stages]]\nname = \"probe\"\nkind = \"probe\"\nmode = \"process\"\n[stages.config]\nreport = \"{}\"\n",
        dir.join("probe.json").display()
    );
    write_config_with(dir, tag, source, rate, fleet_port, 3000, &stages)
}

/// Like [`write_config`] with other `[[stages]]` (TOML) and `supervisor.hang_timeout` (ms; a
/// stage that loads a model in a debug build needs longer than the probe).
pub fn write_config_with(
    dir: &Path,
    tag: &str,
    source: &Path,
    rate: &str,
    fleet_port: Option<u16>,
    hang_timeout_ms: u64,
    stages: &str,
) -> PathBuf {
    let fleet = match fleet_port {
        Some(p) => format!("enabled = true\nlisten = [\"tcp/127.0.0.1:{p}\"]"),
        None => "enabled = false".to_string(),
    };
    let rate = if rate == "max" { "\"max\"".to_string() } else { rate.to_string() };
    let text = format!(
        r#"
[daemon]
store = "test-store"
robot = "r1"
shutdown_timeout = 30000
[source]
path = "{src}"
rate = {rate}
[bus]
prefix = "{prefix}"
[recorder]
path = "{rec}"
flush_interval = 200
[fleet]
{fleet}
[supervisor]
hang_timeout = {hang_timeout_ms}
{stages}"#,
        src = source.display(),
        prefix = unique_prefix(tag),
        rec = dir.join("rec.mcap").display(),
    );
    let p = dir.join("config.toml");
    std::fs::write(&p, text).expect("write config");
    p
}

pub fn spawn_daemon(config: &Path, dir: &Path) -> Child {
    Command::new(BIN)
        .arg("run")
        .arg("--config")
        .arg(config)
        .current_dir(dir)
        .stdin(Stdio::null())
        .spawn()
        .expect("start piggyback")
}

/// Waits for `child` to exit, killing it after `timeout`.
pub fn wait_exit(child: &mut Child, timeout: Duration) -> std::process::ExitStatus {
    let deadline = Instant::now() + timeout;
    loop {
        if let Some(st) = child.try_wait().expect("wait") {
            return st;
        }
        if Instant::now() > deadline {
            let _ = child.kill();
            panic!("piggyback did not exit within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Child pids of `pid` (Linux `/proc`).
pub fn children(pid: u32) -> Vec<u32> {
    let mut out = Vec::new();
    let Ok(tasks) = std::fs::read_dir(format!("/proc/{pid}/task")) else { return out };
    for t in tasks.flatten() {
        if let Ok(s) = std::fs::read_to_string(t.path().join("children")) {
            out.extend(s.split_whitespace().filter_map(|x| x.parse::<u32>().ok()));
        }
    }
    out.sort_unstable();
    out.dedup();
    out
}

/// Whether `pid` runs a stage: its environment names one (`runner::env::NAME`, which the
/// supervisor sets on every stage process and on nothing else it starts, e.g. the lean stage
/// executable's `--source-id` check, nor a fork before its exec).
pub fn is_stage_process(pid: u32) -> bool {
    let var = format!("{}=", piggyback_sdk::runner::env::NAME);
    std::fs::read(format!("/proc/{pid}/environ"))
        .is_ok_and(|env| env.split(|b| *b == 0).any(|kv| kv.starts_with(var.as_bytes())))
}

/// Waits until `pid` has a child stage process other than those in `not`; returns it.
pub fn wait_child(pid: u32, not: &[u32], timeout: Duration) -> Option<u32> {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if let Some(c) =
            children(pid).into_iter().find(|c| !not.contains(c) && is_stage_process(*c))
        {
            return Some(c);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    None
}

/// The Python interpreter with the project's test packages, if any (`PIGGYBACK_PYTHON`).
/// With `PIGGYBACK_REQUIRE_PYTHON=1` (CI) a missing interpreter fails instead of skipping.
pub fn python() -> Option<PathBuf> {
    let p = std::env::var_os("PIGGYBACK_PYTHON").map(PathBuf::from).or_else(|| {
        let v = root().join(".venv/bin/python");
        v.exists().then_some(v)
    });
    if p.is_none() && std::env::var("PIGGYBACK_REQUIRE_PYTHON").as_deref() == Ok("1") {
        panic!(
            "PIGGYBACK_REQUIRE_PYTHON=1 but no interpreter: set PIGGYBACK_PYTHON or run .ci/run's venv step"
        );
    }
    if p.is_none() {
        eprintln!(
            "SKIP: no Python with the test packages (set PIGGYBACK_PYTHON, or create .venv as .ci/run does)"
        );
    }
    p
}

/// The messages of `topic` in a recording, decoded.
pub fn decoded<M: prost::Message + prost::Name + Default>(path: &Path, topic: &str) -> Vec<M> {
    let r = Reader::open(path).expect("recording opens");
    r.messages()
        .expect("stream")
        .map(|m| m.expect("message"))
        .filter(|m| &*m.topic == topic)
        .map(|m| m.decode(path).expect("decodes"))
        .collect()
}

/// The encoded payloads of `topic` in a recording, in file order.
pub fn raw(path: &Path, topic: &str) -> Vec<Vec<u8>> {
    let r = Reader::open(path).expect("recording opens");
    r.messages()
        .expect("stream")
        .map(|m| m.expect("message"))
        .filter(|m| &*m.topic == topic)
        .map(|m| m.data)
        .collect()
}

/// How many messages of `topic` a recording holds (up to any damage).
pub fn recorded(path: &Path, topic: &str) -> usize {
    let r = Reader::open(path).expect("recording opens");
    r.messages().expect("stream").filter_map(Result::ok).filter(|m| &*m.topic == topic).count()
}
