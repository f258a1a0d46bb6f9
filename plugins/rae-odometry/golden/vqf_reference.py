#!/usr/bin/env python3
"""Reference outputs of the PyPI `vqf` package (the VQF authors' C++ with Python bindings).

Two jobs, one script, so that the reference is always driven the same way:

``fixtures``
    Runs the reference on fixed inputs and writes the golden files that
    ``tests/golden.rs`` compares our Rust filter against, sample by sample:

    * ``vqf_authors``: the authors' own test recording (``imu_data.npz``, MIT, 285.714 Hz);
    * ``synth_long_rest``: 50 Hz, a phone on a robot that rests for long stretches (rest
      detection and rest bias estimation);
    * ``synth_fast_turns``: 50 Hz, spins up to 4 rad/s in both directions, tilted mount;
    * ``synth_long_rest_custom`` / ``synth_fast_turns_custom``: the same inputs with
      non-default parameters, so that every 6D parameter is shown to reach the filter.

    The synthesized inputs are generated deterministically here (fixed seeds, pinned numpy).

``broad``
    Exports the BROAD trials (HDF5, read with h5py) to a compact binary cache that the Rust
    test ``tests/broad.rs`` reads (so the Rust side needs no HDF5 library), together with the
    reference's inclination and heading RMSE on each trial.

File formats (all little-endian) are documented in ``golden/README.md``.

Usage (from the repository root, inside the venv made from ``golden/requirements.txt``)::

    python plugins/rae-odometry/golden/vqf_reference.py fixtures \
        --vqf-data ../shared/data/vqf/imu_data.npz --out plugins/rae-odometry/golden/fixtures
    python plugins/rae-odometry/golden/vqf_reference.py broad \
        --broad-dir ../shared/data/broad --out "$PIGGYBACK_BROAD_CACHE"
"""

from __future__ import annotations

import argparse
import glob
import importlib.metadata
import json
import os
import struct
import sys

import numpy as np
import vqf

FIXTURE_MAGIC = b"PBGOLD01"
BROAD_MAGIC = b"PBBROAD1"
FORMAT_VERSION = 1

# Mapping from our config names (Rust `VqfParams`, snake_case) to the reference's names.
PARAM_NAMES = {
    "tau_acc": "tauAcc",
    "motion_bias_est_enabled": "motionBiasEstEnabled",
    "rest_bias_est_enabled": "restBiasEstEnabled",
    "bias_sigma_init": "biasSigmaInit",
    "bias_forgetting_time": "biasForgettingTime",
    "bias_clip": "biasClip",
    "bias_sigma_motion": "biasSigmaMotion",
    "bias_vertical_forgetting_factor": "biasVerticalForgettingFactor",
    "bias_sigma_rest": "biasSigmaRest",
    "rest_min_t": "restMinT",
    "rest_filter_tau": "restFilterTau",
    "rest_th_gyr": "restThGyr",
    "rest_th_acc": "restThAcc",
}

CUSTOM_REST_PARAMS = {
    "tau_acc": 1.5,
    "motion_bias_est_enabled": False,
    "rest_bias_est_enabled": True,
    "bias_sigma_init": 1.0,
    "bias_forgetting_time": 50.0,
    "bias_clip": 3.0,
    "bias_sigma_rest": 0.05,
    "rest_min_t": 1.0,
    "rest_filter_tau": 0.3,
    "rest_th_gyr": 3.0,
    "rest_th_acc": 0.3,
}

CUSTOM_MOTION_PARAMS = {
    "tau_acc": 4.5,
    "motion_bias_est_enabled": True,
    "rest_bias_est_enabled": False,
    "bias_sigma_motion": 0.2,
    "bias_vertical_forgetting_factor": 0.001,
    "bias_sigma_init": 0.3,
    "bias_clip": 1.5,
}

GRAVITY = 9.81


