"""Write a small synthetic window data set in the exporter's exact format.

For tests and timing only: it has nothing to do with real robot motion. Each window holds a
constant planar acceleration and angular-rate offset plus noise, and its target velocity is a
fixed linear, rotation-equivariant rule of the window means:

    v = 0.5 * mean(acc_xy) + 0.4 * J mean(gyr_xy),   J = rotation by +90 degrees

so rotating a window about z rotates its target by the same angle, as with real data, and a
network can learn it quickly.
"""

from __future__ import annotations

import argparse
import os
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from dataset import write_dataset  # noqa: E402

GRAVITY = 9.81


def synth_target(x: np.ndarray) -> np.ndarray:
    acc = x[:, 0:2, :].mean(axis=2)
    gyr = x[:, 3:5, :].mean(axis=2)
    jg = np.stack([-gyr[:, 1], gyr[:, 0]], axis=1)
    return (0.5 * acc + 0.4 * jg).astype(np.float32)


def synth_windows(n: int, window: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    x = np.empty((n, 6, window), np.float32)
    c_acc = rng.normal(0.0, 1.0, (n, 2, 1))
    c_gyr = rng.normal(0.0, 0.5, (n, 2, 1))
    x[:, 0:2, :] = c_acc + 0.3 * rng.normal(size=(n, 2, window))
    x[:, 2, :] = GRAVITY + 0.05 * rng.normal(size=(n, window))
    x[:, 3:5, :] = c_gyr + 0.1 * rng.normal(size=(n, 2, window))
    x[:, 5, :] = rng.normal(0.0, 0.3, (n, 1)) + 0.02 * rng.normal(size=(n, window))
    y = synth_target(x)
    yaw = rng.uniform(-np.pi, np.pi, n).astype(np.float32)
    return x, y, yaw


def make_synthetic(root: str, train_runs: int = 3, val_runs: int = 1, test_runs: int = 1,
                   windows: int = 200, window: int = 64, seed: int = 0) -> str:
    rng = np.random.default_rng(seed)
    runs = []
    for split, count in (("train", train_runs), ("val", val_runs), ("test", test_runs)):
        for i in range(count):
            x, y, yaw = synth_windows(windows, window, rng)
            runs.append({"name": f"synth-{split}-{i:02d}", "source": "synthetic", "split": split,
                         "inputs": x, "targets": y, "yaw": yaw})
    return write_dataset(root, runs, window=window)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", help="folder to write (manifest.json and the .f32 files)")
    ap.add_argument("--train-runs", type=int, default=3)
    ap.add_argument("--val-runs", type=int, default=1)
    ap.add_argument("--test-runs", type=int, default=1)
    ap.add_argument("--windows", type=int, default=200, help="windows per run")
    ap.add_argument("--window", type=int, default=64)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    make_synthetic(a.out, a.train_runs, a.val_runs, a.test_runs, a.windows, a.window, a.seed)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
