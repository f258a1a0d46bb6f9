"""Export a training checkpoint to ONNX (legacy TorchScript exporter, opset 17, dynamic batch).

    python training/export_onnx.py CHECKPOINT.pt -o model.onnx

The opset-20 torch.export-based exporter (torch's default) produces a graph that tract does
not load; the legacy exporter at opset 17 does. Input is named `input` [batch, 6, window],
output `output` [batch, 2]. The training frame and window are stored as ONNX metadata so the
runtime can refuse a model trained for another frame.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import warnings

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

import torch  # noqa: E402

from common import TrainingError, load_checkpoint, model_from_checkpoint  # noqa: E402
from dataset import CHANNELS  # noqa: E402
from model import parameter_count  # noqa: E402

OPSET = 17


def export_onnx(ck: dict, out_path: str) -> str:
    import onnx

    model = model_from_checkpoint(ck)
    window = int(ck["model_config"]["window"])
    dummy = torch.zeros(2, 6, window)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.onnx.export(
            model,
            (dummy,),
            out_path,
            dynamo=False,
            opset_version=OPSET,
            input_names=["input"],
            output_names=["output"],
            dynamic_axes={"input": {0: "batch"}, "output": {0: "batch"}},
            do_constant_folding=True,
        )
    proto = onnx.load(out_path)
    meta = {
        "piggyback.kind": "velocity",
        "piggyback.frame": ck["frame"],
        "piggyback.window": str(window),
        "piggyback.sample_rate_hz": str(ck.get("sample_rate_hz", 50)),
        "piggyback.channels": ",".join(CHANNELS),
        "piggyback.output": "vx,vy m/s",
        "piggyback.width": str(ck["model_config"]["width"]),
        "piggyback.norm": str(ck["model_config"].get("norm", "batch")),
        "piggyback.parameters": str(parameter_count(model)),
        "piggyback.epoch": str(ck.get("epoch", "")),
    }
    del proto.metadata_props[:]
    for k, v in meta.items():
        p = proto.metadata_props.add()
        p.key, p.value = k, v
    proto.producer_name = "piggyback-training"
    onnx.checker.check_model(proto)
    onnx.save(proto, out_path)
    return out_path


def main() -> None:
    ap = argparse.ArgumentParser(description="Export a checkpoint to ONNX (opset 17, dynamic batch).")
    ap.add_argument("checkpoint")
    ap.add_argument("-o", "--out", required=True, help="ONNX file to write")
    a = ap.parse_args()
    try:
        ck = load_checkpoint(a.checkpoint)
        export_onnx(ck, a.out)
    except TrainingError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    print(json.dumps({"onnx": a.out, "bytes": os.path.getsize(a.out)}))


if __name__ == "__main__":
    main()
