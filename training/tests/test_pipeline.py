"""Tests of the training side on a tiny synthetic data set in the exporter's exact format.

Run with the training venv:  .venv-train/bin/python -m pytest training/tests -q
Everything that needs torch skips cleanly where torch is not installed (CI); the manifest
checks need only numpy.
"""

from __future__ import annotations

import json
import math
import os
import sys

import pytest

np = pytest.importorskip("numpy")

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

import dataset  # noqa: E402
from dataset import DatasetError, load_manifest, load_run, load_split, to_frame  # noqa: E402
from synth import make_synthetic, synth_target, synth_windows  # noqa: E402

TINY = ["--width", "0.125", "--threads", "1", "--device", "cpu", "--quiet"]


def _torch():
    return pytest.importorskip("torch")


@pytest.fixture(scope="module")
def data_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("windows")
    return make_synthetic(str(root), train_runs=3, val_runs=1, test_runs=1, windows=96, seed=1)


def _copy_dataset(src, dst):
    import shutil

    shutil.copytree(src, dst)
    return str(dst)


def _edit_manifest(root, fn):
    p = os.path.join(root, "manifest.json")
    with open(p) as f:
        m = json.load(f)
    fn(m)
    with open(p, "w") as f:
        json.dump(m, f)


# --- manifest and frames (numpy only) ---------------------------------------------------------

def test_manifest_loads_and_summarises(data_dir):
    m = load_manifest(data_dir)
    assert m.window == 64 and m.sample_rate_hz == 50
    s = m.summary()
    assert (s["train"]["runs"], s["val"]["runs"], s["test"]["runs"]) == (3, 1, 1)
    assert s["train"]["windows"] == 3 * 96
    assert m.warnings == []
    x, y, yaw = load_run(m, m.runs[0])
    assert x.shape == (96, 6, 64) and y.shape == (96, 2) and yaw.shape == (96,)
    assert x.dtype == np.float32
    np.testing.assert_allclose(y, synth_target(x), rtol=0, atol=1e-6)


def _with_times(src, dst):
    """A copy of a data set whose runs carry their window times (t_end_ns), 0.1 s apart."""
    root = _copy_dataset(src, dst)

    def add(m):
        for r in m["runs"]:
            t = 1_000_000_000 + 100_000_000 * np.arange(r["windows"], dtype="<u8")
            t.tofile(os.path.join(root, f"{r['name']}.t_end_ns.u64"))
            r["t_end_ns"] = f"{r['name']}.t_end_ns.u64"

    _edit_manifest(root, add)
    return root


def test_window_times_are_read_and_checked(data_dir, tmp_path):
    with pytest.raises(DatasetError, match="no 't_end_ns'.*re-export"):
        dataset.load_times(load_manifest(data_dir), load_manifest(data_dir).runs[0])
    root = _with_times(data_dir, tmp_path / "timed")
    m = load_manifest(root)
    assert m.warnings == []
    t = dataset.load_times(m, m.runs[0])
    assert t.dtype == np.dtype("<u8") and t.shape == (96,) and t[1] - t[0] == 100_000_000
    with open(os.path.join(root, m.runs[0].t_end_ns), "ab") as f:
        f.write(b"\0" * 8)
    with pytest.raises(DatasetError, match="expected 768 \\(96 windows x 1 u64\\)"):
        load_manifest(root)


def test_files_are_little_endian_c_order(data_dir):
    m = load_manifest(data_dir)
    r = m.runs[0]
    raw = open(os.path.join(data_dir, r.inputs), "rb").read()
    x, _, _ = load_run(m, r)
    # element [0, 1, 2] sits at flat offset (0*6 + 1)*64 + 2 in C order
    off = ((0 * 6 + 1) * 64 + 2) * 4
    assert np.frombuffer(raw[off:off + 4], dtype="<f4")[0] == x[0, 1, 2]


