//! Bus latency across processes: iceoryx2 (this crate's bus) against a plain Unix-socket copy,
//! measured in the same run.
//!
//!     cargo bench -p piggyback-sdk --bench bus_latency
//!
//! The bench re-executes itself as the subscriber process, for both paths. The publisher stamps each message
//! with CLOCK_MONOTONIC (one clock for every process of the machine) just before sending; the
//! subscriber, sleeping on the bus waiter (no spinning), takes the difference on receipt.
//! Messages are paced (1 ms for IMU, 5 ms for 1 MB frames) so the figure is latency, not
//! queueing. Prints p50 / p99 / p99.9 / max in µs, and the iceoryx2 / Unix-socket ratio.
#![allow(clippy::unwrap_used, clippy::expect_used)] // test and bench code: a panic is the failure report

use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Command, Stdio};
use std::time::Duration;

use piggyback_proto::shm::{FrameHeader, ImuSample};
use piggyback_sdk::bus::{Bus, BusOptions};

const IMU_N: usize = 5000;
const FRAME_N: usize = 600;
const FRAME_BYTES: usize = 1 << 20;

fn mono_ns() -> u64 {
    let mut ts = libc::timespec { tv_sec: 0, tv_nsec: 0 };
    // SAFETY: clock_gettime writes into the timespec we own.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as u64 * 1_000_000_000 + ts.tv_nsec as u64
}

/// One bus prefix for the parent and its subscriber child: the parent's pid.
fn bench_id() -> String {
    std::env::var("PB_BENCH_ID").unwrap_or_else(|_| std::process::id().to_string())
}

fn opts() -> BusOptions {
    BusOptions {
        prefix: format!("pbbench_{}_", bench_id()),
        frame_max_bytes: FRAME_BYTES + 4096,
        frame_buffer: 8,
        ..Default::default()
    }
}

fn pct(v: &mut [f64], p: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() as f64 - 1.0) * p).round() as usize]
}

fn report(name: &str, mut v: Vec<f64>) -> f64 {
    let p99 = pct(&mut v, 0.99);
    println!(
        "{name:<28} {:>6} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
        v.len(),
        pct(&mut v, 0.5),
        p99,
        pct(&mut v, 0.999),
        v[v.len() - 1]
    );
    p99
}

/// Child: receives and prints one latency (ns) per line.
fn subscriber(kind: &str) {
    let bus = Bus::open("bench-sub", &opts()).expect("bus");
    let waiter = bus.waiter().expect("waiter");
    let out = std::io::stdout();
    let mut out = out.lock();
    match kind {
        "imu" => {
            let mut sub = bus.imu_subscriber().expect("sub");
            writeln!(out, "ready").unwrap();
            out.flush().unwrap();
            let mut n = 0;
            while n < IMU_N {
                while let Some(s) = sub.try_recv().expect("recv") {
                    let now = mono_ns();
                    writeln!(out, "{}", now - s.t_ns).unwrap();
                    n += 1;
                }
                waiter.wait(Duration::from_millis(100)).expect("wait");
            }
        }
        "frame" => {
            let mut sub = bus.frame_subscriber().expect("sub");
            writeln!(out, "ready").unwrap();
            out.flush().unwrap();
            let mut n = 0;
            let mut sum = 0u64;
            while n < FRAME_N {
                while let Some(f) = sub.try_recv().expect("recv") {
                    let now = mono_ns();
                    let p = f.payload();
                    sum += p[0] as u64 + p[p.len() - 1] as u64;
                    writeln!(out, "{}", now - f.user_header().t_ns).unwrap();
                    n += 1;
                }
                waiter.wait(Duration::from_millis(100)).expect("wait");
            }
            std::hint::black_box(sum);
        }
        other => panic!("unknown role {other}"),
    }
    out.flush().unwrap();
}

fn spawn_sub(kind: &str) -> (std::process::Child, BufReader<std::process::ChildStdout>) {
    let mut c = Command::new(std::env::current_exe().unwrap())
        .env("PB_BENCH_ROLE", kind)
        .env("PB_BENCH_ID", bench_id())
        .stdout(Stdio::piped())
        .spawn()
        .expect("spawn subscriber");
    let mut r = BufReader::new(c.stdout.take().unwrap());
    let mut line = String::new();
    r.read_line(&mut line).unwrap();
    assert_eq!(line.trim(), "ready");
    (c, r)
}

fn collect(mut c: std::process::Child, r: BufReader<std::process::ChildStdout>) -> Vec<f64> {
    let v: Vec<f64> = r.lines().map(|l| l.unwrap().trim().parse::<f64>().unwrap() / 1e3).collect();
    c.wait().unwrap();
    v
}