def run_reference(ts: float, gyr: np.ndarray, acc: np.ndarray, params: dict) -> dict:
    """Runs the reference C++ VQF (6D: no magnetometer) and returns its per-sample outputs."""
    ref_params = {PARAM_NAMES[k]: v for k, v in params.items()}
    # 6D only: the magnetometer parameters are irrelevant, but keep disturbance rejection at its
    # default so the parameter set is exactly the reference's except for what we list.
    f = vqf.VQF(ts, **ref_params)
    out = f.updateBatch(np.ascontiguousarray(gyr, dtype=float), np.ascontiguousarray(acc, dtype=float))
    return {"quat": out["quat6D"], "bias": out["bias"], "rest": out["restDetected"].astype(bool)}


# --------------------------------------------------------------------------------------------
# Synthesized 50 Hz inputs
# --------------------------------------------------------------------------------------------

def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ])


def quat_from_rotvec(v: np.ndarray) -> np.ndarray:
    angle = float(np.linalg.norm(v))
    if angle < 1e-15:
        return np.array([1.0, 0.5 * v[0], 0.5 * v[1], 0.5 * v[2]]) / np.sqrt(1.0 + 0.25 * angle * angle)
    axis = v / angle
    return np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * axis])


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


def smooth_step(t: np.ndarray, t0: float, t1: float) -> np.ndarray:
    """0 before t0, 1 after t1, a cosine ramp between."""
    s = np.clip((t - t0) / (t1 - t0), 0.0, 1.0)
    return 0.5 - 0.5 * np.cos(np.pi * s)


def synthesize(rate_hz: float, robot_rate_b: np.ndarray, acc_world: np.ndarray, mount: np.ndarray,
               gyr_bias: np.ndarray, gyr_noise: float, acc_noise: float, seed: int):
    """Phone-frame gyro and accelerometer readings for a robot moving with body rates
    ``robot_rate_b`` (N x 3, rad/s, robot frame) and world linear acceleration ``acc_world``
    (N x 3, m/s², z up), with the phone fixed to the robot by the rotation ``mount`` (quaternion,
    phone frame -> robot frame).

    The angular rate is held constant over each sample period (which is also how the filter
    integrates it), and accelerometer sample k is the specific force at the end of period k.
    """
    n = robot_rate_b.shape[0]
    dt = 1.0 / rate_hz
    rng = np.random.default_rng(seed)
    r_mount = quat_to_matrix(mount)
    q_robot = np.array([1.0, 0.0, 0.0, 0.0])
    gyr = np.empty((n, 3))
    acc = np.empty((n, 3))
    for k in range(n):
        q_robot = quat_mul(q_robot, quat_from_rotvec(robot_rate_b[k] * dt))
        q_robot /= np.linalg.norm(q_robot)
        r_phone = quat_to_matrix(q_robot) @ r_mount
        gyr[k] = r_mount.T @ robot_rate_b[k]
        acc[k] = r_phone.T @ (acc_world[k] + np.array([0.0, 0.0, GRAVITY]))
    gyr += gyr_bias + gyr_noise * rng.standard_normal((n, 3))
    acc += acc_noise * rng.standard_normal((n, 3))
    # Round to float32 so the fixture stores the inputs exactly as the reference saw them.
    return gyr.astype(np.float32).astype(float), acc.astype(np.float32).astype(float)


def planar_world_acc(t: np.ndarray, yaw_rate: np.ndarray, speed: np.ndarray, dt: float) -> np.ndarray:
    yaw = np.cumsum(yaw_rate) * dt
    dspeed = np.gradient(speed, dt)
    heading = np.stack([np.cos(yaw), np.sin(yaw)], axis=1)
    left = np.stack([-np.sin(yaw), np.cos(yaw)], axis=1)
    a2 = dspeed[:, None] * heading + (speed * yaw_rate)[:, None] * left
    return np.concatenate([a2, np.zeros((t.size, 1))], axis=1)


