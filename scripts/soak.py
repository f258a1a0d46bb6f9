#!/usr/bin/env python3
"""Issue 28's soak: hours of live input at real time, sampled every minute.

The daemon runs the default pipeline (config/default.toml: the odometry as a process, loop
closure, captures and mapping as threads, recorder and fleet bridge on) with the zenoh ingest as
its source; `piggyback stream --restamp --repeat N` streams a simulated night into it at real
time, one repetition after another, as a phone would: ten 3-minute runs of the demo's store,
a minute's rest on the dock between them (made once, into OUT/night.mcap, with the demo's
picture settings; each run ends docked, is loop-closed, captured and mapped). Every minute the sampler reads, for the daemon's process group
(the daemon and its stage processes), the resident memory (VmRSS), the open files
(/proc/PID/fd) and the CPU used, and from the daemon's own status (`piggyback monitor --once
--json`) what waits: each stage's IMU queue and how far behind the source it is, the ingest's
reorder buffer and frame queue. (`behind_s` is recorded, not checked: a stage that reads only
the run's events, loop closure, stands still between them.)

Checked: over the last 90 minutes (the last three quarters of a shorter soak) the RSS sum and
the open files stay within ±5 % of their median, the IMU queues stay under a quarter
of a subscriber's queue, every stage keeps running, and the daemon exits 0 on SIGTERM.

Usage: scripts/soak.py [--minutes 120] [--out out/soak] [--input REC.mcap]
Needs target/debug/piggyback and piggyback-stage (`cargo build`); nothing leaves 127.0.0.1.
Writes OUT/samples.csv (one row a minute) and OUT/summary.json; exits 1 when a check failed.
"""

import argparse
import csv
import json
import math
import os
import shutil
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from proctree import tree  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
MIN_INPUT_S = 180.0  # the shortest input the repetitions are counted for
CLK = os.sysconf("SC_CLK_TCK")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def monitor(bin_: Path, port: int, store: str) -> dict:
    try:
        out = subprocess.run(
            [str(bin_), "monitor", "--once", "--json", "--store", store,
             "--connect", f"tcp/127.0.0.1:{port}", "--timeout-ms", "3000"],
            capture_output=True, text=True, timeout=30,
        )
        robots = json.loads(out.stdout) if out.returncode == 0 else []
    except (subprocess.TimeoutExpired, json.JSONDecodeError):
        robots = []
    return robots[0] if robots else {}


