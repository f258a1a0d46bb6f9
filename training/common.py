"""Helpers shared by train.py, export_onnx.py, check_onnx.py and make_card.py."""

from __future__ import annotations

import hashlib
import json
import os
import tempfile

import torch

from model import ResNet1D, build_model

CHECKPOINT_KIND = "piggyback-velocity-checkpoint"


class TrainingError(RuntimeError):
    """A problem the user can fix; printed without a traceback."""


def select_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda":
        if not torch.cuda.is_available():
            raise TrainingError("--device cuda: no CUDA device is visible to torch. "
                                "Fix: use --device cpu (or auto), or run on a machine with a GPU")
        return torch.device("cuda")
    if name == "cpu":
        return torch.device("cpu")
    raise TrainingError(f"--device {name!r}: expected auto, cpu or cuda")


def set_threads(n: int | None) -> None:
    if n is None:
        return
    if n < 1:
        raise TrainingError(f"--threads {n}: expected a positive integer")
    torch.set_num_threads(n)


def file_sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _umask_mode(mode: int = 0o666) -> int:
    um = os.umask(0)
    os.umask(um)
    return mode & ~um


def atomic_write_json(path: str, obj) -> None:
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=".json")
    with os.fdopen(fd, "w", encoding="utf-8") as f:
        json.dump(obj, f, indent=2)
        f.write("\n")
    os.chmod(tmp, _umask_mode())
    os.replace(tmp, path)


def atomic_torch_save(path: str, obj) -> None:
    d = os.path.dirname(os.path.abspath(path))
    fd, tmp = tempfile.mkstemp(dir=d, prefix=".tmp-", suffix=".pt")
    os.close(fd)
    torch.save(obj, tmp)
    os.chmod(tmp, _umask_mode())
    os.replace(tmp, path)


def load_checkpoint(path: str) -> dict:
    if not os.path.isfile(path):
        raise TrainingError(f"{path}: no such checkpoint. Fix: pass the best.pt or last.pt "
                            "written by training/train.py")
    ck = torch.load(path, map_location="cpu", weights_only=False)
    if not isinstance(ck, dict) or ck.get("kind") != CHECKPOINT_KIND:
        raise TrainingError(f"{path}: not a checkpoint written by training/train.py")
    return ck


def model_from_checkpoint(ck: dict) -> ResNet1D:
    m = build_model(ck["model_config"])
    m.load_state_dict(ck["model"])
    m.eval()
    return m
