#!/usr/bin/env python3
"""What a perfect heading would give: the position error of an eval row with its heading errors
taken out, against the row as it is.

    piggyback eval RUNS... --heading-only --no-loop-closure --dump DIR
    .venv/bin/python scripts/heading_ceiling.py DIR [--row LABEL]

For each recording under DIR (`truth.tum` and the row's `<label>.tum`, as `eval --dump` writes
them), every step of the row's trajectory is turned by the heading error at that time (the
row's yaw against the truth's, less its circular mean: the mount offset), which keeps the
row's speeds and puts its direction of travel on the truth's heading. Both trajectories are
scored by their absolute trajectory error after a 2-D Umeyama alignment with scale (ATE, not
the eval's RTE; a check of how much of the error the heading carries at most).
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


def ate_sim2(p, q):
    """RMS of q − (s·R·p + t) after the least-squares similarity (Umeyama 1991)."""
    mp, mq = p.mean(0), q.mean(0)
    x, y = p - mp, q - mq
    u, d, vt = np.linalg.svd(y.T @ x / len(p))
    e = np.diag([1.0, np.sign(np.linalg.det(u @ vt))])
    r = u @ e @ vt
    s = (d * np.diag(e)).sum() / ((x**2).sum() / len(p))
    return float(np.sqrt(np.mean(np.sum((y - s * (r @ x.T).T) ** 2, axis=1))))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dump", help="the directory given to eval --dump")
    ap.add_argument("--row", default="Heading-frame network (K=1)", help="the row's label")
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
        err = wrap(np.interp(t, tt, np.unwrap(tyaw)) - yaw)
        err = wrap(err - np.angle(np.mean(np.exp(1j * err))))
        step = np.diff(p, axis=0)
        c, s = np.cos(err[1:]), np.sin(err[1:])
        turned = np.c_[c * step[:, 0] - s * step[:, 1], s * step[:, 0] + c * step[:, 1]]
        ideal = np.vstack([p[:1], p[0] + np.cumsum(turned, axis=0)])
        rows.append((os.path.basename(os.path.dirname(d)), ate_sim2(p, q), ate_sim2(ideal, q)))
    if not rows:
        raise SystemExit(f"{args.dump}: no recording with {stem}.tum and truth.tum (run eval --dump)")
    print("| recording | ATE as estimated [m] | ATE with the true heading [m] |")
    print("|---|---:|---:|")
    for name, a, b in rows:
        print(f"| {name} | {a:.2f} | {b:.2f} |")
    a, b = np.mean([r[1] for r in rows]), np.mean([r[2] for r in rows])
    print(f"| mean | {a:.2f} | {b:.2f} ({100.0 * (b / a - 1.0):+.0f} %) |")


if __name__ == "__main__":
    main()
