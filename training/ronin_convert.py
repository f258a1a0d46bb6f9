"""RoNIN-format sequences -> piggyback import files (IMU CSV + TUM ground truth).

The public RoNIN data set (Yan et al. 2020, http://ronin.cs.sfu.ca/) stores each sequence as a
folder with `info.json` and `data.hdf5` (200 Hz, phone frame). This script only *reformats*
it; the windows are then made by the Rust exporter, so RoNIN data goes through exactly the
preprocessing (VQF, HACF) the odometry stage runs:

    python training/ronin_convert.py RONIN/train_dataset_1/a000_1 ... -o out/ronin
    for d in out/ronin/*/; do
        piggyback import "$d/imu.csv" --truth "$d/truth.tum" -o "$d/run.mcap"
    done
    piggyback dataset export out/ronin/*/run.mcap --split train -o out/ronin-windows

Per sequence it writes `OUT/<name>/imu.csv` (header `t,ax,ay,az,gx,gy,gz`; s, m/s², rad/s,
phone frame) and `OUT/<name>/truth.tum` (`t x y z qx qy qz qw`: the Tango body position and
the phone's orientation in the Tango world frame, z up), both at `--rate` Hz (default 50, the
stage's rate), plus `OUT/<name>/convert.json` (what was done).

What is read, as RoNIN's own loader reads it:

* `synced/time` (s), `synced/gyro_uncalib`, `synced/acce` (phone frame, gravity included);
* calibration from `info.json`: gyro − `imu_init_gyro_bias`; `imu_acce_scale` · (acce −
  `imu_acce_bias`);
* orientation: `synced/game_rv` (w x y z), aligned to the Tango frame at the first sample with
  `pose/tango_ori[0]` and `info.json`'s `start_calibration`:
  q = tango_ori[0] · start_calibration · game_rv[0]⁻¹ · game_rv;
* position: `pose/tango_pos`; samples before `info.json`'s `start_frame` are dropped.

Down-sampling 200 -> 50 Hz averages each block of 4 samples (a box anti-alias filter); the
block's time is the mean of its timestamps, its orientation the normalised mean of its
(sign-aligned) quaternions. The input rate must be an integer multiple of `--rate`.

Every refusal names the file, the field and what to do; nothing is written for a sequence
that is refused (its folder is removed again), the other sequences are still converted and
the exit status is 1.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys

import numpy as np

FORMAT = "piggyback-ronin-convert"
VERSION = 1


class ConvertError(Exception):
    """A sequence that cannot be converted; the message names file, field and fix."""


def qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of quaternions [..., 4] in w x y z order."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def qconj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def _info_vector(info: dict, key: str, n: int, path: str, default=None) -> np.ndarray:
    if key not in info:
        if default is not None:
            return np.asarray(default, dtype=np.float64)
        raise ConvertError(f"{path}: field {key!r} is missing; RoNIN's info.json has it (a list of {n} numbers)")
    v = np.asarray(info[key], dtype=np.float64)
    if v.shape != (n,) or not np.all(np.isfinite(v)):
        raise ConvertError(f"{path}: field {key!r} = {info[key]!r}: expected {n} finite numbers")
    return v


def _dataset(f, key: str, cols: int | None, path: str) -> np.ndarray:
    if key not in f:
        raise ConvertError(f"{path}: dataset {key!r} is missing; is this a RoNIN data.hdf5?")
    a = np.asarray(f[key], dtype=np.float64)
    want = (a.shape[0],) if cols is None else (a.shape[0], cols)
    if a.shape != want:
        raise ConvertError(f"{path}: dataset {key!r} has shape {a.shape}, expected {want}")
    bad = ~np.isfinite(a.reshape(a.shape[0], -1)).all(axis=1)
    if bad.any():
        raise ConvertError(
            f"{path}: dataset {key!r} row {int(np.argmax(bad))} is not finite "
            f"({int(bad.sum())} such rows); repair or trim the sequence"
        )
    return a


def load_sequence(seq_dir: str) -> dict:
    """Calibrated 200 Hz arrays of one sequence, aligned to the Tango frame, from start_frame."""
    import h5py  # only needed here: the module imports without it

    info_path = os.path.join(seq_dir, "info.json")
    data_path = os.path.join(seq_dir, "data.hdf5")
    for p in (info_path, data_path):
        if not os.path.isfile(p):
            raise ConvertError(f"{p}: not found; a RoNIN sequence folder holds info.json and data.hdf5")
    try:
        with open(info_path) as fh:
            info = json.load(fh)
    except (OSError, json.JSONDecodeError) as e:
        raise ConvertError(f"{info_path}: cannot read it as JSON: {e}") from e
    if not isinstance(info, dict):
        raise ConvertError(f"{info_path}: expected a JSON object")
    gyro_bias = _info_vector(info, "imu_init_gyro_bias", 3, info_path)
    acce_bias = _info_vector(info, "imu_acce_bias", 3, info_path)
    acce_scale = _info_vector(info, "imu_acce_scale", 3, info_path)
    calib = _info_vector(info, "start_calibration", 4, info_path, default=[1.0, 0.0, 0.0, 0.0])
    start = info.get("start_frame", 0)
    if not isinstance(start, int) or start < 0:
        raise ConvertError(f"{info_path}: field 'start_frame' = {start!r}: expected an integer >= 0")
    with h5py.File(data_path, "r") as f:
        ts = _dataset(f, "synced/time", None, data_path)
        gyro = _dataset(f, "synced/gyro_uncalib", 3, data_path)
        acce = _dataset(f, "synced/acce", 3, data_path)
        game_rv = _dataset(f, "synced/game_rv", 4, data_path)
        pos = _dataset(f, "pose/tango_pos", 3, data_path)
        tango_ori = _dataset(f, "pose/tango_ori", 4, data_path)
    n = ts.shape[0]
    for key, a in (("synced/gyro_uncalib", gyro), ("synced/acce", acce), ("synced/game_rv", game_rv),
                   ("pose/tango_pos", pos), ("pose/tango_ori", tango_ori)):
        if a.shape[0] != n:
            raise ConvertError(f"{data_path}: dataset {key!r} has {a.shape[0]} rows, synced/time has {n}")
    if start >= n - 1:
        raise ConvertError(f"{info_path}: field 'start_frame' = {start} leaves no samples ({n} in the file)")
    dt = np.diff(ts)
    if np.any(dt <= 0):
        i = int(np.argmax(dt <= 0)) + 1
        raise ConvertError(f"{data_path}: dataset 'synced/time' row {i} is not after row {i - 1}; the time must increase")
    for key, q in (("synced/game_rv", game_rv), ("pose/tango_ori", tango_ori)):
        norms = np.linalg.norm(q, axis=1)
        if np.any(norms < 1e-6):
            raise ConvertError(f"{data_path}: dataset {key!r} row {int(np.argmax(norms < 1e-6))} is a zero quaternion")
    game_rv = game_rv / np.linalg.norm(game_rv, axis=1, keepdims=True)
    q0 = tango_ori[0] / np.linalg.norm(tango_ori[0])
    calib = calib / np.linalg.norm(calib)
    rotor = qmul(qmul(q0, calib), qconj(game_rv[0]))
    ori = qmul(np.broadcast_to(rotor, game_rv.shape), game_rv)
    return {
        "name": os.path.basename(os.path.normpath(seq_dir)),
        "t": ts[start:],
        "gyr": (gyro - gyro_bias)[start:],
        "acc": (acce_scale * (acce - acce_bias))[start:],
        "pos": pos[start:],
        "ori": ori[start:],
        "start_frame": start,
    }


def downsample(seq: dict, rate_hz: float) -> dict:
    """Block means of `factor` samples, factor = input rate / rate_hz (an integer)."""
    t = seq["t"]
    in_rate = (len(t) - 1) / (t[-1] - t[0])
    factor = int(round(in_rate / rate_hz))
    if factor < 1 or abs(in_rate / factor - rate_hz) > 0.02 * rate_hz:
        raise ConvertError(
            f"{seq['name']}: input rate {in_rate:.2f} Hz is not an integer multiple of --rate {rate_hz} Hz; "
            "choose --rate accordingly"
        )
    m = (len(t) // factor) * factor
    if m == 0:
        raise ConvertError(f"{seq['name']}: fewer than {factor} samples")

    def block(a: np.ndarray) -> np.ndarray:
        return a[:m].reshape(m // factor, factor, *a.shape[1:]).mean(axis=1)

    q = seq["ori"][:m].reshape(m // factor, factor, 4).copy()
    sign = np.sign(np.sum(q * q[:, :1, :], axis=2, keepdims=True))
    sign[sign == 0] = 1.0
    q = (q * sign).mean(axis=1)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    return {
        **seq,
        "t": block(t),
        "acc": block(seq["acc"]),
        "gyr": block(seq["gyr"]),
        "pos": block(seq["pos"]),
        "ori": q,
        "factor": factor,
        "input_rate_hz": in_rate,
    }


def write_sequence(seq: dict, out_dir: str, rate_hz: float, source: str) -> dict:
    d = os.path.join(out_dir, seq["name"])
    os.makedirs(d, exist_ok=True)
    try:
        with open(os.path.join(d, "imu.csv"), "w") as fh:
            fh.write("t,ax,ay,az,gx,gy,gz\n")
            for t, a, g in zip(seq["t"], seq["acc"], seq["gyr"]):
                fh.write(f"{t:.9f},{a[0]:.9g},{a[1]:.9g},{a[2]:.9g},{g[0]:.9g},{g[1]:.9g},{g[2]:.9g}\n")
        with open(os.path.join(d, "truth.tum"), "w") as fh:
            fh.write("# t x y z qx qy qz qw  (phone orientation, Tango world frame, z up)\n")
            for t, p, q in zip(seq["t"], seq["pos"], seq["ori"]):
                fh.write(f"{t:.9f} {p[0]:.9g} {p[1]:.9g} {p[2]:.9g} {q[1]:.9g} {q[2]:.9g} {q[3]:.9g} {q[0]:.9g}\n")
        record = {
            "format": FORMAT,
            "version": VERSION,
            "source": source,
            "samples": int(len(seq["t"])),
            "rate_hz": rate_hz,
            "input_rate_hz": round(float(seq["input_rate_hz"]), 3),
            "block": int(seq["factor"]),
            "start_frame": int(seq["start_frame"]),
            "duration_s": round(float(seq["t"][-1] - seq["t"][0]), 3),
        }
        with open(os.path.join(d, "convert.json"), "w") as fh:
            json.dump(record, fh, indent=1)
            fh.write("\n")
    except BaseException:
        shutil.rmtree(d, ignore_errors=True)
        raise
    return record


def convert(seq_dir: str, out_dir: str, rate_hz: float = 50.0) -> dict:
    seq = downsample(load_sequence(seq_dir), rate_hz)
    return write_sequence(seq, out_dir, rate_hz, os.path.abspath(seq_dir))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("sequences", nargs="+", help="RoNIN sequence folders (each with info.json and data.hdf5)")
    ap.add_argument("-o", "--out", required=True, help="output folder (one subfolder per sequence)")
    ap.add_argument("--rate", type=float, default=50.0, help="output rate in Hz (default 50, the stage's)")
    args = ap.parse_args(argv)
    if not args.rate > 0:
        ap.error("--rate must be > 0")
    failed = 0
    for s in args.sequences:
        try:
            r = convert(s, args.out, args.rate)
            print(f"{s}: {r['samples']} samples, {r['duration_s']:.1f} s -> {os.path.join(args.out, os.path.basename(os.path.normpath(s)))}")
        except ConvertError as e:
            failed += 1
            print(f"refused: {e}", file=sys.stderr)
    if failed:
        print(f"{failed} of {len(args.sequences)} sequences refused", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
