"""Can a run tell its own speed scale? Measured on held-out windows (issue 29, item 4).

    python training/speed_scale.py --data DIR --model M.onnx [--split test] [--k 1]
        [--max-lag 0.4] [--gyr-max-deg 2] [--min-dv 0.1] [--json FILE]

The network's speed is off by a factor per run (its *speed scale*, here the least-squares
slope of its velocities on the truth's, Σ v̂·v / Σ |v|², over the windows that move). The
accelerometer observes velocity *changes* without the network: the window-mean velocity of
window j2 less that of window j1 is the mean, over the window's samples, of the horizontal HACF
specific force integrated from one to the other. That holds for the phone; it holds for
`base_link` (the targets' body) only where the robot does not turn at either end (the lever arm
adds ω × r), so only pairs of windows without rotation (|ω_z| under `--gyr-max-deg` throughout)
count. Over pairs up to `--max-lag` apart whose accelerometer change is above `--min-dv`, the
median of |Δv̂| / |Δv_acc| estimates the speed scale (`median`). The second estimator
(`deming`) takes every pair without rotation, whatever its change, so the selection cannot
favour the accelerometer's noise, and fits the slope of Δv̂ on Δv_acc by Deming regression,
with noise on both sides.

With `--velocities DIR` it also writes each run's velocities as the network gives them and
divided by each estimate, as the velocity files of `method = "recorded"`, so that `piggyback
eval --velocities DIR/deming` scores the correction on the trajectories.

Two checks say whether that estimate can be used:

- **the estimate of a perfect network**: the same estimator with the truth's velocities in place
  of the network's. It must come out 1 on every run, or the correction would make a good
  network worse;
- **the network's scale before and after**: |log s| against |log(s / ŝ)|, run by run.

It also counts the rests (VQF's rule on the windows' signals: the gyro below 0.5 °/s and the
accelerometer within 0.1 m/s² of its low-pass, both low-passed at 0.5 s, for 1.5 s), which are
the only moments the robot's speed is known to be zero.

The windows are read as `piggyback dataset export` writes them: consecutive windows overlap by
the window less the stride, and the stride is read from the overlap. Where they do not (the
export skips windows across a gap or a rejected sample), a new stretch begins, and no pair
spans two stretches. Only the prediction step needs onnxruntime (`training/requirements.txt`);
the rest is numpy and runs in CI.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402

from dataset import (  # noqa: E402
    DatasetError, load_manifest, load_run, load_times, rotate_xy, spread_covariance, write_velocities)

# VQF's rest rule with the stage's thresholds (plugins/rae-odometry/src/orientation.rs).
REST_GYR_RAD_S = math.radians(0.5)
REST_ACC_MPS2 = 0.1
REST_MIN_S = 1.5
REST_TAU_S = 0.5
# Windows whose truth speed is at least this count for the network's speed scale, m/s.
MOVING_MPS = 0.05


def stride_of(x: np.ndarray) -> tuple[int, np.ndarray]:
    """The stride between consecutive windows [N,6,T] and where the stream breaks: the shift by
    which most windows j+1 repeat window j, and the indices j+1 that do not (a gap or a
    rejected sample in the export starts a new stretch there). A DatasetError when no shift
    fits most of them (windows not cut from a stream)."""
    n, _, t = x.shape
    if n < 2:
        raise DatasetError("fewer than 2 windows: no stride to read. Fix: export a longer run")
    for s in range(1, t):
        follows = np.all(x[:-1, :, s:] == x[1:, :, : t - s], axis=(1, 2))
        if follows.mean() > 0.5:
            return s, np.flatnonzero(~follows) + 1
    raise DatasetError(
        "consecutive windows do not overlap: the run's windows are not cut from one stream. "
        "Fix: pass windows as `piggyback dataset export` writes them")


def stretches(n: int, breaks: np.ndarray) -> list[tuple[int, int]]:
    """The windows [a, b) between the breaks."""
    edges = [0, *breaks.tolist(), n]
    return [(a, b) for a, b in zip(edges[:-1], edges[1:]) if b > a]


def stream(x: np.ndarray, stride: int) -> np.ndarray:
    """The samples [6, (N-1)·stride + T] the windows [N,6,T] were cut from."""
    return np.concatenate([x[:, :, :stride].transpose(1, 0, 2).reshape(x.shape[1], -1), x[-1, :, stride:]], axis=1)


def _low_pass(s: np.ndarray, tau_s: float, fs: float) -> np.ndarray:
    a = (1 / fs) / (tau_s + 1 / fs)
    out = np.empty_like(s)
    state = s[:, 0].copy()
    for i in range(s.shape[1]):
        state += a * (s[:, i] - state)
        out[:, i] = state
    return out


def rests(s: np.ndarray, fs: float) -> list[tuple[int, int]]:
    """Rest periods [start, end) in samples, by an approximation of VQF's rest rule with the
    stage's thresholds (first-order low-passes where VQF has second-order ones: the windows do
    not carry the stage's own rest flag); start is where the stillness began (VQF reports rest
    `REST_MIN_S` later)."""
    gyr = np.linalg.norm(_low_pass(s[3:6], REST_TAU_S, fs), axis=0)
    acc = np.linalg.norm(s[0:3] - _low_pass(s[0:3], REST_TAU_S, fs), axis=0)
    still = np.concatenate([[False], (gyr < REST_GYR_RAD_S) & (acc < REST_ACC_MPS2), [False]])
    edges = np.flatnonzero(np.diff(still.astype(np.int8)))
    periods = [(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2])]
    return [(a, b) for a, b in periods if b - a >= REST_MIN_S * fs]


def window_velocities(s: np.ndarray, n: int, stride: int, window: int, fs: float) -> np.ndarray:
    """[N,2]: each window's mean velocity by the accelerometer alone, up to one constant (the
    velocity at the first sample): the horizontal HACF specific force integrated to each sample
    and averaged over the window's samples."""
    v = np.concatenate([np.zeros((2, 1)), np.cumsum(s[0:2].astype(np.float64), axis=1) / fs], axis=1)
    c = np.concatenate([np.zeros((2, 1)), np.cumsum(v, axis=1)], axis=1)
    starts = np.arange(n) * stride
    return ((c[:, starts + window] - c[:, starts]) / window).T


