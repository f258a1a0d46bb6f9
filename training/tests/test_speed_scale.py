"""The speed-scale measurement's numpy parts on a synthetic run whose motion is known (no torch,
no onnxruntime: these run in CI)."""

from __future__ import annotations

import math
import os
import sys

import numpy as np
import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

import speed_scale  # noqa: E402
from dataset import DatasetError, write_dataset  # noqa: E402

FS, STRIDE, WINDOW = 50.0, 10, 64


def _run():
    """A stream [6, T] and its true velocity [2, T]: rests, straight drives at 0.5 m/s² to
    0.3 m/s and back, in-place turns between them (the velocity zero while turning)."""
    v, gz = [], []

    def hold(seconds, vel, rate=0.0):
        for _ in range(int(seconds * FS)):
            v.append(vel)
            gz.append(rate)

    def ramp(direction, v0, v1):
        d = np.array([math.cos(direction), math.sin(direction)])
        n = int(round(abs(v1 - v0) / 0.5 * FS))
        for i in range(n):
            v.append(d * (v0 + (v1 - v0) * i / n))
            gz.append(0.0)

    hold(3.0, np.zeros(2))
    for k, direction in enumerate((0.0, math.pi / 2, math.pi, 0.3)):
        d = np.array([math.cos(direction), math.sin(direction)])
        ramp(direction, 0.0, 0.3)
        hold(3.0, 0.3 * d)
        ramp(direction, 0.3, 0.0)
        hold(4.0 if k % 2 else 0.5, np.zeros(2))  # a rest on every other stop
        hold(1.5, np.zeros(2), rate=1.0)  # an in-place turn
    hold(5.0, np.zeros(2))
    vel = np.array(v).T
    s = np.zeros((6, vel.shape[1]))
    s[0:2, :-1] = np.diff(vel, axis=1) * FS  # v[i] = Σ_{l<i} a[l] / fs, as the integration reads it
    s[2] = 9.81
    s[5] = gz
    # sensor noise, and the floor's vibration while driving (what tells driving from rest)
    rng = np.random.default_rng(3)
    moving = np.linalg.norm(vel, axis=0) > 0
    s[0:3] += rng.normal(0.0, 0.003, (3, s.shape[1])) + rng.normal(0.0, 0.1, (3, s.shape[1])) * moving
    s[3:6] += rng.normal(0.0, 1e-4, (3, s.shape[1]))
    return s, vel


def _windows(s, vel):
    n = (s.shape[1] - WINDOW) // STRIDE + 1
    x = np.stack([s[:, j * STRIDE: j * STRIDE + WINDOW] for j in range(n)]).astype(np.float32)
    y = np.stack([vel[:, j * STRIDE: j * STRIDE + WINDOW].mean(axis=1) for j in range(n)])
    return x, y


def test_the_stream_and_its_stride_are_read_back_from_the_windows():
    s, vel = _run()
    x, _ = _windows(s, vel)
    stride, breaks = speed_scale.stride_of(x)
    assert stride == STRIDE and len(breaks) == 0
    back = speed_scale.stream(x, STRIDE)
    np.testing.assert_array_equal(back, s[:, : back.shape[1]].astype(np.float32))
    # windows dropped across a gap: a new stretch from there
    holed = np.delete(x, [40, 41, 42], axis=0)
    stride, breaks = speed_scale.stride_of(holed)
    assert stride == STRIDE and breaks.tolist() == [40]
    assert speed_scale.stretches(len(holed), breaks) == [(0, 40), (40, len(holed))]
    with pytest.raises(DatasetError, match="not cut from one stream"):
        speed_scale.stride_of(x[::2, :, ::-1].copy())


def test_a_gap_splits_the_run_and_no_pair_spans_it():
    s, vel = _run()
    x, y = _windows(s, vel)
    keep = np.r_[0:60, 75:len(x)]
    whole = speed_scale.measure_run(x, y, 0.7 * y, FS, 0.8, math.radians(2.0), 0.1)
    holed = speed_scale.measure_run(x[keep], y[keep], 0.7 * y[keep], FS, 0.8, math.radians(2.0), 0.1)
    assert holed["stretches"] == 2 and 0 < holed["pairs"] <= whole["pairs"]
    assert abs(holed["median"]["estimate"] - 0.7 * holed["median"]["perfect_estimate"]) < 1e-9
    assert 0.95 < holed["median"]["perfect_estimate"] < 1.0