fn iceoryx_imu() -> Vec<f64> {
    let bus = Bus::open("bench-pub", &opts()).expect("bus");
    let mut p = bus.imu_publisher().expect("pub");
    let (c, r) = spawn_sub("imu");
    std::thread::sleep(Duration::from_millis(200));
    for i in 0..IMU_N {
        p.publish(ImuSample {
            t_ns: mono_ns(),
            seq: i as u64,
            acc: [0.0, 0.0, 9.81],
            gyr: [0.0; 3],
        })
        .unwrap();
        std::thread::sleep(Duration::from_millis(1));
    }
    collect(c, r)
}

fn iceoryx_frame() -> Vec<f64> {
    let bus = Bus::open("bench-pub", &opts()).expect("bus");
    let mut p = bus.frame_publisher().expect("pub");
    let (c, r) = spawn_sub("frame");
    std::thread::sleep(Duration::from_millis(200));
    let image: Vec<u8> = (0..FRAME_BYTES).map(|i| (i % 251) as u8).collect();
    for _ in 0..FRAME_N {
        // The source writes the image into the loan, then stamps it: latency is delivery.
        // SAFETY: the closure writes all FRAME_BYTES bytes.
        unsafe {
            p.publish_with(FRAME_BYTES, |buf| {
                buf.write_copy_of_slice(&image);
                FrameHeader { t_ns: mono_ns(), width: 1024, height: 1024, ..Default::default() }
            })
        }
        .unwrap();
        std::thread::sleep(Duration::from_millis(5));
    }
    collect(c, r)
}

/// Child of the Unix-socket baseline: reads `n` messages of `size` bytes, prints latencies.
fn unix_reader(path: &str, size: usize, n: usize) {
    let mut s = UnixStream::connect(path).expect("connect");
    let mut buf = vec![0u8; size];
    let out = std::io::stdout();
    let mut out = out.lock();
    writeln!(out, "ready").unwrap();
    out.flush().unwrap();
    for _ in 0..n {
        s.read_exact(&mut buf).unwrap();
        let now = mono_ns();
        let t = u64::from_le_bytes(buf[..8].try_into().unwrap());
        writeln!(out, "{}", now - t).unwrap();
    }
    out.flush().unwrap();
}

/// The baseline: the same messages copied through a Unix stream socket to another process.
fn unix_socket(msg_bytes: usize, n: usize, pace: Duration) -> Vec<f64> {
    let dir = std::env::temp_dir().join(format!("pbbench-{}", std::process::id()));
    let _ = std::fs::create_dir_all(&dir);
    let path = dir.join(format!("s{msg_bytes}"));
    let _ = std::fs::remove_file(&path);
    let listener = UnixListener::bind(&path).unwrap();
    let mut c = Command::new(std::env::current_exe().unwrap())
        .env("PB_BENCH_ROLE", "unix")
        .env("PB_BENCH_SOCK", &path)
        .env("PB_BENCH_SIZE", msg_bytes.to_string())
        .env("PB_BENCH_N", n.to_string())
        .stdout(Stdio::piped())
        .spawn()
        .expect("spawn reader");
    let (mut s, _) = listener.accept().unwrap();
    let mut r = BufReader::new(c.stdout.take().unwrap());
    let mut line = String::new();
    r.read_line(&mut line).unwrap();
    assert_eq!(line.trim(), "ready");
    let mut buf: Vec<u8> = (0..msg_bytes).map(|i| (i % 251) as u8).collect();
    for _ in 0..n {
        buf[..8].copy_from_slice(&mono_ns().to_le_bytes());
        s.write_all(&buf).unwrap();
        std::thread::sleep(pace);
    }
    let v = collect(c, r);
    let _ = std::fs::remove_dir_all(&dir);
    v
}

fn main() {
    if let Ok(role) = std::env::var("PB_BENCH_ROLE") {
        if role == "unix" {
            let var = |k: &str| std::env::var(k).expect(k);
            unix_reader(
                &var("PB_BENCH_SOCK"),
                var("PB_BENCH_SIZE").parse().unwrap(),
                var("PB_BENCH_N").parse().unwrap(),
            );
        } else {
            subscriber(&role);
        }
        return;
    }
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    println!("bus one-way latency, µs (publisher process → subscriber process, both paths)");
    println!("{:<28} {:>6} {:>9} {:>9} {:>9} {:>9}", "path", "n", "p50", "p99", "p99.9", "max");
    let a = report("iceoryx2 IMU (80 B)", iceoryx_imu());
    let b = report("unix socket IMU (80 B)", unix_socket(80, IMU_N, Duration::from_millis(1)));
    let c = report("iceoryx2 frame (1 MiB)", iceoryx_frame());
    let d = report(
        "unix socket frame (1 MiB)",
        unix_socket(FRAME_BYTES, FRAME_N, Duration::from_millis(5)),
    );
    println!("p99 ratio iceoryx2 / unix socket: IMU {:.2}, frame {:.2}", a / b, c / d);
}