@pytest.mark.parametrize("edit, needle", [
    (lambda m: m.update(format="other"), "field 'format'"),
    (lambda m: m.update(version=2), "field 'version'"),
    (lambda m: m.pop("window"), "'window'"),
    (lambda m: m.update(channels=["gyr_x", "gyr_y", "gyr_z", "acc_x", "acc_y", "acc_z"]), "channels"),
    (lambda m: m.update(frame="heading"), "field 'frame'"),
    (lambda m: m.update(sample_rate_hz=-1), "sample_rate_hz"),
    (lambda m: m.update(runs=[]), "field 'runs'"),
    (lambda m: m["runs"][0].update(split="training"), ".split"),
    (lambda m: m["runs"][0].update(windows=95), "expected 145920 (95 windows x 384 float32); the file holds 96 windows"),
    (lambda m: m["runs"][0].update(windows=True), ".windows"),
    (lambda m: m["runs"][1].update(name=m["runs"][0]["name"]), "duplicate run name"),
    (lambda m: m["runs"][0].update(inputs="/abs/x.inputs.f32"), "absolute path"),
    (lambda m: m["runs"][0].update(inputs="../x.inputs.f32"), "leaves the data set folder"),
    (lambda m: m["runs"][0].update(inputs="nope.inputs.f32"), "does not exist"),
    (lambda m: m["runs"][0].update(targets=m["runs"][0]["inputs"]), "does not end in"),
    (lambda m: m["runs"][0].pop("yaw"), "missing field(s) yaw"),
])
def test_manifest_errors_name_file_field_and_fix(data_dir, tmp_path, edit, needle):
    root = _copy_dataset(data_dir, tmp_path / "d")
    _edit_manifest(root, edit)
    with pytest.raises(DatasetError) as e:
        load_manifest(root)
    msg = str(e.value)
    assert needle in msg
    assert "manifest.json" in msg and "Fix:" in msg


def test_missing_dir_and_bad_json(tmp_path):
    with pytest.raises(DatasetError, match="not a directory"):
        load_manifest(str(tmp_path / "nope"))
    with pytest.raises(DatasetError, match="manifest.json: missing"):
        load_manifest(str(tmp_path))
    (tmp_path / "manifest.json").write_text("{not json")
    with pytest.raises(DatasetError, match="not valid JSON"):
        load_manifest(str(tmp_path))


def test_unknown_fields_warn_not_fail(data_dir, tmp_path):
    root = _copy_dataset(data_dir, tmp_path / "d")
    _edit_manifest(root, lambda m: (m.update(stride=5), m["runs"][0].update(extra=1)))
    m = load_manifest(root)
    assert any("'stride'" in w for w in m.warnings)
    assert any("'extra'" in w for w in m.warnings)


def test_nan_window_is_refused(data_dir, tmp_path):
    root = _copy_dataset(data_dir, tmp_path / "d")
    m = load_manifest(root)
    p = os.path.join(root, m.runs[0].inputs)
    x = np.fromfile(p, dtype="<f4")
    x[6 * 64 * 7 + 3] = np.nan  # window 7
    x.tofile(p)
    with pytest.raises(DatasetError, match="first: window 7"):
        load_run(m, m.runs[0])


def test_dataset_cli(data_dir, tmp_path):
    import subprocess

    script = os.path.join(os.path.dirname(HERE), "dataset.py")
    ok = subprocess.run([sys.executable, script, data_dir, "--read"], capture_output=True, text=True)
    assert ok.returncode == 0, ok.stderr
    assert json.loads(ok.stdout)["splits"]["val"]["runs"] == 1
    bad = subprocess.run([sys.executable, script, str(tmp_path)], capture_output=True, text=True)
    assert bad.returncode == 2 and bad.stderr.startswith("error: ") and "Fix:" in bad.stderr


