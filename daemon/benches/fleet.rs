//! The fleet at scale (issue 14): 50 robots, each its own zenoh session with its own robot
//! certificate, put a pose at 10 Hz for 20 s through one `piggyback router` on loopback, with
//! mutual TLS and access control on. A monitor session subscribed to `piggyback/**` measures
//! the delivered rate and the latency (put to delivery, both on this machine's clock). The
//! router process's CPU time and resident memory are read from `/proc`.
//!
//! One router of role "store" carries the 50 robots; a store router knows the robots of one
//! store, so they are 50 robots of one store here, not 10 stores of 5.
//!
//! `cargo bench -p piggyback --bench fleet` (release), or `--profile dev` for the debug build.
#![allow(clippy::unwrap_used, clippy::expect_used)] // bench code: a panic is the failure report

use std::path::Path;
use std::process::Command;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use prost::Message;
use zenoh::Wait;

const BIN: &str = env!("CARGO_BIN_EXE_piggyback");
const ROBOTS: usize = 50;
const HZ: u64 = 10;
const SECONDS: u64 = 20;

fn now_ns() -> u64 {
    SystemTime::now().duration_since(UNIX_EPOCH).unwrap().as_nanos() as u64
}

fn client(port: u16, certs: &Path, name: &str) -> zenoh::Session {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| c.insert_json5(k, &v).unwrap();
    set(&mut c, "mode", "\"client\"".into());
    set(&mut c, "connect/endpoints", format!("[\"tls/localhost:{port}\"]"));
    set(&mut c, "scouting/multicast/enabled", "false".into());
    let d = certs.display();
    set(&mut c, "transport/link/tls/root_ca_certificate", format!("\"{d}/ca.pem\""));
    set(&mut c, "transport/link/tls/enable_mtls", "true".into());
    set(&mut c, "transport/link/tls/connect_certificate", format!("\"{d}/{name}.pem\""));
    set(&mut c, "transport/link/tls/connect_private_key", format!("\"{d}/{name}-key.pem\""));
    let until = Instant::now() + Duration::from_secs(30);
    loop {
        match zenoh::open(c.clone()).wait() {
            Ok(s) => return s,
            Err(_) if Instant::now() < until => std::thread::sleep(Duration::from_millis(200)),
            Err(e) => panic!("{name}: {e}"),
        }
    }
}