def flat(values: list, tol: float) -> tuple:
    med = statistics.median(values)
    worst = max(abs(v - med) for v in values) / med if med else 0.0
    return worst <= tol, worst


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=120.0)
    ap.add_argument("--out", type=Path, default=ROOT / "out" / "soak")
    ap.add_argument("--every-s", type=float, default=60.0, help="sampling period")
    ap.add_argument("--input", type=Path, help="the recording streamed (default: a simulated night)")
    ap.add_argument("--bin", type=Path, default=ROOT / "target" / "debug" / "piggyback")
    a = ap.parse_args()
    a.out = a.out.resolve()
    a.out.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="soak"))
    # the binaries copied: a rebuild during the soak does not pull them from under the daemon;
    # the lean stage executable beside it, as deploy/install.sh installs it (the daemon uses it
    # only when it was built from the same sources)
    bin_ = work / "piggyback"
    shutil.copy2(a.bin, bin_)
    lean = a.bin.with_name("piggyback-stage")
    if lean.is_file():
        shutil.copy2(lean, work / lean.name)
    (work / "models").symlink_to(ROOT / "models")
    port = free_port()
    store, robot = "soak-store", "robot-1"
    cfg = (ROOT / "config" / "default.toml").read_text()
    assert 'kind = "mcap"' in cfg
    cfg = cfg.replace('kind = "mcap"', 'kind = "zenoh"', 1)
    (work / "config.toml").write_text(cfg)
    night = (a.input or a.out / "night.mcap").resolve()
    if not night.exists():
        subprocess.run(
            [str(bin_), "simulate", "--store", "small-shop", "--seed", "1", "--minutes", "3",
             "--runs", "10", "--dock-rest-between", "60", "--image-size", "160",
             "--jpeg-quality", "50", "--depth-every", "1", "--depth-downsample", "8",
             "-o", str(night)],
            check=True, capture_output=True,
        )
    # more than enough: the stream is stopped when the soak's time is up
    repeat = math.ceil(a.minutes * 60 / MIN_INPUT_S) + 1
    dlog = open(a.out / "daemon.log", "w")
    daemon = subprocess.Popen(
        [str(bin_), "run", "--config", "config.toml", "--store", store, "--robot", robot,
         "--listen", f"tcp/127.0.0.1:{port}", "--bus-prefix", f"soak{os.getpid()}_", "--stay"],
        cwd=work, stdout=dlog, stderr=subprocess.STDOUT, start_new_session=True,
    )
    slog = open(a.out / "stream.log", "w")
    streamer = subprocess.Popen(
        [str(bin_), "stream", str(night), "--store", store, "--robot", robot,
         "--connect", f"tcp/127.0.0.1:{port}", "--restamp", "--repeat", str(repeat),
         "--wait-s", "60"],
        cwd=work, stdout=slog, stderr=subprocess.STDOUT, start_new_session=True,
    )
    cols = ["minute", "processes", "rss_mb", "open_files", "cpu_percent", "run", "captures",
            "map_items", "stages_running", "stages", "imu_queued_max", "behind_s",
            "ingest_held", "ingest_queued_bytes", "recordings_mb", "problem"]
    rows = []
    t0 = time.monotonic()
    prev_ticks, prev_t = {}, t0
    end = t0 + a.minutes * 60
    with open(a.out / "samples.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=cols)
        w.writeheader()
        k = 0
        while True:
            k += 1
            due = t0 + k * a.every_s
            while time.monotonic() < min(due, end + 1) and daemon.poll() is None:
                time.sleep(1)
            if daemon.poll() is not None or time.monotonic() > end + 1:
                break
            if streamer.poll() not in (None, 0):
                print(f"the stream failed (exit {streamer.returncode}): see {a.out / 'stream.log'}")
                break
            now = time.monotonic()
            procs = tree(daemon.pid)
            used = sum(p["ticks"] - prev_ticks.get(pid, 0) for pid, p in procs.items())
            cpu = 100.0 * used / CLK / (now - prev_t)
            prev_ticks, prev_t = {pid: p["ticks"] for pid, p in procs.items()}, now
            m = monitor(bin_, port, store)
            rec = sum(p.stat().st_size for p in (work / "out").rglob("*.mcap")) if (work / "out").exists() else 0
            row = {
                "minute": round((now - t0) / 60, 2),
                "processes": len(procs),
                "rss_mb": round(sum(p["rss"] for p in procs.values()) / 1e6, 1),
                "open_files": sum(p["fds"] for p in procs.values()),
                "cpu_percent": round(cpu, 1),
                "run": m.get("run_id", ""),
                "captures": m.get("captures"),
                "map_items": m.get("map_items"),
                "stages_running": m.get("stages_running"),
                "stages": m.get("stages"),
                "imu_queued_max": max(m.get("imu_queued", {}).values(), default=None),
                "behind_s": json.dumps({k: round(v, 1) for k, v in m.get("behind_s", {}).items()}),
                "ingest_held": m.get("ingest_held"),
                "ingest_queued_bytes": m.get("ingest_queued_bytes"),
                "recordings_mb": round(rec / 1e6, 1),
                "problem": m.get("problem", "no status answer"),
            }
            rows.append(row)
            w.writerow(row)
            f.flush()
            print(json.dumps(row), flush=True)
    streamer.send_signal(signal.SIGTERM)
    streamer.wait(timeout=30)
    alive = daemon.poll() is None
    if alive:
        os.killpg(daemon.pid, signal.SIGTERM)
    try:
        rc = daemon.wait(timeout=60)
    except subprocess.TimeoutExpired:
        os.killpg(daemon.pid, signal.SIGKILL)
        rc = daemon.wait()
    # the checks, over the last 90 minutes (three quarters of a shorter soak)
    window_min = min(90.0, 0.75 * a.minutes)
    last = [r for r in rows if r["minute"] >= rows[-1]["minute"] - window_min] if rows else []
    checks = {}
    if len(last) >= 3:
        ok, worst = flat([r["rss_mb"] for r in last], 0.05)
        checks["rss flat ±5 %"] = {"ok": ok, "worst_off_median": round(worst, 4)}
        ok, worst = flat([r["open_files"] for r in last], 0.05)
        checks["open files flat ±5 %"] = {"ok": ok, "worst_off_median": round(worst, 4)}
        q = [r["imu_queued_max"] or 0 for r in last]
        # a quarter of a subscriber's queue (bus.imu_buffer = 1024): far from a drop
        checks["imu queues under 256 samples"] = {"ok": max(q) < 256, "max": max(q)}
        running = all(r["stages_running"] == r["stages"] and r["stages"] for r in last)
        checks["every stage running at every sample"] = {"ok": running}
    else:
        checks["enough samples"] = {"ok": False, "samples": len(last)}
    checks["daemon alive to the end, exit 0 on SIGTERM"] = {"ok": alive and rc == 0, "exit": rc}
    summary = {
        "minutes": a.minutes,
        "samples": len(rows),
        "window_minutes": window_min,
        "rss_mb": {"first": rows[0]["rss_mb"] if rows else None,
                   "window_min": min((r["rss_mb"] for r in last), default=None),
                   "window_max": max((r["rss_mb"] for r in last), default=None)},
        "open_files": {"window_min": min((r["open_files"] for r in last), default=None),
                       "window_max": max((r["open_files"] for r in last), default=None)},
        "cpu_percent_mean": round(statistics.mean(r["cpu_percent"] for r in rows), 1) if rows else None,
        "runs_seen": len({r["run"] for r in rows if r["run"]}),
        "checks": checks,
        "passed": all(c["ok"] for c in checks.values()),
    }
    (a.out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    print(json.dumps(summary, indent=2))
    shutil.rmtree(work, ignore_errors=True)
    return 0 if summary["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
