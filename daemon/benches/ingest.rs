//! The zenoh ingest's cost and latency (issue 15). `piggyback stream --restamp` sends a phone's
//! 50 Hz IMU and 10 Hz 640×480 JPEG frames at real time, as a phone on NTP time would. They go
//! into a daemon with `source.kind = "zenoh"` whose only stage is the probe (a process). The
//! recorder is off.
//!
//! * CPU: the daemon's user + system time over the stream's wall time. It is read with
//!   `getrusage(RUSAGE_CHILDREN)` around the wait for the daemon, and includes the probe process
//!   the daemon waits for. The same daemon left idle for the same time is the baseline.
//! * Latency: the probe's IMU age at its input (p50, p99), that is the wall clock minus the
//!   sample's time. It includes the publisher's batch wait (up to 100 ms for a batch's first
//!   sample), the reorder window (100 ms) and the transport.
//!
//! `cargo bench -p piggyback --bench ingest` (release), or with `--profile dev` for the debug
//! build the tests use.
#![allow(clippy::unwrap_used, clippy::expect_used)] // bench code: a panic is the failure report

use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_piggyback");

fn children_cpu_s() -> f64 {
    // SAFETY: getrusage writes the struct it is given; a zeroed rusage is a valid value.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    // SAFETY: a valid pointer to a live rusage.
    let rc = unsafe { libc::getrusage(libc::RUSAGE_CHILDREN, &mut u) };
    assert_eq!(rc, 0, "getrusage");
    let t = |v: libc::timeval| v.tv_sec as f64 + v.tv_usec as f64 * 1e-6;
    t(u.ru_utime) + t(u.ru_stime)
}

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

fn config(dir: &Path, port: u16, tag: &str) -> std::path::PathBuf {
    let text = format!(
        r#"
[daemon]
store = "bench-store"
robot = "r1"
shutdown_timeout = 30000
[source]
kind = "zenoh"
[bus]
prefix = "pbbench_{tag}_{pid}_"
[recorder]
enabled = false
[fleet]
enabled = true
listen = ["tcp/127.0.0.1:{port}"]
[[stages]]
name = "probe"
kind = "probe"
mode = "process"
[stages.config]
report = "{report}"
"#,
        pid = std::process::id(),
        report = dir.join(format!("probe-{tag}.json")).display(),
    );
    let p = dir.join(format!("{tag}.toml"));
    std::fs::write(&p, text).unwrap();
    p
}

fn spawn_daemon(cfg: &Path, dir: &Path) -> Child {
    Command::new(BIN)
        .args(["run", "--config"])
        .arg(cfg)
        .current_dir(dir)
        .env("RUST_LOG", "warn")
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap()
}

fn main() {
    let dir = tempfile::tempdir().unwrap();
    let rec = dir.path().join("phone.mcap");
    let o = Command::new(BIN)
        .args(["simulate", "--store", "small-shop", "--seed", "3", "--minutes", "0.5"])
        .args(["--fps", "10", "--image-size", "640", "--jpeg-quality", "80", "--depth-every", "0"])
        .arg("-o")
        .arg(&rec)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));

    // Ingesting.
    let port = free_port();
    let cfg = config(dir.path(), port, "ingest");
    let c0 = children_cpu_s();
    let mut daemon = spawn_daemon(&cfg, dir.path());
    let st = Command::new(BIN)
        .arg("stream")
        .arg(&rec)
        .args(["--store", "bench-store", "--robot", "r1", "--rate", "1", "--restamp", "--json"])
        .arg("--connect")
        .arg(format!("tcp/127.0.0.1:{port}"))
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(st.status.success(), "{}", String::from_utf8_lossy(&st.stderr));
    let c1 = children_cpu_s();
    let sent: serde_json::Value = serde_json::from_slice(&st.stdout).unwrap();
    assert!(daemon.wait().unwrap().success());
    let c2 = children_cpu_s();
    let wall = sent["wall_s"].as_f64().unwrap();
    let probe: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(dir.path().join("probe-ingest.json")).unwrap(),
    )
    .unwrap();

    // The same daemon, idle for as long.
    let cfg = config(dir.path(), free_port(), "idle");
    let mut idle = spawn_daemon(&cfg, dir.path());
    let t = Instant::now();
    std::thread::sleep(Duration::from_secs_f64(wall));
    // SAFETY: signalling our own child.
    unsafe { libc::kill(idle.id() as i32, libc::SIGTERM) };
    idle.wait().unwrap();
    let idle_wall = t.elapsed().as_secs_f64();
    let c3 = children_cpu_s();

    let (daemon_cpu, idle_cpu, stream_cpu) = (c2 - c1, c3 - c2, c1 - c0);
    let mb = std::fs::metadata(&rec).unwrap().len() as f64 / 1e6;
    println!(
        "zenoh ingest of {} IMU samples and {} frames ({mb:.1} MB file) over {wall:.1} s",
        sent["samples"], sent["frames"]
    );
    println!(
        "  probe received: {} IMU samples, {} frames",
        probe["imu_received"], probe["frames_received"]
    );
    println!(
        "  daemon CPU: {daemon_cpu:.2} s = {:.2} % of a core (idle daemon: {idle_cpu:.2} s over {idle_wall:.1} s = {:.2} %); difference {:.2} % of a core",
        100.0 * daemon_cpu / wall,
        100.0 * idle_cpu / idle_wall,
        100.0 * (daemon_cpu / wall - idle_cpu / idle_wall)
    );
    println!("  publisher CPU (piggyback stream): {:.2} % of a core", 100.0 * stream_cpu / wall);
    println!(
        "  IMU age at the stage's input: p50 {:.1} ms, p99 {:.1} ms",
        probe["imu_age_ms_p50"].as_f64().unwrap_or(f64::NAN),
        probe["imu_age_ms_p99"].as_f64().unwrap_or(f64::NAN)
    );
}