/// utime + stime of `pid`, s, and its resident memory, MB.
fn proc_usage(pid: u32) -> (f64, f64) {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    let fields: Vec<&str> = stat[stat.rfind(')').unwrap() + 2..].split_whitespace().collect();
    // SAFETY: sysconf has no preconditions.
    let tick = unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64;
    let cpu = (fields[11].parse::<f64>().unwrap() + fields[12].parse::<f64>().unwrap()) / tick;
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).unwrap();
    let rss_kb: f64 = status
        .lines()
        .find(|l| l.starts_with("VmRSS:"))
        .and_then(|l| l.split_whitespace().nth(1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(0.0);
    (cpu, rss_kb / 1024.0)
}

fn main() {
    let dir = tempfile::tempdir().unwrap();
    let certs = dir.path().join("certs");
    let mut names: Vec<String> =
        (0..ROBOTS).map(|i| format!("r{i}.store-x.robot.piggyback")).collect();
    names.push("store-x.router.piggyback".into());
    names.push("ops.monitor.piggyback".into());
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let o = Command::new("bash")
        .arg(root.join("deploy/certs/make-certs.sh"))
        .arg(&certs)
        .args(&names)
        .output()
        .unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let robots: Vec<String> = (0..ROBOTS).map(|i| format!("\"r{i}\"")).collect();
    let d = certs.display();
    let cfg = dir.path().join("router.toml");
    std::fs::write(
        &cfg,
        format!(
            "role = \"store\"\nstore = \"store-x\"\nrobots = [{}]\nmonitors = [\"ops\"]\nlisten = [\"tls/127.0.0.1:{port}\"]\nca = \"{d}/ca.pem\"\ncert = \"{d}/store-x.router.piggyback.pem\"\nkey = \"{d}/store-x.router.piggyback-key.pem\"\n",
            robots.join(", ")
        ),
    )
    .unwrap();
    let mut router = Command::new(BIN)
        .args(["router", "--config"])
        .arg(&cfg)
        .env("RUST_LOG", "warn")
        .spawn()
        .unwrap();

    let monitor = client(port, &certs, "ops.monitor.piggyback");
    let lat: Arc<Mutex<Vec<f64>>> = Default::default();
    let l = lat.clone();
    let _sub = monitor
        .declare_subscriber("piggyback/**")
        .callback(move |m| {
            if let Ok(p) = piggyback_proto::pb::Pose2D::decode(m.payload().to_bytes().as_ref()) {
                l.lock().unwrap().push((now_ns().saturating_sub(p.t_ns)) as f64 * 1e-6);
            }
        })
        .wait()
        .unwrap();
    let sessions: Vec<zenoh::Session> = (0..ROBOTS)
        .map(|i| client(port, &certs, &format!("r{i}.store-x.robot.piggyback")))
        .collect();
    std::thread::sleep(Duration::from_secs(2));
    lat.lock().unwrap().clear();
    let (cpu0, _) = proc_usage(router.id());
    let t0 = Instant::now();
    let stop = Arc::new(AtomicBool::new(false));
    let threads: Vec<_> = sessions
        .into_iter()
        .enumerate()
        .map(|(i, s)| {
            let stop = stop.clone();
            std::thread::spawn(move || {
                let key = format!("piggyback/store-x/r{i}/pose");
                let publisher = s.declare_publisher(key).wait().unwrap();
                let period = Duration::from_nanos(1_000_000_000 / HZ);
                // spread the robots over the period
                std::thread::sleep(period * i as u32 / ROBOTS as u32);
                let start = Instant::now();
                let mut k = 0u32;
                let mut sent = 0u64;
                while !stop.load(Ordering::Relaxed) {
                    let p = piggyback_proto::pb::Pose2D {
                        t_ns: now_ns(),
                        x: f64::from(k) * 0.03,
                        y: 1.0,
                        yaw: 0.1,
                        covariance: vec![0.01, 0.0, 0.0, 0.0, 0.01, 0.0, 0.0, 0.0, 0.001],
                        frame_id: "odom".into(),
                        yaw_rate_bias: None,
                    };
                    publisher.put(p.encode_to_vec()).wait().unwrap();
                    sent += 1;
                    k += 1;
                    if let Some(left) = (start + period * k).checked_duration_since(Instant::now())
                    {
                        std::thread::sleep(left);
                    }
                }
                drop(publisher);
                (sent, s)
            })
        })
        .collect();
    std::thread::sleep(Duration::from_secs(SECONDS));
    stop.store(true, Ordering::Relaxed);
    let mut sent = 0;
    let mut keep = Vec::new();
    for t in threads {
        let (n, s) = t.join().unwrap();
        sent += n;
        keep.push(s);
    }
    let wall = t0.elapsed().as_secs_f64();
    std::thread::sleep(Duration::from_millis(500));
    let (cpu1, rss) = proc_usage(router.id());
    let _ = router.kill();
    let _ = router.wait();
    let mut l = lat.lock().unwrap().clone();
    l.sort_by(f64::total_cmp);
    let q = |f: f64| {
        l.get(((l.len().max(1) - 1) as f64 * f).round() as usize).copied().unwrap_or(f64::NAN)
    };
    println!(
        "{ROBOTS} robots × {HZ} Hz poses for {wall:.1} s through one router (TLS + access control, loopback)"
    );
    println!(
        "  sent {sent}, delivered {} ({:.2} %), {:.0} poses/s",
        l.len(),
        100.0 * l.len() as f64 / sent.max(1) as f64,
        l.len() as f64 / wall
    );
    println!("  latency put → monitor: p50 {:.2} ms, p99 {:.2} ms", q(0.5), q(0.99));
    println!(
        "  router: {:.2} s CPU = {:.1} % of a core; resident memory {rss:.1} MB",
        cpu1 - cpu0,
        100.0 * (cpu1 - cpu0) / wall
    );
}
