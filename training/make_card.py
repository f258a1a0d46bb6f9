"""Write MODEL_CARD.md for a finished training folder (train.py calls this at the end).

    python training/make_card.py OUT
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from model import BLOCKS_PER_STAGE, FC_DIM, STAGE_CHANNELS, TRANSITION_CHANNELS, _scaled  # noqa: E402


def _fmt(v, digits=4):
    if v is None:
        return "n/a"
    if isinstance(v, float):
        return f"{v:.{digits}g}" if abs(v) < 1e-3 or abs(v) >= 1e4 else f"{v:.{digits}f}"
    return str(v)


def _sources(sources: list, show: int = 6) -> str:
    """The recordings of a split; long lists as their first and last few."""
    if not sources:
        return "-"
    if len(sources) <= show:
        return ", ".join(sources)
    half = show // 2
    return ", ".join(sources[:half]) + f", … ({len(sources) - show} more) …, " + ", ".join(sources[-half:])


def render_card(log: dict, reproduce: str, onnx_name: str | None, onnx_bytes: int | None,
                onnx_check: dict | None) -> str:
    cfg = log["config"]
    m = log["model"]
    best = log["best"]
    data = log["data"]
    w = m["width"]
    chans = [_scaled(c, w) for c in STAGE_CHANNELS]
    frame = cfg["frame"]
    norm = "GN" if m.get("norm", "batch") == "group" else "BN"
    rio = float(cfg.get("equivariance_weight", 0.0) or 0.0)
    lines = []
    lines.append("# Velocity network: RoNIN ResNet1D" + (", trained as RIO" if rio > 0 else ""))
    lines.append("")
    lines.append(f"Predicts the planar velocity (m/s) of the phone from a window of "
                 f"{data['window']} IMU samples ({data['window'] / data['sample_rate_hz']:.2f} s at "
                 f"{data['sample_rate_hz']:g} Hz).")
    if frame == "hacf":
        lines.append("Frame: **HACF** (gravity-aligned, yaw fixed at the start of the run), the "
                     "paper's method; trained with random horizontal-rotation augmentation"
                     + ("" if cfg["augment"] else " **off**") + ". Suitable for the RAE stage.")
    else:
        lines.append("Frame: **heading** (inputs and targets rotated by the estimated yaw of the "
                     "phone's forward axis at the window end). Not rotation-equivariant: the stage "
                     "runs it with K = 1 only (window turned by -yaw on the way in, the answer by "
                     "+yaw on the way out; the ONNX metadata `piggyback.frame` tells it which).")
    lines.append("")
    lines.append("## Interface")
    lines.append("")
    lines.append(f"- input `input`: float32 `[batch, 6, {data['window']}]`, channels acc x y z "
                 "(m/s²), gyr x y z (rad/s); batch is dynamic")
    lines.append("- output `output`: float32 `[batch, 2]`, velocity x y (m/s) in the input's frame")
    if onnx_name:
        lines.append(f"- file `{onnx_name}`: {onnx_bytes} bytes, ONNX opset 17 (legacy exporter)")
    lines.append("")
    lines.append("## Data")
    lines.append("")
    lines.append(f"Manifest sha256 `{data['manifest_sha256']}`.")
    lines.append("")
    lines.append("| split | runs | windows | sources |")
    lines.append("| --- | ---: | ---: | --- |")
    for s in ("train", "val", "test"):
        d = data["splits"][s]
        lines.append(f"| {s} | {d['runs']} | {d['windows']} | {_sources(d['sources'])} |")
    lines.append("")
    lines.append("Validation and test are split by run (the manifest's `split` field).")
    lines.append("")
    lines.append("## Architecture")
    lines.append("")
    lines.append(f"- stem: conv1d k7 s2 ({chans[0]} ch) + {norm} + ReLU + max-pool k3 s2")
    lines.append(f"- four stages of {BLOCKS_PER_STAGE} basic blocks, "
                 f"{'-'.join(map(str, chans))} channels, strides 1-2-2-2")
    if norm == "GN":
        lines.append("- normalisation: GroupNorm (RIO's; up to 32 groups, at least 2 channels "
                     "each) where RoNIN has BatchNorm")
    lines.append(f"- head: conv1d k1 to {_scaled(TRANSITION_CHANNELS, w)} ch + {norm}, flatten, "
                 f"FC {_scaled(FC_DIM, w)} + ReLU + dropout {m['dropout']:g}, "
                 f"FC {_scaled(FC_DIM, w)} + ReLU + dropout, FC 2")
    lines.append(f"- width multiplier {w:g}; **{m['parameters']:,} parameters**")
    lines.append("")
    lines.append("## Training")
    lines.append("")
    n_ep = len(log["epochs"])
    loss = (f"MSE + {rio:g} × RIO's rotation-equivariance loss (MSE of f(Rx) against R f(x), "
            "R a random rotation about z)" if rio > 0 else "MSE loss")
    lines.append(f"- Adam, lr {cfg['lr']:g}, {loss}, batch size {cfg['batch_size']}, "
                 f"seed {cfg['seed']}, device {log['device']}, {log['threads']} CPU thread(s)")
    lines.append(f"- epochs run: {n_ep} (max {cfg['epochs']}, early-stopping patience "
                 f"{cfg['patience']}); stopped by: {log['finished']}")
    total_s = sum(e["seconds"] for e in log["epochs"])
    lines.append(f"- training time: {total_s / 60:.1f} min")
    lines.append("")
    lines.append("## Scores")
    lines.append("")
    lines.append("RMSE is sqrt(mean |v̂ − v|²) over windows, the error of the 2-D velocity vector "
                 "(= sqrt(2 × per-component MSE)).")
    lines.append("")
    lines.append("| | epoch | loss (MSE per component) | RMSE (m/s) |")
    lines.append("| --- | ---: | ---: | ---: |")
    lines.append(f"| best validation | {best['epoch']} | {_fmt(best['val_loss'], 6)} | "
                 f"{_fmt(best.get('val_rmse'))} |")
    if "test_loss" in best:
        lines.append(f"| test (best epoch) | {best['epoch']} | {_fmt(best['test_loss'], 6)} | "
                     f"{_fmt(best['test_rmse'])} |")
    lines.append("")
    traj = log.get("best_trajectory")
    lines.append("Trajectory-level validation (the integrated path, RTE@1 m of `piggyback eval` "
                 "on the validation runs, open row, `training/trajectory_score.py`):")
    lines.append("")
    if traj and traj.get("epoch") is not None:
        scored = [e for e in log["epochs"] if "val_rte_m" in e]
        lines.append("| | epoch | row | runs | RTE@1 m (m) | RTE-metric@1 m (m) | RMSE (m/s) |")
        lines.append("| --- | ---: | --- | ---: | ---: | ---: | ---: |")
        lines.append(f"| best trajectory | {traj['epoch']} | {traj['row']} | {traj['runs']} | "
                     f"{_fmt(traj['val_rte_m'])} | {_fmt(traj.get('val_rte_metric_m'))} | "
                     f"{_fmt(traj.get('val_rmse'))} |")
        if "val_rte_m" in best:
            lines.append(f"| best validation loss | {best['epoch']} | {traj['row']} | "
                         f"{traj['runs']} | {_fmt(best['val_rte_m'])} | "
                         f"{_fmt(best.get('val_rte_metric_m'))} | {_fmt(best.get('val_rmse'))} |")
        lines.append("")
        lines.append(f"{len(scored)} epoch(s) scored; exported: the best by "
                     f"{log.get('selected_by', 'val-loss')}.")
    else:
        lines.append("not scored in this run (train.py without --val-runs).")
    lines.append("")
    if onnx_check:
        lines.append(f"onnxruntime vs torch on random windows: max abs diff "
                     f"{onnx_check['max_abs_diff']:.3g} (tolerance {onnx_check['tolerance']:g}).")
        lines.append("")
    lines.append("## Reproduce")
    lines.append("")
    lines.append("```")
    lines.append(reproduce)
    lines.append("```")
    lines.append("")
    lines.append("Bit-identical results need the same data set (manifest sha256 above), the same "
                 "torch version and the same device and thread count.")
    lines.append("")
    return "\n".join(lines)


def write_card(out_dir: str, reproduce: str | None = None, onnx_check: dict | None = None) -> str:
    with open(os.path.join(out_dir, "log.json"), encoding="utf-8") as f:
        log = json.load(f)
    if reproduce is None:
        reproduce = log.get("reproduce") or "(not recorded)"
    onnx_path = os.path.join(out_dir, "model.onnx")
    has_onnx = os.path.isfile(onnx_path)
    if onnx_check is None:
        onnx_check = log.get("onnx_check")
    text = render_card(log, reproduce, "model.onnx" if has_onnx else None,
                       os.path.getsize(onnx_path) if has_onnx else None, onnx_check)
    path = os.path.join(out_dir, "MODEL_CARD.md")
    with open(path, "w", encoding="utf-8") as f:
        f.write(text)
    return path


def main() -> None:
    ap = argparse.ArgumentParser(description="Write MODEL_CARD.md from OUT/log.json.")
    ap.add_argument("out")
    a = ap.parse_args()
    if not os.path.isfile(os.path.join(a.out, "log.json")):
        print(f"error: {os.path.join(a.out, 'log.json')}: missing. Fix: pass the --out folder of "
              "a training/train.py run", file=sys.stderr)
        sys.exit(2)
    print(write_card(a.out))


if __name__ == "__main__":
    main()
