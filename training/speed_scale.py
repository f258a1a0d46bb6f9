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
median of |Δv̂| / |Δv_acc| estimates the speed scale.

Two checks say whether that estimate can be used:

- **the estimate of a perfect network**: the same estimator with the truth's velocities in place
  of the network's. It must come out 1 on every run, or the correction would make a good
  network worse;
- **the network's scale before and after**: |log s| against |log(s / ŝ)|, run by run.

It also counts the rests (VQF's rule on the windows' signals: the gyro below 0.5 °/s and the
accelerometer within 0.1 m/s² of its low-pass, both low-passed at 0.5 s, for 1.5 s), which are
the only moments the robot's speed is known to be zero.

The windows must come from one continuous stream per run (`piggyback dataset export` of a
recording without gaps: consecutive windows overlap by the window less the stride); the stride
is read from the overlap. Only the prediction step needs onnxruntime (`training/requirements.txt`);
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

from dataset import DatasetError, load_manifest, load_run, rotate_xy  # noqa: E402

# VQF's rest rule with the stage's thresholds (plugins/rae-odometry/src/orientation.rs).
REST_GYR_RAD_S = math.radians(0.5)
REST_ACC_MPS2 = 0.1
REST_MIN_S = 1.5
REST_TAU_S = 0.5
# Windows whose truth speed is at least this count for the network's speed scale, m/s.
MOVING_MPS = 0.05


def stride_of(x: np.ndarray) -> int:
    """The stride between consecutive windows [N,6,T] of one stream: the shift by which window
    j+1 repeats window j. A DatasetError when no shift fits (windows not from one stream)."""
    n, _, t = x.shape
    if n < 2:
        raise DatasetError("fewer than 2 windows: no stride to read. Fix: export a longer run")
    for s in range(1, t):
        if np.array_equal(x[:-1, :, s:], x[1:, :, : t - s]):
            return s
    raise DatasetError(
        "consecutive windows do not overlap: the run's windows are not one continuous stream "
        "(a gap or a rejected sample in the export). Fix: export a recording without gaps")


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
    """Rest periods [start, end) in samples, by VQF's rule with the stage's thresholds; start
    is where the stillness began (VQF reports rest `REST_MIN_S` later)."""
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


def pairs(acc_v: np.ndarray, still: np.ndarray, max_lag: int, min_dv: float) -> tuple[np.ndarray, np.ndarray]:
    """Window pairs (j1 < j2 ≤ j1 + max_lag), both without rotation, whose accelerometer
    velocity change is at least `min_dv`."""
    j1s, j2s = [], []
    for lag in range(1, max_lag + 1):
        j1 = np.flatnonzero(still[:-lag] & still[lag:])
        j2 = j1 + lag
        keep = np.linalg.norm(acc_v[j2] - acc_v[j1], axis=1) >= min_dv
        j1s.append(j1[keep])
        j2s.append(j2[keep])
    return np.concatenate(j1s), np.concatenate(j2s)


def scale_estimate(v: np.ndarray, acc_v: np.ndarray, j1: np.ndarray, j2: np.ndarray) -> float:
    """Median of |Δv| / |Δv_acc| over the pairs (NaN without pairs)."""
    if len(j1) == 0:
        return float("nan")
    return float(np.median(np.linalg.norm(v[j2] - v[j1], axis=1) / np.linalg.norm(acc_v[j2] - acc_v[j1], axis=1)))


def speed_scale(pred: np.ndarray, truth: np.ndarray) -> float:
    """Σ v̂·v / Σ |v|² over the windows that move."""
    m = np.linalg.norm(truth, axis=1) >= MOVING_MPS
    return float(np.sum(pred[m] * truth[m]) / np.sum(truth[m] ** 2)) if m.any() else float("nan")