def test_heading_frame_rotates_by_minus_yaw():
    rng = np.random.default_rng(3)
    x, y, yaw = synth_windows(50, 64, rng)
    xh, yh = to_frame(x, y, yaw, "heading")
    # the rule is rotation-equivariant, so it still holds in the heading frame
    np.testing.assert_allclose(yh, synth_target(xh), atol=2e-6)
    # a velocity along the forward axis (angle = yaw) becomes (speed, 0)
    fwd = np.stack([np.cos(yaw), np.sin(yaw)], axis=1).astype(np.float32) * 0.7
    _, fh = to_frame(x, fwd, yaw, "heading")
    np.testing.assert_allclose(fh, np.tile([0.7, 0.0], (50, 1)), atol=1e-6)
    # z channels are untouched
    np.testing.assert_array_equal(xh[:, [2, 5]], x[:, [2, 5]])
    # hacf is the identity
    xa, ya = to_frame(x, y, yaw, "hacf")
    assert xa is x and ya is y


def test_load_split_heading(data_dir):
    m = load_manifest(data_dir)
    x, y = load_split(m, "val", "heading")
    assert x.shape == (96, 6, 64) and y.shape == (96, 2)
    np.testing.assert_allclose(y, synth_target(x), atol=2e-6)


# --- model ----------------------------------------------------------------------------------

def test_full_width_model_shape_and_parameters():
    torch = _torch()
    from model import ResNet1D, parameter_count

    m = ResNet1D(window=64, width=1.0).eval()
    assert parameter_count(m) == 4_307_202
    assert m.feature_len == 2
    with torch.no_grad():
        for b in (1, 5):
            assert m(torch.zeros(b, 6, 64)).shape == (b, 2)
    assert [s[0].conv1.out_channels for s in m.stages] == [64, 128, 256, 512]
    assert m.stem[0].kernel_size == (7,) and m.stem[0].stride == (2,)
    assert isinstance(m.stem[3], torch.nn.MaxPool1d)


def test_rotate_batch_matches_numpy():
    torch = _torch()
    from train import rotate_batch

    rng = np.random.default_rng(4)
    x, y, _ = synth_windows(8, 64, rng)
    th = rng.uniform(-math.pi, math.pi, 8)
    xr, yr = dataset.rotate_xy(x, y, th)
    xt, yt = rotate_batch(torch.from_numpy(x), torch.from_numpy(y), torch.from_numpy(th).float())
    np.testing.assert_allclose(xt.numpy(), xr, atol=1e-5)
    np.testing.assert_allclose(yt.numpy(), yr, atol=1e-6)
    # augmentation keeps the synthetic rule true (so rotated targets stay consistent)
    np.testing.assert_allclose(yt.numpy(), synth_target(xt.numpy()), atol=1e-5)


# --- training, export, check ----------------------------------------------------------------

def test_train_learns_exports_and_agrees(data_dir, tmp_path):
    torch = _torch()
    import onnx

    import train
    from check_onnx import compare
    from common import load_checkpoint

    out = str(tmp_path / "run")
    rc = train.main(["--data", data_dir, "--out", out, "--epochs", "4", "--lr", "1e-3",
                     "--batch-size", "16", *TINY])
    assert rc == 0
    log = json.load(open(os.path.join(out, "log.json")))
    eps = log["epochs"]
    assert len(eps) == 4 and log["finished"] == "max epochs"
    assert eps[-1]["train_loss"] < eps[0]["train_loss"]
    # the zero predictor scores mean(y^2); the trained model must do much better
    _, yva = load_split(load_manifest(data_dir), "val")
    zero_mse = float(np.mean(yva ** 2))
    assert log["best"]["val_loss"] < 0.5 * zero_mse
    assert "test_rmse" in log["best"]
    for f in ("last.pt", "best.pt", "model.onnx", "MODEL_CARD.md"):
        assert os.path.isfile(os.path.join(out, f)), f

    ck = load_checkpoint(os.path.join(out, "best.pt"))
    worst, cases = compare(os.path.join(out, "model.onnx"), ck, batches=(1, 7, 33))
    assert worst <= 1e-5
    assert [c["output"].shape for c in cases] == [(1, 2), (7, 2), (33, 2)]

    proto = onnx.load(os.path.join(out, "model.onnx"))
    assert proto.opset_import[0].version == 17
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["piggyback.frame"] == "hacf" and meta["piggyback.window"] == "64"
    dim0 = proto.graph.input[0].type.tensor_type.shape.dim[0]
    assert dim0.dim_param == "batch"

    card = open(os.path.join(out, "MODEL_CARD.md")).read()
    assert "python training/train.py" in card and "--epochs 4" in card
    assert f"{log['model']['parameters']:,} parameters" in card
    assert "| train | 3 | 288 |" in card
    assert not any(os.path.isabs(tok) for tok in log["reproduce"].split())
    assert not os.path.isabs(log["config"]["data"]) and not os.path.isabs(log["config"]["out"])


