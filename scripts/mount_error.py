#!/usr/bin/env python3
"""The odometry's mount-yaw estimate against the simulator's truth, per recording.

    for r in RUNS/*.mcap; do piggyback replay "$r" --out OUT/$(basename "$r" .mcap); done
    .venv/bin/python scripts/mount_error.py OUT RUNS/*.mcap

For each simulated recording, the true mount yaw is `params.mount.yaw_deg` in its
`piggyback.sim` metadata; the estimate and its standard deviation are the odometry stage's
figures in `OUT/<stem>/summary.json` (`mount_yaw_estimate_deg`, `mount_yaw_sigma_deg`). Prints
each run's error, then the RMS and the largest error, and the RMS of error/σ (1 for a
calibrated σ).
"""
import argparse
import json
import math
import os
import sys

from mcap.reader import make_reader


def true_mount_deg(path):
    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == "piggyback.sim":
                return json.loads(m.metadata["params"])["mount"]["yaw_deg"]
    sys.exit(f"{path}: no piggyback.sim metadata (not a simulated recording)")


def odometry_figures(summary_path):
    with open(summary_path) as f:
        s = json.load(f)
    for st in s.get("stages", []):
        if st.get("kind") == "rae-odometry":
            return st.get("figures", {})
    sys.exit(f"{summary_path}: no rae-odometry stage in stages[]")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", help="folder with one replay output folder per recording stem")
    ap.add_argument("runs", nargs="+", help="the simulated recordings (.mcap)")
    a = ap.parse_args()
    errs, zs = [], []
    for r in a.runs:
        stem = os.path.splitext(os.path.basename(r))[0]
        truth = true_mount_deg(r)
        f = odometry_figures(os.path.join(a.out, stem, "summary.json"))
        est, sigma = f.get("mount_yaw_estimate_deg"), f.get("mount_yaw_sigma_deg")
        if est is None:
            print(f"{stem}: true {truth:7.2f}°, no estimate")
            continue
        e = (est - truth + 180.0) % 360.0 - 180.0
        errs.append(e)
        if sigma:
            zs.append(e / sigma)
        print(f"{stem}: true {truth:7.2f}°, estimate {est:7.2f}° ± {sigma or math.nan:.2f}°, error {e:6.2f}°")
    if errs:
        rms = math.sqrt(sum(e * e for e in errs) / len(errs))
        print(f"{len(errs)} of {len(a.runs)} with an estimate: RMS {rms:.2f}°, max {max(map(abs, errs)):.2f}°")
    if zs:
        print(f"RMS of error/sigma: {math.sqrt(sum(z * z for z in zs) / len(zs)):.2f}")


if __name__ == "__main__":
    main()