def all_pairs(still: np.ndarray, stretch: np.ndarray, max_lag: int) -> tuple[np.ndarray, np.ndarray]:
    """Every window pair (j1 < j2 ≤ j1 + max_lag) of one stretch, both without rotation."""
    j1s, j2s = [], []
    for lag in range(1, max_lag + 1):
        j1 = np.flatnonzero(still[:-lag] & still[lag:] & (stretch[:-lag] == stretch[lag:]))
        j1s.append(j1)
        j2s.append(j1 + lag)
    return np.concatenate(j1s), np.concatenate(j2s)


def changed(acc_v: np.ndarray, j1: np.ndarray, j2: np.ndarray, min_dv: float) -> tuple[np.ndarray, np.ndarray]:
    """The pairs whose accelerometer velocity change is at least `min_dv`."""
    keep = np.linalg.norm(acc_v[j2] - acc_v[j1], axis=1) >= min_dv
    return j1[keep], j2[keep]


def scale_estimate(v: np.ndarray, acc_v: np.ndarray, j1: np.ndarray, j2: np.ndarray) -> float:
    """Median of |Δv| / |Δv_acc| over the pairs (NaN without pairs)."""
    if len(j1) == 0:
        return float("nan")
    return float(np.median(np.linalg.norm(v[j2] - v[j1], axis=1) / np.linalg.norm(acc_v[j2] - acc_v[j1], axis=1)))


def deming_estimate(v: np.ndarray, acc_v: np.ndarray, j1: np.ndarray, j2: np.ndarray) -> float:
    """The slope of Δv on Δv_acc by Deming regression through the origin, over every pair (no
    selection, so no selection bias), with both sides' noise. The ratio of the two noises is that
    of their changes' robust spreads (median |Δ| per axis): most pairs of a drive have no true
    change, so the spread is the noise's."""
    if len(j1) == 0:
        return float("nan")
    a = (acc_v[j2] - acc_v[j1]).ravel()
    q = (v[j2] - v[j1]).ravel()
    sa, sq = np.median(np.abs(a)), np.median(np.abs(q))
    saq = float(np.mean(a * q))
    if sa == 0 or saq == 0:
        return float("nan")
    lam = (sq / sa) ** 2
    d = float(np.mean(q * q)) - lam * float(np.mean(a * a))
    return (d + math.sqrt(d * d + 4 * lam * saq * saq)) / (2 * saq)


