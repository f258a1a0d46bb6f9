"""training/ronin_convert.py on synthetic sequences in RoNIN's exact layout (needs h5py, numpy)."""

from __future__ import annotations

import json
import math
import os
import sys

import pytest

np = pytest.importorskip("numpy")
h5py = pytest.importorskip("h5py")

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

import ronin_convert  # noqa: E402
from ronin_convert import ConvertError, qconj, qmul  # noqa: E402

GYRO_BIAS = [0.01, -0.02, 0.005]
ACCE_BIAS = [0.1, 0.0, -0.05]
ACCE_SCALE = [1.01, 0.99, 1.0]


def quat_axis_angle(axis, angle):
    axis = np.asarray(axis, dtype=np.float64)
    axis = axis / np.linalg.norm(axis)
    return np.concatenate([[math.cos(angle / 2)], math.sin(angle / 2) * axis])


def rotate(q, v):
    qv = np.concatenate([np.zeros(v.shape[:-1] + (1,)), v], axis=-1)
    return qmul(qmul(q, qv), qconj(q))[..., 1:]


def make_sequence(root, name, n=4000, start_frame=8, nan_row=None, drop_field=None):
    """A phone turning about z at 0.2 rad/s while carried along x at 0.5 m/s, 200 Hz."""
    d = os.path.join(root, name)
    os.makedirs(d)
    ts = 100.0 + np.arange(n) / 200.0
    # phone in portrait: its +y up, rear camera (-z) along the game frame's +x at t = 0
    portrait = qmul(quat_axis_angle([0, 0, 1], -math.pi / 2), quat_axis_angle([1, 0, 0], math.pi / 2))
    game_rv = np.stack([qmul(quat_axis_angle([0, 0, 1], 0.2 * (t - ts[0])), portrait) for t in ts])
    # the Tango world is the game world turned by 0.7 rad; the IMU-to-Tango calibration a tilt
    calib = quat_axis_angle([1, 0, 0], 0.1)
    tango_ori0 = qmul(qmul(quat_axis_angle([0, 0, 1], 0.7), game_rv[0]), qconj(calib))
    tango_ori = np.tile(tango_ori0, (n, 1))  # only row 0 is used by the alignment
    pos = np.stack([0.5 * (ts - ts[0]), np.zeros(n), np.full(n, 1.2)], axis=1)
    w_world = np.tile([0.0, 0.0, 0.2], (n, 1))
    gyro_true = rotate(qconj(game_rv), w_world)
    acce_true = rotate(qconj(game_rv), np.tile([0.0, 0.0, 9.81], (n, 1)))
    gyro_uncalib = gyro_true + np.array(GYRO_BIAS)
    acce = acce_true / np.array(ACCE_SCALE) + np.array(ACCE_BIAS)
    if nan_row is not None:
        acce[nan_row, 1] = np.nan
    info = {
        "imu_init_gyro_bias": GYRO_BIAS,
        "imu_acce_bias": ACCE_BIAS,
        "imu_acce_scale": ACCE_SCALE,
        "start_calibration": list(calib),
        "start_frame": start_frame,
    }
    if drop_field:
        del info[drop_field]
    with open(os.path.join(d, "info.json"), "w") as fh:
        json.dump(info, fh)
    with h5py.File(os.path.join(d, "data.hdf5"), "w") as f:
        f["synced/time"] = ts
        f["synced/gyro_uncalib"] = gyro_uncalib
        f["synced/acce"] = acce
        f["synced/game_rv"] = game_rv
        f["pose/tango_pos"] = pos
        f["pose/tango_ori"] = tango_ori
    return d, {"ts": ts, "game_rv": game_rv, "gyro": gyro_true, "acce": acce_true, "pos": pos}


def read_out(d):
    imu = np.loadtxt(os.path.join(d, "imu.csv"), delimiter=",", skiprows=1)
    tum = np.loadtxt(os.path.join(d, "truth.tum"), comments="#")
    with open(os.path.join(d, "convert.json")) as fh:
        rec = json.load(fh)
    return imu, tum, rec


def test_calibrated_aligned_and_downsampled(tmp_path):
    seq, truth = make_sequence(str(tmp_path / "in"), "a000_1")
    out = str(tmp_path / "out")
    assert ronin_convert.main([seq, "-o", out]) == 0
    imu, tum, rec = read_out(os.path.join(out, "a000_1"))
    m = (4000 - 8) // 4
    assert imu.shape == (m, 7) and tum.shape == (m, 8)
    assert rec["samples"] == m and rec["block"] == 4 and rec["rate_hz"] == 50.0
    assert abs(rec["input_rate_hz"] - 200.0) < 1e-6
    # 50 Hz, block-mean times
    assert np.allclose(np.diff(imu[:, 0]), 0.02, atol=1e-9)
    assert abs(imu[0, 0] - truth["ts"][8:12].mean()) < 1e-9
    assert np.array_equal(imu[:, 0], tum[:, 0])
    # the calibration removed the biases and the scale: block means of the true signals
    acc_true = truth["acce"][8:8 + 4 * m].reshape(m, 4, 3).mean(axis=1)
    gyr_true = truth["gyro"][8:8 + 4 * m].reshape(m, 4, 3).mean(axis=1)
    assert np.abs(imu[:, 1:4] - acc_true).max() < 1e-6
    assert np.abs(imu[:, 4:7] - gyr_true).max() < 1e-6
    assert np.allclose(np.linalg.norm(imu[:, 1:4], axis=1), 9.81, atol=1e-3)
    # positions are the Tango's
    assert np.abs(tum[:, 1] - 0.5 * (tum[:, 0] - 100.0)).max() < 1e-6
    assert np.allclose(tum[:, 3], 1.2)
    # orientation: the game rotation vector turned into the Tango world (yaw + 0.7 rad)
    q = np.concatenate([tum[:, 7:8], tum[:, 4:7]], axis=1)  # w x y z
    expect = np.stack([qmul(quat_axis_angle([0, 0, 1], 0.7 + 0.2 * (t - 100.0)), truth["game_rv"][0]) for t in tum[:, 0]])
    dots = np.abs(np.sum(q * expect, axis=1))
    assert np.all(dots > 1 - 1e-8), dots.min()
    # the specific force in the world is gravity, z up
    world = rotate(q, imu[:, 1:4])
    assert np.abs(world - np.array([0, 0, 9.81])).max() < 1e-3


def test_bad_sequences_are_refused_by_name_and_leave_nothing(tmp_path, capsys):
    root = str(tmp_path / "in")
    good, _ = make_sequence(root, "good")
    nan, _ = make_sequence(root, "nan", nan_row=123)
    nofield, _ = make_sequence(root, "nofield", drop_field="imu_acce_bias")
    out = str(tmp_path / "out")
    assert ronin_convert.main([good, nan, nofield, "-o", out]) == 1
    err = capsys.readouterr().err
    assert "synced/acce" in err and "row 123" in err and "nan" in err
    assert "info.json" in err and "imu_acce_bias" in err
    assert sorted(os.listdir(out)) == ["good"]
    with pytest.raises(ConvertError, match="not found"):
        ronin_convert.convert(str(tmp_path / "missing"), out)


def test_rate_that_does_not_divide_is_refused(tmp_path):
    seq, _ = make_sequence(str(tmp_path / "in"), "a", n=800)
    with pytest.raises(ConvertError, match="integer multiple of --rate 60"):
        ronin_convert.convert(seq, str(tmp_path / "out"), rate_hz=60.0)