def test_resume_matches_uninterrupted_run(data_dir, tmp_path):
    torch = _torch()
    import train
    from common import load_checkpoint

    common = ["--data", data_dir, "--lr", "1e-3", "--batch-size", "16", "--steps-per-epoch", "4",
              "--no-export", *TINY]
    a, b = str(tmp_path / "a"), str(tmp_path / "b")
    assert train.main([*common, "--out", a, "--epochs", "3"]) == 0
    assert train.main([*common, "--out", b, "--epochs", "1"]) == 0
    assert train.main([*common, "--out", b, "--epochs", "3", "--resume"]) == 0
    ka = load_checkpoint(os.path.join(a, "last.pt"))
    kb = load_checkpoint(os.path.join(b, "last.pt"))
    assert ka["epoch"] == kb["epoch"] == 3
    for k in ka["model"]:
        assert torch.equal(ka["model"][k], kb["model"][k]), k
    la = [e["val_loss"] for e in ka["history"]]
    lb = [e["val_loss"] for e in kb["history"]]
    assert la == lb


def test_resume_refusals(data_dir, tmp_path, capsys):
    _torch()
    import train

    out = str(tmp_path / "r")
    base = ["--data", data_dir, "--out", out, "--steps-per-epoch", "2", "--epochs", "1",
            "--no-export", *TINY]
    assert train.main([*base, "--resume"]) == 2
    assert "nothing to resume" in capsys.readouterr().err
    assert train.main(base) == 0
    assert train.main(base) == 2
    assert "already holds a training run" in capsys.readouterr().err
    assert train.main([*base, "--resume", "--lr", "0.5"]) == 2
    err = capsys.readouterr().err
    assert "settings changed" in err and "lr" in err


def test_early_stopping(data_dir, tmp_path, monkeypatch):
    _torch()
    import train

    # scripted validation losses: best at epoch 2, then two epochs without improvement
    losses = iter([1.0, 0.5, 0.6, 0.7, 0.1, 0.1])
    monkeypatch.setattr(train, "evaluate", lambda *a, **k: next(losses))
    out = str(tmp_path / "es")
    assert train.main(["--data", data_dir, "--out", out, "--patience", "2", "--epochs", "50",
                       "--steps-per-epoch", "1", "--no-export", *TINY]) == 0
    log = json.load(open(os.path.join(out, "log.json")))
    assert log["finished"] == "early stopping"
    assert len(log["epochs"]) == 4 and log["best"]["epoch"] == 2
    assert log["best"]["val_loss"] == 0.5


def test_time_budget_then_resume(data_dir, tmp_path):
    _torch()
    import train

    out = str(tmp_path / "tb")
    base = ["--data", data_dir, "--out", out, "--steps-per-epoch", "2", "--epochs", "2",
            "--no-export", *TINY]
    assert train.main([*base, "--max-minutes", "0"]) == 0
    assert not os.path.exists(os.path.join(out, "last.pt"))  # the cut epoch is discarded
    assert train.main(base) == 0
    log = json.load(open(os.path.join(out, "log.json")))
    assert log["finished"] == "max epochs" and len(log["epochs"]) == 2