def test_a_network_off_by_a_factor_is_measured_and_the_truth_is_one():
    s, vel = _run()
    x, y = _windows(s, vel)
    row = speed_scale.measure_run(x, y, 0.7 * y, FS, 0.8, math.radians(2.0), 0.1)
    assert row["pairs"] > 10 and row["all_pairs"] > 10 * row["pairs"]
    assert abs(row["scale"] - 0.7) < 1e-9
    # the vibration integrates to about 0.01 m/s a pair, and pairs chosen by the accelerometer's
    # change favour those it overstates: the perfect network's estimate is a little under 1
    median = row["median"]
    assert 0.95 < median["perfect_estimate"] < 1.0
    assert abs(median["estimate"] - 0.7 * median["perfect_estimate"]) < 1e-9
    assert median["rmse_corrected_mps"] < 0.2 * row["rmse_mps"]
    # every pair, no selection: nearer 1
    deming = row["deming"]
    assert abs(deming["perfect_estimate"] - 1.0) < abs(median["perfect_estimate"] - 1.0)
    assert abs(deming["estimate"] - 0.7) < 0.02


def test_deming_takes_the_noise_of_both_sides():
    rng = np.random.default_rng(5)
    true = np.concatenate([np.zeros(4000), rng.normal(0.0, 0.3, 400)])  # most pairs: no change
    acc = true + rng.normal(0.0, 0.03, true.size)
    net = 0.6 * true + rng.normal(0.0, 0.05, true.size)
    v = np.stack([net, np.zeros_like(net)], axis=1)
    a = np.stack([acc, np.zeros_like(acc)], axis=1)
    # pairs (2i, 2i+1) whose changes are those above
    va, aa = np.zeros((2 * true.size, 2)), np.zeros((2 * true.size, 2))
    va[1::2], aa[1::2] = v, a
    j1, j2 = np.arange(0, 2 * true.size, 2), np.arange(1, 2 * true.size, 2)
    assert abs(speed_scale.deming_estimate(va, aa, j1, j2) - 0.6) < 0.03
    # least squares on the accelerometer's change would be pulled towards 0
    assert np.sum(net * acc) / np.sum(acc * acc) < 0.6 * 0.97


def test_the_rests_are_the_still_periods_of_at_least_1_5_s():
    s, vel = _run()
    # the start, the two 4-s stops and the end; not the 0.5-s stops, nor the cruises (no
    # acceleration, but the floor's vibration)
    found = speed_scale.rests(s, FS)
    assert len(found) == 4, found
    assert all(not np.linalg.norm(vel[:, a + 5: b - 5], axis=0).any() for a, b in found)


def test_pairs_across_a_turn_do_not_count():
    s, vel = _run()
    x, y = _windows(s, vel)
    still = np.abs(x[:, 5, :]).max(axis=1) < math.radians(2.0)
    acc_v = speed_scale.window_velocities(speed_scale.stream(x, STRIDE), len(x), STRIDE, WINDOW, FS)
    j1, j2 = speed_scale.changed(acc_v, *speed_scale.all_pairs(still, np.zeros(len(x), int), 10), 0.1)
    assert len(j1) and still[j1].all() and still[j2].all() and (j2 > j1).all() and (j2 - j1 <= 10).all()


def test_a_split_that_is_not_there_is_named(tmp_path, capsys):
    s, vel = _run()
    x, y = _windows(s, vel)
    root = write_dataset(str(tmp_path / "w"), [{"name": "r0", "split": "val", "inputs": x,
                                                 "targets": y, "yaw": np.zeros(len(x))}])
    assert speed_scale.main(["--data", root, "--model", "m.onnx"]) == 2
    assert "no run of split 'test'" in capsys.readouterr().err


def test_the_velocity_files_are_as_is_and_divided_by_each_estimate(tmp_path):
    rng = np.random.default_rng(7)
    answers = rng.normal(0.0, 0.2, (3, 5, 2))
    t = 1_000_000_000 + 100_000_000 * np.arange(5, dtype=np.uint64)
    row = {"median": {"estimate": 0.5}, "deming": {"estimate": float("nan")}}
    speed_scale.write_corrected(str(tmp_path), "r0", t, answers, row)

    def read(sub):
        lines = open(tmp_path / sub / "r0.velocities.csv").read().splitlines()
        assert lines[0] == "t_ns,vx,vy,cov_xx,cov_xy,cov_yy" and len(lines) == 6
        return np.array([[float(v) for v in line.split(",")] for line in lines[1:]])

    as_is, halved, unchanged = read("as-is"), read("median"), read("deming")
    assert as_is[:, 0].astype(np.uint64).tolist() == t.tolist()
    np.testing.assert_allclose(as_is[:, 1:3], answers.mean(axis=0), rtol=1e-8)
    np.testing.assert_allclose(as_is[:, 3], np.var(answers[..., 0], axis=0, ddof=1), rtol=1e-8)
    np.testing.assert_allclose(halved[:, 1:3], 2 * as_is[:, 1:3], rtol=1e-8)
    np.testing.assert_allclose(halved[:, 3:], 4 * as_is[:, 3:], rtol=1e-8)
    # no estimate: the velocities as they are
    np.testing.assert_array_equal(unchanged, as_is)
