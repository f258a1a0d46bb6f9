"""Check that an exported ONNX model computes what the torch checkpoint computes.

    python training/check_onnx.py MODEL.onnx --checkpoint best.pt [--tol 1e-5]
    python training/check_onnx.py MODEL.onnx --checkpoint best.pt --dump DIR

The first form runs random windows (batch sizes 1, 3, 5 and 32) through onnxruntime and torch
and fails unless the largest absolute difference is at most --tol. The second form does the
same check and then writes the cases as .npy pairs for the Rust (tract) agreement test:

    DIR/case_NN.input.npy   float32 [batch, 6, window]
    DIR/case_NN.output.npy  float32 [batch, 2]   (torch's answer, eval mode)
    DIR/cases.json          {"model": ..., "tolerance": ..., "cases": [{"input", "output", "batch"}]}
"""

from __future__ import annotations

import argparse
import json
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import numpy as np  # noqa: E402
import torch  # noqa: E402

from common import TrainingError, load_checkpoint, model_from_checkpoint  # noqa: E402

DEFAULT_BATCHES = (1, 3, 5, 32)
DEFAULT_TOL = 1e-5


def random_windows(batch: int, window: int, rng: np.random.Generator) -> np.ndarray:
    """IMU-like windows: planar acc/gyr of order 1, gravity on z."""
    x = np.empty((batch, 6, window), np.float32)
    x[:, 0:2] = rng.normal(0.0, 1.0, (batch, 2, 1)) + 0.5 * rng.normal(size=(batch, 2, window))
    x[:, 2] = 9.81 + 0.2 * rng.normal(size=(batch, window))
    x[:, 3:6] = rng.normal(0.0, 0.5, (batch, 3, 1)) + 0.1 * rng.normal(size=(batch, 3, window))
    return x


def compare(onnx_path: str, ck: dict, batches=DEFAULT_BATCHES, seed: int = 0):
    """Run onnxruntime and torch on the same random windows; return (max_abs_diff, cases)."""
    import onnxruntime as ort

    if not os.path.isfile(onnx_path):
        raise TrainingError(f"{onnx_path}: no such ONNX file. Fix: export one with "
                            "training/export_onnx.py or training/train.py")
    model = model_from_checkpoint(ck)
    window = int(ck["model_config"]["window"])
    sess = ort.InferenceSession(onnx_path, providers=["CPUExecutionProvider"])
    in_name = sess.get_inputs()[0].name
    rng = np.random.default_rng(seed)
    worst = 0.0
    cases = []
    for b in batches:
        x = random_windows(b, window, rng)
        with torch.no_grad():
            want = model(torch.from_numpy(x)).numpy()
        got = sess.run(None, {in_name: x})[0]
        if got.shape != want.shape:
            raise TrainingError(f"{onnx_path}: batch {b}: onnxruntime gave shape {got.shape}, "
                                f"torch {want.shape}. Fix: re-export with a dynamic batch axis")
        diff = float(np.max(np.abs(got - want)))
        worst = max(worst, diff)
        cases.append({"batch": b, "input": x, "output": want, "max_abs_diff": diff})
    return worst, cases


def dump(cases, out_dir: str, onnx_path: str, tol: float) -> str:
    os.makedirs(out_dir, exist_ok=True)
    index = []
    for i, c in enumerate(cases):
        xin = f"case_{i:02d}.input.npy"
        yout = f"case_{i:02d}.output.npy"
        np.save(os.path.join(out_dir, xin), c["input"].astype("<f4"))
        np.save(os.path.join(out_dir, yout), c["output"].astype("<f4"))
        index.append({"input": xin, "output": yout, "batch": c["batch"]})
    meta = {"model": os.path.basename(onnx_path), "tolerance": tol,
            "input_name": "input", "output_name": "output", "cases": index}
    with open(os.path.join(out_dir, "cases.json"), "w", encoding="utf-8") as f:
        json.dump(meta, f, indent=2)
        f.write("\n")
    return out_dir


def main() -> None:
    ap = argparse.ArgumentParser(description="Check ONNX (onnxruntime) against torch; optionally "
                                             "dump .npy cases for the tract test.")
    ap.add_argument("onnx", help="exported model")
    ap.add_argument("--checkpoint", required=True, help="the checkpoint it was exported from")
    ap.add_argument("--tol", type=float, default=DEFAULT_TOL)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--batches", default=",".join(map(str, DEFAULT_BATCHES)),
                    help="comma-separated batch sizes")
    ap.add_argument("--dump", metavar="DIR", help="also write the cases as .npy pairs")
    a = ap.parse_args()
    try:
        batches = [int(b) for b in a.batches.split(",") if b.strip()]
        if not batches or min(batches) < 1:
            raise TrainingError(f"--batches {a.batches!r}: expected positive integers")
        ck = load_checkpoint(a.checkpoint)
        worst, cases = compare(a.onnx, ck, batches, a.seed)
    except (TrainingError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    for c in cases:
        print(f"batch {c['batch']:3d}: max abs diff {c['max_abs_diff']:.3g}")
    print(f"max abs diff onnxruntime vs torch: {worst:.3g} (tolerance {a.tol:g})")
    if not worst <= a.tol:
        print("FAIL: onnxruntime and torch disagree" + ("; nothing dumped" if a.dump else ""),
              file=sys.stderr)
        sys.exit(1)
    print("OK")
    if a.dump:
        dump(cases, a.dump, a.onnx, a.tol)
        print(f"wrote {len(cases)} cases to {a.dump}")


if __name__ == "__main__":
    main()