def test_epoch_cut_by_budget_is_discarded(data_dir, tmp_path, monkeypatch, capsys):
    _torch()
    import types

    import train

    clock = {"t": 0.0}

    def tick():  # a fake clock: every reading is one second later
        clock["t"] += 1.0
        return clock["t"]

    monkeypatch.setattr(train, "time", types.SimpleNamespace(monotonic=tick))
    out = str(tmp_path / "cut")
    base = ["--data", data_dir, "--out", out, "--epochs", "1", "--no-export", *TINY[:-1]]
    # 20 s budget, 100 steps of one "second" each: the first epoch is cut part-way
    assert train.main([*base, "--batch-size", "2", "--steps-per-epoch", "100",
                       "--max-minutes", "0.34"]) == 0
    assert "that epoch is discarded" in capsys.readouterr().out
    assert not os.path.exists(os.path.join(out, "last.pt"))


def test_heading_frame_training_and_card(data_dir, tmp_path):
    _torch()
    import onnx

    import train

    out = str(tmp_path / "h")
    assert train.main(["--data", data_dir, "--out", out, "--frame", "heading", "--epochs", "1",
                       "--steps-per-epoch", "3", *TINY]) == 0
    log = json.load(open(os.path.join(out, "log.json")))
    assert log["config"]["augment"] is False
    meta = {p.key: p.value for p in onnx.load(os.path.join(out, "model.onnx")).metadata_props}
    assert meta["piggyback.frame"] == "heading"
    assert "K = 1 only" in open(os.path.join(out, "MODEL_CARD.md")).read()


def test_no_validation_runs_is_a_clear_error(data_dir, tmp_path, capsys):
    _torch()
    import train

    root = _copy_dataset(data_dir, tmp_path / "d")
    _edit_manifest(root, lambda m: [r.update(split="train") for r in m["runs"] if r["split"] == "val"])
    assert train.main(["--data", root, "--out", str(tmp_path / "o"), *TINY]) == 2
    err = capsys.readouterr().err
    assert "no validation windows" in err and "Fix:" in err


def test_check_onnx_dump_writes_npy_pairs(data_dir, tmp_path, monkeypatch, capsys):
    _torch()
    import onnxruntime as ort

    import check_onnx
    import train

    out = str(tmp_path / "d")
    assert train.main(["--data", data_dir, "--out", out, "--epochs", "1", "--steps-per-epoch", "2",
                       *TINY]) == 0
    dump = str(tmp_path / "cases")
    onnx_path = os.path.join(out, "model.onnx")
    monkeypatch.setattr(sys, "argv", ["check_onnx.py", onnx_path, "--checkpoint",
                                      os.path.join(out, "best.pt"), "--dump", dump])
    check_onnx.main()
    text = capsys.readouterr().out
    assert "max abs diff onnxruntime vs torch" in text and "OK" in text
    idx = json.load(open(os.path.join(dump, "cases.json")))
    assert [c["batch"] for c in idx["cases"]] == [1, 3, 5, 32]
    sess = ort.InferenceSession(onnx_path, providers=["CPUExecutionProvider"])
    for c in idx["cases"]:
        xin = np.load(os.path.join(dump, c["input"]))
        want = np.load(os.path.join(dump, c["output"]))
        assert xin.dtype == np.float32 and xin.shape == (c["batch"], 6, 64)
        assert want.shape == (c["batch"], 2)
        got = sess.run(None, {"input": xin})[0]
        assert np.max(np.abs(got - want)) <= 1e-5


# --- RIO: GroupNorm, the rotation-equivariance loss, models chosen by trajectories ----------