ESTIMATORS = ("median", "deming")


def speed_scale(pred: np.ndarray, truth: np.ndarray) -> float:
    """Σ v̂·v / Σ |v|² over the windows that move."""
    m = np.linalg.norm(truth, axis=1) >= MOVING_MPS
    return float(np.sum(pred[m] * truth[m]) / np.sum(truth[m] ** 2)) if m.any() else float("nan")


def measure_run(x: np.ndarray, y: np.ndarray, pred: np.ndarray, fs: float, max_lag_s: float,
                gyr_max_rad_s: float, min_dv: float) -> dict:
    """One run's figures: its scale, the estimates and the rests."""
    n, _, t = x.shape
    stride, breaks = stride_of(x)
    acc_v = np.zeros((n, 2))
    stretch = np.zeros(n, int)
    found_rests, samples = 0, 0
    for k, (a, b) in enumerate(stretches(n, breaks)):
        s = stream(x[a:b], stride)
        acc_v[a:b] = window_velocities(s, b - a, stride, t, fs)
        stretch[a:b] = k
        found_rests += len(rests(s, fs))
        samples += s.shape[1]
    still = np.abs(x[:, 5, :]).max(axis=1) < gyr_max_rad_s
    y = y.astype(np.float64)
    pred = pred.astype(np.float64)
    lags = max(1, int(round(max_lag_s * fs / stride)))
    a1, a2 = all_pairs(still, stretch, lags)
    j1, j2 = changed(acc_v, a1, a2, min_dv)
    rmse = lambda p: float(np.sqrt(np.mean(np.sum((p - y) ** 2, axis=1))))  # noqa: E731
    row = {
        "windows": n, "stride": stride, "stretches": len(breaks) + 1, "minutes": samples / fs / 60,
        "rests": found_rests, "still_windows": float(still.mean()), "pairs": len(j1),
        "all_pairs": len(a1), "scale": speed_scale(pred, y), "rmse_mps": rmse(pred),
    }
    for name, f, (i1, i2) in (("median", scale_estimate, (j1, j2)), ("deming", deming_estimate, (a1, a2))):
        e = f(pred, acc_v, i1, i2)
        row[name] = {
            "estimate": e, "perfect_estimate": f(y, acc_v, i1, i2),
            "rmse_corrected_mps": rmse(pred / e) if math.isfinite(e) and e > 0 else float("nan"),
        }
    return row


def members(model: str, x: np.ndarray, k: int, yaw: np.ndarray | None = None) -> np.ndarray:
    """The model's K answers [K,N,2] in the HACF, each for the window turned by 2πi/K and
    turned back (the RAE stage's ensemble; it takes their per-axis median, this file their
    mean). With `yaw` the model is a heading-frame one: each window is turned by −yaw first
    (`dataset.to_frame`) and its answer back by +yaw."""
    if yaw is not None:
        turned, _ = rotate_xy(x, np.zeros((x.shape[0], 2), np.float32), -yaw.astype(np.float64))
        m = members(model, turned, k)
        c, sn = np.cos(yaw), np.sin(yaw)
        return np.stack([c * m[..., 0] - sn * m[..., 1], sn * m[..., 0] + c * m[..., 1]], axis=-1)
    import onnxruntime as ort

    sess = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    out = np.zeros((k, x.shape[0], 2))
    for i in range(k):
        theta = np.full(x.shape[0], 2 * math.pi * i / k)
        xr, _ = rotate_xy(x, np.zeros((x.shape[0], 2), np.float32), theta)
        p = np.concatenate([sess.run(None, {name: xr[b:b + 512]})[0] for b in range(0, len(xr), 512)])
        c, sn = math.cos(theta[0]), math.sin(theta[0])
        out[i] = np.stack([c * p[:, 0] + sn * p[:, 1], -sn * p[:, 0] + c * p[:, 1]], axis=1)
    return out


def write_corrected(out: str, name: str, t_ns: np.ndarray, m: np.ndarray, row: dict) -> None:
    """The run's velocity files (`method = "recorded"`): as the network gives them
    (`out/as-is`) and divided by each estimator's estimate (`out/<estimator>`; as is where it
    has none)."""
    v, c = m.mean(axis=0), spread_covariance(m)
    for sub, e in (("as-is", 1.0), *((k, row[k]["estimate"]) for k in ESTIMATORS)):
        e = e if math.isfinite(e) and e > 0 else 1.0
        os.makedirs(os.path.join(out, sub), exist_ok=True)
        write_velocities(os.path.join(out, sub, f"{name}.velocities.csv"), t_ns, v / e, c / e**2)