def synth_long_rest(rate_hz: float = 50.0):
    """120 s: rest 30 s, drive and turn 25 s, rest 40 s, drive 15 s, rest 10 s."""
    dt = 1.0 / rate_hz
    t = np.arange(int(120 * rate_hz)) * dt
    moving = (smooth_step(t, 30, 31) - smooth_step(t, 54, 55)) + (smooth_step(t, 95, 96) - smooth_step(t, 109, 110))
    yaw_rate = moving * (0.6 * np.sin(2 * np.pi * t / 7.0) + 0.3 * np.sin(2 * np.pi * t / 2.3))
    speed = moving * 0.3
    wobble = moving[:, None] * np.stack([0.04 * np.sin(2 * np.pi * 3.1 * t), 0.03 * np.sin(2 * np.pi * 2.3 * t + 1.0),
                                         np.zeros_like(t)], axis=1)
    rate_b = wobble + np.stack([np.zeros_like(t), np.zeros_like(t), yaw_rate], axis=1)
    acc_w = planar_world_acc(t, yaw_rate, speed, dt)
    # portrait, screen facing backwards, tilted 20 degrees back
    mount = quat_mul(quat_from_rotvec(np.array([0.0, 0.0, -np.pi / 2])),
                     quat_from_rotvec(np.array([np.pi / 2 - np.radians(20.0), 0.0, 0.0])))
    return synthesize(rate_hz, rate_b, acc_w, mount, gyr_bias=np.array([0.012, -0.007, 0.009]),
                      gyr_noise=0.003, acc_noise=0.03, seed=4)


def synth_fast_turns(rate_hz: float = 50.0):
    """90 s: short rest, then spins with yaw rates up to 4 rad/s, direction changing every 2.5 s."""
    dt = 1.0 / rate_hz
    t = np.arange(int(90 * rate_hz)) * dt
    on = smooth_step(t, 3, 4)
    period = 2.5
    phase = np.floor(t / period)
    sign = np.where(phase % 2 == 0, 1.0, -1.0)
    amplitude = 1.5 + 2.5 * (0.5 + 0.5 * np.sin(0.37 * phase))
    frac = (t % period) / period
    envelope = np.sin(np.pi * frac) ** 2
    yaw_rate = on * sign * amplitude * envelope
    speed = on * (0.25 + 0.1 * np.sin(2 * np.pi * t / 11.0))
    wobble = on[:, None] * np.stack([0.08 * np.sin(2 * np.pi * 4.3 * t), 0.06 * np.sin(2 * np.pi * 3.7 * t + 0.5),
                                     np.zeros_like(t)], axis=1)
    rate_b = wobble + np.stack([np.zeros_like(t), np.zeros_like(t), yaw_rate], axis=1)
    acc_w = planar_world_acc(t, yaw_rate, speed, dt)
    # landscape, camera looking 30 degrees to the left of forward and tilted down 15 degrees
    mount = quat_mul(quat_from_rotvec(np.array([0.0, 0.0, np.radians(30.0)])),
                     quat_mul(quat_from_rotvec(np.array([0.0, np.radians(90.0 + 15.0), 0.0])),
                              quat_from_rotvec(np.array([0.0, 0.0, np.pi / 2]))))
    return synthesize(rate_hz, rate_b, acc_w, mount, gyr_bias=np.array([-0.006, 0.004, 0.011]),
                      gyr_noise=0.004, acc_noise=0.05, seed=7)


# --------------------------------------------------------------------------------------------
# Fixture writer
# --------------------------------------------------------------------------------------------

def write_fixture(path: str, gyr: np.ndarray, acc: np.ndarray, ref: dict) -> None:
    n = gyr.shape[0]
    rec = np.zeros(n, dtype=np.dtype([
        ("gyr", "<f4", 3), ("acc", "<f4", 3), ("quat", "<f4", 4), ("bias", "<f4", 3), ("rest", "u1"),
    ]))
    rec["gyr"] = gyr
    rec["acc"] = acc
    rec["quat"] = ref["quat"]
    rec["bias"] = ref["bias"]
    rec["rest"] = ref["rest"]
    with open(path, "wb") as fh:
        fh.write(FIXTURE_MAGIC)
        fh.write(struct.pack("<II", n, 0))
        fh.write(rec.tobytes())