def measure_run(x: np.ndarray, y: np.ndarray, pred: np.ndarray, fs: float, max_lag_s: float,
                gyr_max_rad_s: float, min_dv: float) -> dict:
    """One run's figures: its scale, the estimates and the rests."""
    n, _, t = x.shape
    stride = stride_of(x)
    s = stream(x, stride)
    acc_v = window_velocities(s, n, stride, t, fs)
    still = np.abs(x[:, 5, :]).max(axis=1) < gyr_max_rad_s
    j1, j2 = pairs(acc_v, still, max(1, int(round(max_lag_s * fs / stride))), min_dv)
    y = y.astype(np.float64)
    pred = pred.astype(np.float64)
    scale = speed_scale(pred, y)
    estimate = scale_estimate(pred, acc_v, j1, j2)
    rmse = lambda p: float(np.sqrt(np.mean(np.sum((p - y) ** 2, axis=1))))  # noqa: E731
    return {
        "windows": n, "stride": stride, "minutes": s.shape[1] / fs / 60,
        "rests": len(rests(s, fs)), "still_windows": float(still.mean()), "pairs": len(j1),
        "scale": scale, "estimate": estimate, "perfect_estimate": scale_estimate(y, acc_v, j1, j2),
        "rmse_mps": rmse(pred),
        "rmse_corrected_mps": rmse(pred / estimate) if math.isfinite(estimate) and estimate > 0 else float("nan"),
    }


def predict(model: str, x: np.ndarray, k: int) -> np.ndarray:
    """The model's velocities [N,2], averaged over K turned copies as the RAE stage does."""
    import onnxruntime as ort

    sess = ort.InferenceSession(model, providers=["CPUExecutionProvider"])
    name = sess.get_inputs()[0].name
    out = np.zeros((x.shape[0], 2))
    for i in range(k):
        theta = np.full(x.shape[0], 2 * math.pi * i / k)
        xr, _ = rotate_xy(x, np.zeros((x.shape[0], 2), np.float32), theta)
        p = np.concatenate([sess.run(None, {name: xr[b:b + 512]})[0] for b in range(0, len(xr), 512)])
        c, sn = math.cos(theta[0]), math.sin(theta[0])
        out += np.stack([c * p[:, 0] + sn * p[:, 1], -sn * p[:, 0] + c * p[:, 1]], axis=1) / k
    return out


def summarize(rows: list[dict]) -> dict:
    ok = [r for r in rows if math.isfinite(r["estimate"]) and r["estimate"] > 0]
    mean = lambda v: float(np.mean(v)) if v else float("nan")  # noqa: E731
    return {
        "runs": len(rows), "runs_with_pairs": len(ok),
        "mean_abs_log_scale": mean([abs(math.log(r["scale"])) for r in ok]),
        "mean_abs_log_scale_corrected": mean([abs(math.log(r["scale"] / r["estimate"])) for r in ok]),
        "perfect_estimate_min": min((r["perfect_estimate"] for r in ok), default=float("nan")),
        "perfect_estimate_max": max((r["perfect_estimate"] for r in ok), default=float("nan")),
        "mean_rmse_mps": mean([r["rmse_mps"] for r in ok]),
        "mean_rmse_corrected_mps": mean([r["rmse_corrected_mps"] for r in ok]),
        "rests_per_run": mean([r["rests"] for r in rows]),
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, help="a `piggyback dataset export` directory")
    ap.add_argument("--model", required=True, help="a HACF-frame ONNX model")
    ap.add_argument("--split", default="test")
    ap.add_argument("--k", type=int, default=1, help="turned copies averaged (the RAE stage's K)")
    ap.add_argument("--max-lag", type=float, default=0.4, help="longest pair, s")
    ap.add_argument("--gyr-max-deg", type=float, default=2.0, help="|ω_z| bound of a window without rotation, °/s")
    ap.add_argument("--min-dv", type=float, default=0.1, help="smallest accelerometer velocity change, m/s")
    ap.add_argument("--json", help="write the figures here")
    a = ap.parse_args(argv)
    try:
        m = load_manifest(a.data)
        runs = m.runs_in(a.split)
        if not runs:
            raise DatasetError(f"{a.data}: no run of split {a.split!r}. Fix: pass --split with one the manifest has")
        rows = []
        for run in runs:
            x, y, _ = load_run(m, run)
            try:
                row = measure_run(x, y, predict(a.model, x, a.k), m.sample_rate_hz, a.max_lag,
                                  math.radians(a.gyr_max_deg), a.min_dv)
            except DatasetError as e:
                raise DatasetError(f"{os.path.join(m.root, run.inputs)}: run {run.name!r}: {e}") from None
            rows.append({"run": run.name, **row})
            print(f"{run.name:<14} {row['minutes']:5.1f} min  rests {row['rests']:2d}  pairs {row['pairs']:4d}  "
                  f"scale {row['scale']:.3f}  estimate {row['estimate']:.3f}  "
                  f"perfect network's estimate {row['perfect_estimate']:.3f}  "
                  f"RMSE {row['rmse_mps']:.3f} -> {row['rmse_corrected_mps']:.3f} m/s", flush=True)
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