def summarize(rows: list[dict]) -> dict:
    mean = lambda v: float(np.mean(v)) if v else float("nan")  # noqa: E731
    out = {"runs": len(rows), "rests_per_run": mean([r["rests"] for r in rows]),
           "mean_abs_log_scale": mean([abs(math.log(r["scale"])) for r in rows]),
           "mean_rmse_mps": mean([r["rmse_mps"] for r in rows])}
    for name in ESTIMATORS:
        ok = [r for r in rows if math.isfinite(r[name]["estimate"]) and r[name]["estimate"] > 0]
        out[name] = {
            "runs_with_pairs": len(ok),
            "mean_abs_log_scale": mean([abs(math.log(r["scale"])) for r in ok]),
            "mean_abs_log_scale_corrected": mean([abs(math.log(r["scale"] / r[name]["estimate"])) for r in ok]),
            "perfect_estimate_mean": mean([r[name]["perfect_estimate"] for r in ok]),
            "perfect_estimate_min": min((r[name]["perfect_estimate"] for r in ok), default=float("nan")),
            "perfect_estimate_max": max((r[name]["perfect_estimate"] for r in ok), default=float("nan")),
            "mean_rmse_mps": mean([r["rmse_mps"] for r in ok]),
            "mean_rmse_corrected_mps": mean([r[name]["rmse_corrected_mps"] for r in ok]),
        }
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a `piggyback dataset export` directory")
    ap.add_argument("--model", required=True, help="an ONNX velocity model")
    ap.add_argument("--frame", choices=("hacf", "heading"), default="hacf", help="the model's frame")
    ap.add_argument("--split", default="test")
    ap.add_argument("--k", type=int, default=1, help="turned copies averaged (the RAE stage's K)")
    ap.add_argument("--max-lag", type=float, default=0.4, help="longest pair, s")
    ap.add_argument("--gyr-max-deg", type=float, default=2.0, help="|ω_z| bound of a window without rotation, °/s")
    ap.add_argument("--min-dv", type=float, default=0.1, help="smallest accelerometer velocity change, m/s")
    ap.add_argument("--json", help="write the figures here")
    ap.add_argument("--velocities", metavar="DIR",
                    help="also write each run's velocity files, as is and divided by each estimate "
                         "(DIR/as-is, DIR/median, DIR/deming), for `piggyback eval --velocities`")
    a = ap.parse_args(argv)
    try:
        m = load_manifest(a.data)
        runs = m.runs_in(a.split)
        if not runs:
            raise DatasetError(f"{a.data}: no run of split {a.split!r}. Fix: pass --split with one the manifest has")
        rows = []
        for run in runs:
            x, y, yaw = load_run(m, run)
            try:
                answers = members(a.model, x, a.k, yaw if a.frame == "heading" else None)
                row = measure_run(x, y, answers.mean(axis=0), m.sample_rate_hz, a.max_lag,
                                  math.radians(a.gyr_max_deg), a.min_dv)
                if a.velocities:
                    write_corrected(a.velocities, run.name, load_times(m, run), answers, row)
            except DatasetError as e:
                raise DatasetError(f"{os.path.join(m.root, run.inputs)}: run {run.name!r}: {e}") from None
            rows.append({"run": run.name, **row})
            est = "  ".join(f"{k} {row[k]['estimate']:.3f} (perfect network's {row[k]['perfect_estimate']:.3f}, "
                            f"RMSE -> {row[k]['rmse_corrected_mps']:.3f})" for k in ESTIMATORS)
            print(f"{run.name:<14} {row['minutes']:5.1f} min  rests {row['rests']:2d}  pairs {row['pairs']:4d}/"
                  f"{row['all_pairs']:5d}  scale {row['scale']:.3f}  RMSE {row['rmse_mps']:.3f} m/s  {est}", flush=True)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    summary = summarize(rows)
    print(json.dumps(summary, indent=1))
    if a.json:
        with open(a.json, "w", encoding="utf-8") as f:
            json.dump({"settings": vars(a), "runs": rows, "summary": summary}, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