def read_sim_imu(path: str, limit: int):
    """The first `limit` IMU samples (phone frame) of one of our recordings, via the PyPI `mcap`
    and `mcap-protobuf-support` packages (the schema travels in the file)."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
    gyr, acc = [], []
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        for _schema, _channel, _message, m in reader.iter_decoded_messages(topics=["/imu"]):
            gyr.append((m.gyr.x, m.gyr.y, m.gyr.z))
            acc.append((m.acc.x, m.acc.y, m.acc.z))
            if len(gyr) >= limit:
                break
    return np.asarray(gyr, dtype=float), np.asarray(acc, dtype=float)


def cmd_fixtures(args: argparse.Namespace) -> int:
    os.makedirs(args.out, exist_ok=True)
    cases = []

    data = np.load(args.vqf_data)
    rate = float(data["sampling_rate"])
    gyr = data["gyr"].astype(float)
    acc = data["acc"].astype(float)
    cases.append(("vqf_authors", "authors' test recording imu_data.npz (MIT), all samples", rate, gyr, acc, {}))

    gyr, acc = synth_long_rest()
    cases.append(("synth_long_rest", "synthesized 50 Hz, long rests, portrait tilted mount", 50.0, gyr, acc, {}))
    cases.append(("synth_long_rest_custom", "synth_long_rest inputs, non-default rest parameters", 50.0, gyr, acc,
                  CUSTOM_REST_PARAMS))
    gyr, acc = synth_fast_turns()
    cases.append(("synth_fast_turns", "synthesized 50 Hz, turns up to 4 rad/s, landscape tilted mount", 50.0, gyr, acc,
                  {}))
    cases.append(("synth_fast_turns_custom", "synth_fast_turns inputs, non-default motion-bias parameters", 50.0, gyr,
                  acc, CUSTOM_MOTION_PARAMS))
    if args.sim_mcap:
        gyr, acc = read_sim_imu(args.sim_mcap, args.sim_samples)
        cases.append(("sim_demo", f"our simulator at 50 Hz (the bundled demo, first {gyr.shape[0]} samples: "
                      "rest on the dock, undocking, edge pass; phone-class noise, vibration, jitter, drops)",
                      50.0, gyr, acc, {}))

    manifest = {"format_version": FORMAT_VERSION, "generator": f"vqf=={importlib.metadata.version('vqf')}",
                "cases": []}
    for name, source, rate, gyr, acc, params in cases:
        ref = run_reference(1.0 / rate, gyr, acc, params)
        fname = f"{name}.bin"
        write_fixture(os.path.join(args.out, fname), gyr, acc, ref)
        manifest["cases"].append({
            "name": name, "file": fname, "source": source, "sample_rate_hz": rate,
            "samples": int(gyr.shape[0]), "params": params,
            "rest_samples": int(ref["rest"].sum()),
        })
        print(f"{name}: {gyr.shape[0]} samples, {int(ref['rest'].sum())} at rest", file=sys.stderr)
    with open(os.path.join(args.out, "manifest.json"), "w") as fh:
        json.dump(manifest, fh, indent=2, sort_keys=True)
        fh.write("\n")
    return 0


# --------------------------------------------------------------------------------------------
# BROAD export and scoring
# --------------------------------------------------------------------------------------------

def quat_conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_mul_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    w1, x1, y1, z1 = a.T
    w2, x2, y2, z2 = b.T
    return np.stack([
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    ], axis=1)


def broad_errors(q_imu: np.ndarray, q_opt: np.ndarray, movement: np.ndarray):
    """Inclination and heading RMSE in degrees, as defined in golden/README.md.

    Error quaternion in the earth frame e = q_imu * conj(q_opt), split as e = e_heading * e_incl
    with e_heading a rotation about z. Inclination error: angle between the z axes,
    2*acos(sqrt(w^2 + z^2)). Heading error: 2*atan2(z, w), with its circular mean over the scored
    samples removed (a 6D filter has an arbitrary constant heading). Scored: `movement` samples
    with a finite optical quaternion.
    """
    valid = movement & np.all(np.isfinite(q_opt), axis=1) & np.all(np.isfinite(q_imu), axis=1)
    qi = q_imu[valid] / np.linalg.norm(q_imu[valid], axis=1)[:, None]
    qo = q_opt[valid] / np.linalg.norm(q_opt[valid], axis=1)[:, None]
    e = quat_mul_rows(qi, quat_conj(qo))
    w, z = e[:, 0], e[:, 3]
    incl = 2.0 * np.arccos(np.clip(np.sqrt(w * w + z * z), 0.0, 1.0))
    heading = 2.0 * np.arctan2(z, w)
    offset = np.arctan2(np.mean(np.sin(heading)), np.mean(np.cos(heading)))
    dh = np.angle(np.exp(1j * (heading - offset)))
    return float(np.degrees(np.sqrt(np.mean(incl ** 2)))), float(np.degrees(np.sqrt(np.mean(dh ** 2)))), int(valid.sum())


def cmd_broad(args: argparse.Namespace) -> int:
    import h5py

    files = sorted(glob.glob(os.path.join(args.broad_dir, "*.hdf5")))
    if not files:
        print(f"error: no *.hdf5 files in {args.broad_dir}", file=sys.stderr)
        return 2
    os.makedirs(args.out, exist_ok=True)
    summary = {"format_version": FORMAT_VERSION, "trials": []}
    for path in files:
        trial = os.path.splitext(os.path.basename(path))[0]
        with h5py.File(path, "r") as h:
            rate = float(h.attrs["sampling_rate"])
            gyr = np.asarray(h["imu_gyr"], dtype=float)
            acc = np.asarray(h["imu_acc"], dtype=float)
            q_opt = np.asarray(h["opt_quat"], dtype=float)
            movement = np.asarray(h["movement"], dtype=bool)
        ref = run_reference(1.0 / rate, gyr, acc, {})
        incl, head, scored = broad_errors(ref["quat"], q_opt, movement)
        n = gyr.shape[0]
        rec = np.zeros(n, dtype=np.dtype([("gyr", "<f8", 3), ("acc", "<f8", 3), ("opt_quat", "<f8", 4),
                                          ("movement", "u1")]))
        rec["gyr"] = gyr
        rec["acc"] = acc
        rec["opt_quat"] = q_opt
        rec["movement"] = movement
        fname = f"{trial}.bin"
        with open(os.path.join(args.out, fname), "wb") as fh:
            fh.write(BROAD_MAGIC)
            fh.write(struct.pack("<IId", n, 0, rate))
            fh.write(rec.tobytes())
        summary["trials"].append({"trial": trial, "file": fname, "samples": n, "scored_samples": scored,
                                  "sample_rate_hz": rate, "reference_inclination_rmse_deg": incl,
                                  "reference_heading_rmse_deg": head})
        print(f"{trial}: reference inclination RMSE {incl:.3f} deg, heading RMSE {head:.3f} deg", file=sys.stderr)
    with open(os.path.join(args.out, "broad_reference.json"), "w") as fh:
        json.dump(summary, fh, indent=2, sort_keys=True)
        fh.write("\n")
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("fixtures", help="write the golden fixtures")
    p.add_argument("--vqf-data", required=True, help="path to the VQF authors' imu_data.npz")
    p.add_argument("--out", required=True, help="output folder (golden/fixtures)")
    p.add_argument("--sim-mcap", help="a recording of our simulator (data/demo.mcap) to add as a case")
    p.add_argument("--sim-samples", type=int, default=6000, help="samples of it to keep")
    p.set_defaults(func=cmd_fixtures)
    p = sub.add_parser("broad", help="export BROAD trials and the reference's scores")
    p.add_argument("--broad-dir", required=True, help="folder with the BROAD *.hdf5 trials")
    p.add_argument("--out", required=True, help="cache folder (e.g. $PIGGYBACK_BROAD_CACHE)")
    p.set_defaults(func=cmd_broad)
    args = parser.parse_args()
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())
