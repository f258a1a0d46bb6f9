#!/usr/bin/env python3
"""Issue 28's memory budget: the main job's memory by process and cause.

Runs `piggyback run --config config/default.toml` (the demo: the daemon with its threads, the
probe and odometry stages as processes) in a scratch folder and samples every 0.2 s, for the
daemon and its stage processes, the proportional set size (PSS: a page shared by n processes
counts 1/n, so the sum counts the bus's shared memory once) by cause — heap and anonymous maps,
each kind of iceoryx2 shared-memory segment, the executable, other files — and the resident
sizes (RSS, which counts shared pages in every process). Prints the peak of the PSS sum with
its breakdown at that moment, and the peak of the RSS sum with its own; with `--json`, as
JSON. Counts the poses and captures of the recording it made when the `mcap` Python package is
there (a budget must not lose one).

Usage: scripts/memory.py [--bin target/debug/piggyback] [--json] [-- RUN FLAGS...]
e.g. scripts/memory.py -- --rate max --no-fleet
"""

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from proctree import breakdown, tree  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent


def role(pid: int, root: int) -> str:
    if pid == root:
        return "daemon"
    try:
        args = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        if args[0].endswith(b"piggyback-stage"):
            return "stage " + args[1].decode()
        if b"stage" in args:
            return "stage " + args[args.index(b"stage") + 1].decode()
    except (FileNotFoundError, IndexError, ValueError):
        pass
    return f"pid {pid}"


def count(rec: Path) -> dict:
    try:
        from mcap.reader import make_reader
    except ImportError:
        return {}
    n = {}
    with open(rec, "rb") as f:
        for _, ch, _ in make_reader(f).iter_messages():
            n[ch.topic] = n.get(ch.topic, 0) + 1
    return {k: n.get(k, 0) for k in ("/odometry/pose", "/capture", "/imu")}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bin", type=Path, default=ROOT / "target" / "debug" / "piggyback")
    ap.add_argument("--config", type=Path, default=ROOT / "config" / "default.toml")
    ap.add_argument("--every-s", type=float, default=0.2)
    ap.add_argument("--json", action="store_true")
    ap.add_argument("flags", nargs="*", help="more `piggyback run` flags (after --)")
    a = ap.parse_args()
    work = Path(tempfile.mkdtemp(prefix="memory"))
    for d in ("models", "data"):
        (work / d).symlink_to(ROOT / d)
    shutil.copy(a.config, work / "config.toml")
    t0 = time.monotonic()
    p = subprocess.Popen(
        [str(a.bin.resolve()), "run", "--config", "config.toml",
         "--bus-prefix", f"memory{os.getpid()}_", *a.flags],
        cwd=work, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    peak = {"pss_kb": 0}
    peak_rss, rss_by = 0, {}
    while p.poll() is None:
        procs = tree(p.pid)
        rss = sum(x["rss"] for x in procs.values()) // 1024
        if rss > peak_rss:
            peak_rss = rss
            rss_by = {role(pid, p.pid): breakdown(pid, "Rss") for pid in procs}
        by = {role(pid, p.pid): breakdown(pid) for pid in procs}
        pss = sum(sum(b.values()) for b in by.values())
        if pss > peak["pss_kb"]:
            peak = {"pss_kb": pss, "at_s": round(time.monotonic() - t0, 1), "by_process": by}
        time.sleep(a.every_s)
    err = p.stderr.read()
    recs = sorted((work / "out").rglob("*.mcap"))
    out = {
        "exit": p.returncode,
        "wall_s": round(time.monotonic() - t0, 1),
        "peak_pss_mb": round(peak["pss_kb"] / 1024, 1),
        "peak_rss_sum_mb": round(peak_rss / 1024, 1),
        "peak_at_s": peak.get("at_s"),
        "by_process_mb": {
            r: {k: round(v / 1024, 1) for k, v in sorted(b.items(), key=lambda kv: -kv[1])}
            for r, b in peak.get("by_process", {}).items()
        },
        "rss_by_process_mb": {
            r: {k: round(v / 1024, 1) for k, v in sorted(b.items(), key=lambda kv: -kv[1])}
            for r, b in rss_by.items()
        },
        "recorded": count(recs[0]) if recs else {},
    }
    shutil.rmtree(work, ignore_errors=True)
    if a.json:
        print(json.dumps(out, indent=2))
    else:
        print(f"exit {out['exit']} in {out['wall_s']} s; peak PSS sum {out['peak_pss_mb']} MB "
              f"at {out['peak_at_s']} s; peak RSS sum {out['peak_rss_sum_mb']} MB; {out['recorded']}")
        for r, b in out["by_process_mb"].items():
            print(f"  {r}: {sum(b.values()):.1f} MB = " + ", ".join(f"{k} {v}" for k, v in b.items()))
        print("RSS at the peak of the RSS sum:")
        for r, b in out["rss_by_process_mb"].items():
            print(f"  {r}: {sum(b.values()):.1f} MB = " + ", ".join(f"{k} {v}" for k, v in b.items()))
    if p.returncode != 0:
        print(err[-2000:], file=sys.stderr)
    return p.returncode


if __name__ == "__main__":
    sys.exit(main())
