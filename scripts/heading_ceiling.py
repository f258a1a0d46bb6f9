#!/usr/bin/env python3
"""What a perfect heading would give: the position error of an eval row with its heading errors
taken out, against the row as it is.

    piggyback eval RUNS... --heading-only --no-loop-closure --dump DIR
    .venv/bin/python scripts/heading_ceiling.py DIR [--row LABEL]

For each recording under DIR (`truth.tum` and the row's `<label>.tum`, as `eval --dump` writes
them), every step of the row's trajectory is turned by the heading error at that time (the
row's yaw against the truth's, less its circular mean: the mount offset), which keeps the
row's speeds and puts its direction of travel on the truth's heading. Both trajectories are
scored as the eval scores them — RTE (Sim(2)-aligned RMSE) and RTE-metric (SE(2)) at the poses
the capture rule picks (every `--grid` metres of the trajectory's own travel or 90° of its
turning) — and by their absolute trajectory error over every pose after a 2-D Umeyama alignment
with scale (ATE).
"""
import argparse
import glob
import os

import numpy as np


def load_tum(path):
    a = np.loadtxt(path, ndmin=2)
    return a[:, 0], a[:, 1:3], 2.0 * np.arctan2(a[:, 6], a[:, 7])


def wrap(a):
    return (a + np.pi) % (2.0 * np.pi) - np.pi


def ate_sim2(p, q, scale=True):
    """RMS of q − (s·R·p + t) after the least-squares similarity (Umeyama 1991); s = 1 for
    the rigid alignment."""
    mp, mq = p.mean(0), q.mean(0)
    x, y = p - mp, q - mq
    u, d, vt = np.linalg.svd(y.T @ x / len(p))
    e = np.diag([1.0, np.sign(np.linalg.det(u @ vt))])
    r = u @ e @ vt
    s = (d * np.diag(e)).sum() / ((x**2).sum() / len(p)) if scale else 1.0
    return float(np.sqrt(np.mean(np.sum((y - s * (r @ x.T).T) ** 2, axis=1))))


def grid_sample(p, yaw, grid_m, turn_rad=np.pi / 2):
    """The eval's capture rule: the first pose, then every grid_m of travel or turn_rad of
    accumulated turning since the last pick."""
    out, dist, turn = [0], 0.0, 0.0
    step = np.linalg.norm(np.diff(p, axis=0), axis=1)
    dyaw = np.abs(wrap(np.diff(yaw)))
    for i in range(1, len(p)):
        dist += step[i - 1]
        turn += dyaw[i - 1]
        if dist >= grid_m or turn >= turn_rad:
            out.append(i)
            dist = turn = 0.0
    return np.array(out)


def scores(p, yaw, q, grid_m):
    """(RTE, RTE-metric, ATE) of positions p with headings yaw against the truth q."""
    k = grid_sample(p, yaw, grid_m)
    return ate_sim2(p[k], q[k]), ate_sim2(p[k], q[k], scale=False), ate_sim2(p, q)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dump", help="the directory given to eval --dump")
    ap.add_argument("--row", default="Heading-frame network (K=1)", help="the row's label")
    ap.add_argument("--grid", type=float, default=1.0, help="grid spacing, m (default 1)")
    args = ap.parse_args()
    stem = "".join(c if c.isalnum() or c in "-." else "_" for c in args.row)
    rows = []
    for d in sorted(glob.glob(os.path.join(args.dump, "*", ""))):
        row = os.path.join(d, stem + ".tum")
        if not os.path.exists(row):
            continue
        tt, tp, tyaw = load_tum(os.path.join(d, "truth.tum"))
        t, p, yaw = load_tum(row)
        q = np.c_[np.interp(t, tt, tp[:, 0]), np.interp(t, tt, tp[:, 1])]
        true_yaw = np.interp(t, tt, np.unwrap(tyaw))
        err = wrap(true_yaw - yaw)
        err = wrap(err - np.angle(np.mean(np.exp(1j * err))))
        step = np.diff(p, axis=0)
        c, s = np.cos(err[1:]), np.sin(err[1:])
        turned = np.c_[c * step[:, 0] - s * step[:, 1], s * step[:, 0] + c * step[:, 1]]
        ideal = np.vstack([p[:1], p[0] + np.cumsum(turned, axis=0)])
        name = os.path.basename(os.path.dirname(d))
        rows.append((name, scores(p, yaw, q, args.grid), scores(ideal, true_yaw, q, args.grid)))
    if not rows:
        raise SystemExit(f"{args.dump}: no recording with {stem}.tum and truth.tum (run eval --dump)")
    g = f"@{args.grid:g} m"
    print(f"| recording | RTE{g} as estimated → true heading [m] | RTE-metric{g} [m] | ATE [m] |")
    print("|---|---:|---:|---:|")
    for name, a, b in rows:
        print(f"| {name} | " + " | ".join(f"{x:.2f} → {y:.2f}" for x, y in zip(a, b)) + " |")
    a, b = np.mean([r[1] for r in rows], axis=0), np.mean([r[2] for r in rows], axis=0)
    print("| mean | " + " | ".join(
        f"{x:.2f} → {y:.2f} ({100.0 * (y / x - 1.0):+.0f} %)" for x, y in zip(a, b)) + " |")


if __name__ == "__main__":
    main()