def test_equivariance_loss_is_zero_only_for_an_equivariant_model():
    torch = _torch()
    from torch import nn

    from train import equivariance_loss

    class MeanAcc(nn.Module):
        """The window's mean horizontal acceleration: rotation-equivariant by construction."""

        def forward(self, x):
            return x[:, 0:2].mean(dim=2)

    class Fixed(nn.Module):
        """A constant velocity: not equivariant (turning the input does not turn it)."""

        def forward(self, x):
            return torch.tensor([[0.3, 0.0]]).expand(x.shape[0], 2)

    g = torch.Generator().manual_seed(3)
    x = torch.randn(16, 6, 64, generator=g)
    theta = (torch.rand(16, generator=g) * 2 - 1) * math.pi
    for model, zero in ((MeanAcc(), True), (Fixed(), False)):
        loss = float(equivariance_loss(model, x, model(x), theta))
        if zero:
            assert loss < 1e-12, loss
        else:
            # |f - R f|^2 / 2 per component, averaged: 0.09 (1 - cos theta) on average
            expect = float(torch.mean(0.09 * (1 - torch.cos(theta))))
            assert abs(loss - expect) < 1e-6, (loss, expect)


def test_rio_training_group_norm_exports_agrees_and_says_so(data_dir, tmp_path):
    torch = _torch()
    import onnx

    import train
    from check_onnx import compare
    from common import load_checkpoint, model_from_checkpoint

    out = str(tmp_path / "rio")
    rc = train.main(["--data", data_dir, "--out", out, "--epochs", "3", "--lr", "1e-3",
                     "--batch-size", "16", "--norm", "group", "--equivariance-weight", "1",
                     *TINY])
    assert rc == 0
    ck = load_checkpoint(os.path.join(out, "best.pt"))
    assert ck["model_config"]["norm"] == "group" and ck["identity"]["equivariance_weight"] == 1
    model = model_from_checkpoint(ck)
    assert any(isinstance(m, torch.nn.GroupNorm) for m in model.modules())
    assert not any(isinstance(m, torch.nn.BatchNorm1d) for m in model.modules())
    # GroupNorm: a window's answer does not depend on the batch it came in
    x = torch.randn(5, 6, 64, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        torch.testing.assert_close(model(x[2:3]), model(x)[2:3], rtol=1e-5, atol=1e-6)
    worst, _ = compare(os.path.join(out, "model.onnx"), ck, batches=(1, 7))
    assert worst <= 1e-5
    meta = {p.key: p.value for p in onnx.load(os.path.join(out, "model.onnx")).metadata_props}
    assert meta["piggyback.norm"] == "group"
    card = open(os.path.join(out, "MODEL_CARD.md")).read()
    assert "GroupNorm" in card and "rotation-equivariance loss" in card
    assert "--norm group --equivariance-weight 1" in card
    # the loss is part of the run's identity: resuming without it is refused
    assert train.main(["--data", data_dir, "--out", out, "--epochs", "4", "--lr", "1e-3",
                       "--batch-size", "16", "--norm", "group", "--resume", *TINY]) == 2


def test_rio_loss_needs_the_hacf_frame(data_dir, tmp_path, capsys):
    _torch()
    import train

    with pytest.raises(SystemExit):
        train.parse_args(["--data", data_dir, "--out", str(tmp_path / "x"), "--frame", "heading",
                          "--equivariance-weight", "1"])
    assert "needs --frame hacf" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        train.parse_args(["--data", data_dir, "--out", str(tmp_path / "x"),
                          "--select-by", "trajectory"])
    assert "--val-runs" in capsys.readouterr().err


def test_select_by_trajectory_exports_the_best_integrated_candidate(data_dir, tmp_path,
                                                                    monkeypatch):
    _torch()
    import onnx

    import train

    # scripted: the validation loss falls every epoch, the trajectory is best at epoch 2
    losses = iter([1.0, 0.8, 0.6, 0.5, 9.9])
    rtes = iter([0.9, 0.4, 0.7, 0.8])
    calls = []

    def fake_score(piggyback, model, kind, runs, row=None, config=None, timeout_s=None):
        assert os.path.isfile(model) and model.endswith("candidate.onnx")
        calls.append((piggyback, kind, tuple(runs), config))
        r = next(rtes)
        return {"row": "RAE (K=5)", "grid_m": 1.0, "rte_m": r, "rte_metric_m": r + 0.1,
                "coverage": 1.0, "runs": len(runs), "per_run_rte_m": {}}

    monkeypatch.setattr(train, "evaluate", lambda *a, **k: next(losses))
    monkeypatch.setattr(train, "score", fake_score)
    out = str(tmp_path / "sel")
    runs = [str(tmp_path / "val-000.mcap"), str(tmp_path / "val-001.mcap")]
    pb = str(tmp_path / "pb")
    # a binary or a run that is not there is refused before any training
    args = ["--data", data_dir, "--epochs", "4", "--steps-per-epoch", "1", "--val-runs", *runs,
            "--piggyback", pb, *TINY]
    assert train.main(["--out", str(tmp_path / "none"), *args]) == 2
    assert not calls
    for f in (*runs, pb):
        open(f, "w").close()
    assert train.main(["--data", data_dir, "--out", out, "--epochs", "4", "--steps-per-epoch",
                       "1", "--val-runs", *runs, "--select-by", "trajectory",
                       "--piggyback", pb, *TINY]) == 0
    assert calls == [(pb, "hacf", tuple(runs), None)] * 4
    log = json.load(open(os.path.join(out, "log.json")))
    assert log["best"]["epoch"] == 4 and log["best_trajectory"]["epoch"] == 2
    assert log["best_trajectory"]["val_rte_m"] == 0.4
    assert [e["val_rte_m"] for e in log["epochs"]] == [0.9, 0.4, 0.7, 0.8]
    meta = {p.key: p.value for p in onnx.load(os.path.join(out, "model.onnx")).metadata_props}
    assert meta["piggyback.epoch"] == "2"
    card = open(os.path.join(out, "MODEL_CARD.md")).read()
    assert "| best trajectory | 2 | RAE (K=5) | 2 | 0.4000 |" in card, card
    assert "| best validation loss | 4 | RAE (K=5) | 2 | 0.8000 |" in card, card
    assert "exported: the best by trajectory" in card
    assert "--select-by trajectory" in log["reproduce"]
    assert not any(os.path.isabs(tok) for tok in log["reproduce"].split())
    # scored every 3rd epoch (and the last): the best validation loss's epoch is scored at the
    # end, so the card gives both
    losses = iter([1.0, 0.5, 0.6, 0.7, 9.9])
    rtes = iter([0.9, 0.8, 0.6])
    calls.clear()
    out2 = str(tmp_path / "sel2")
    assert train.main(["--data", data_dir, "--out", out2, "--epochs", "4", "--steps-per-epoch",
                       "1", "--val-runs", *runs, "--score-every", "3", "--piggyback", pb,
                       *TINY]) == 0
    assert len(calls) == 3  # epochs 3 and 4, then the best loss's epoch 2
    log = json.load(open(os.path.join(out2, "log.json")))
    assert log["best"]["epoch"] == 2 and log["best"]["val_rte_m"] == 0.6
    # and, scored better than every candidate, it is the best trajectory too
    assert log["best_trajectory"]["epoch"] == 2 and log["selected_by"] == "val-loss"
    meta = {p.key: p.value for p in onnx.load(os.path.join(out2, "model.onnx")).metadata_props}
    assert meta["piggyback.epoch"] == "2"
    card = open(os.path.join(out2, "MODEL_CARD.md")).read()
    assert "| best validation loss | 2 | RAE (K=5) | 2 | 0.6000 |" in card, card


def test_ttt_adapts_an_unfamiliar_batch_and_resets_on_a_familiar_one():
    torch = _torch()
    from model import ResNet1D
    from rio_ttt import AdaptiveTTT, ensemble, spread

    torch.manual_seed(0)
    model = ResNet1D(width=0.125, norm="group", dropout=0.0)
    x = torch.randn(8, 6, 64, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        before = float(spread(ensemble(model.eval(), x, 4)).mean())
    assert before > 0  # a network with random weights is not equivariant
    ttt = AdaptiveTTT(model, k=4, threshold=0.0, steps=5, lr=1e-3)
    _, adapted = ttt.predict(x)
    assert adapted and ttt.adapted
    with torch.no_grad():
        after = float(spread(ensemble(model, x, 4)).mean())
    assert after < before, (before, after)
    changed = any(not torch.equal(v, ttt.trained[k]) for k, v in model.state_dict().items())
    assert changed
    # familiar (the threshold above any spread): the trained weights come back
    ttt.threshold = math.inf
    _, adapted = ttt.predict(x)
    assert not adapted and not ttt.adapted
    for k, v in model.state_dict().items():
        assert torch.equal(v, ttt.trained[k]), k


def test_ttt_cli_measures_held_out_runs(data_dir, tmp_path, capsys):
    _torch()
    import rio_ttt
    import train

    out = str(tmp_path / "rio")
    assert train.main(["--data", data_dir, "--out", out, "--epochs", "2", "--lr", "1e-3",
                       "--batch-size", "16", "--norm", "group", "--equivariance-weight", "1",
                       "--no-export", *TINY]) == 0
    res_path = str(tmp_path / "ttt.json")
    assert rio_ttt.main(["--checkpoint", os.path.join(out, "best.pt"), "--data", data_dir,
                         "--k", "3", "--batch", "16", "--json", res_path]) == 0
    res = json.load(open(res_path))
    assert len(res["runs"]) == 1 and res["runs"][0]["windows"] == 96
    r = res["runs"][0]
    assert r["rmse_plain"] > 0 and r["rmse_ttt"] > 0 and 0 <= r["adapted_share"] <= 1
    assert "velocity RMSE" in capsys.readouterr().out
    # a heading-frame model is refused by name
    head = str(tmp_path / "head")
    assert train.main(["--data", data_dir, "--out", head, "--epochs", "1", "--frame", "heading",
                       "--no-export", *TINY]) == 0
    assert rio_ttt.main(["--checkpoint", os.path.join(head, "best.pt"), "--data", data_dir]) == 2
    assert "RIO needs a HACF model" in capsys.readouterr().err
    # velocity files for `piggyback eval --velocities`: they need the windows' times
    vel = str(tmp_path / "vel")
    ck = ["--checkpoint", os.path.join(out, "best.pt"), "--k", "3", "--batch", "16", "--velocities", vel]
    assert rio_ttt.main([*ck, "--data", data_dir]) == 2
    assert "no 't_end_ns'" in capsys.readouterr().err
    timed = _with_times(data_dir, tmp_path / "timed")
    assert rio_ttt.main([*ck, "--data", timed]) == 0
    m = load_manifest(timed)
    test = m.runs_in("test")[0]
    times = dataset.load_times(m, test)
    for sub in ("plain", "ttt"):
        lines = open(os.path.join(vel, sub, f"{test.name}.velocities.csv")).read().splitlines()
        assert lines[0] == "t_ns,vx,vy,cov_xx,cov_xy,cov_yy" and len(lines) == 1 + 96
        rows = [line.split(",") for line in lines[1:]]
        assert [int(r[0]) for r in rows] == times.tolist()
        c = np.array([[float(v) for v in r[3:]] for r in rows])
        assert (c[:, 0] >= 0).all() and (c[:, 2] >= 0).all() and (c[:, 1] ** 2 <= c[:, 0] * c[:, 2] + 1e-12).all()
    plain = np.array([[float(v) for v in line.split(",")[1:3]]
                      for line in open(os.path.join(vel, "plain", f"{test.name}.velocities.csv")).read().splitlines()[1:]])
    _, y, _ = load_run(m, test)
    rmse = math.sqrt(float(np.mean(np.sum((plain - y) ** 2, axis=1))))
    assert abs(rmse - json.load(open(res_path))["runs"][0]["rmse_plain"]) < 1e-4
