"""Reader for the window data set written by `piggyback dataset export`.

Layout of a data set directory DIR:

  DIR/manifest.json
      {"format": "piggyback-windows", "version": 1, "window": 64,
       "channels": ["acc_x","acc_y","acc_z","gyr_x","gyr_y","gyr_z"],
       "frame": "hacf", "sample_rate_hz": 50,
       "runs": [{"name": ..., "source": ..., "split": "train|val|test", "windows": N,
                 "inputs": "<stem>.inputs.f32", "targets": "<stem>.targets.f32",
                 "yaw": "<stem>.yaw.f32"}, ...]}
  DIR/<stem>.inputs.f32   N x 6 x window little-endian float32, C order
  DIR/<stem>.targets.f32  N x 2 float32, velocity (m/s) in the HACF frame of the inputs
  DIR/<stem>.yaw.f32      N float32, HACF yaw (rad) of the phone's forward axis at window end
  DIR/<stem>.t_end_ns.u64 N uint64, each window's newest sample time (ns); manifest key
                          "t_end_ns", absent in data sets exported before it

Two target frames are offered:

  hacf     inputs and targets as stored (the paper's method; what the RAE stage needs)
  heading  inputs' acc/gyr x-y and the targets rotated by -yaw, so x points along the
           phone's estimated forward axis at the end of the window

Only numpy is needed here, so the manifest checks run without torch.
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field

import numpy as np

FORMAT = "piggyback-windows"
VERSION = 1
CHANNELS = ["acc_x", "acc_y", "acc_z", "gyr_x", "gyr_y", "gyr_z"]
SPLITS = ("train", "val", "test")
FRAMES = ("hacf", "heading")
MANIFEST = "manifest.json"

_TOP_KEYS = {"format", "version", "window", "channels", "frame", "sample_rate_hz", "runs"}
_RUN_KEYS = {"name", "source", "split", "windows", "inputs", "targets", "yaw"}
# Written by exports since the velocity files of `method = "recorded"` (absent before).
_OPTIONAL_RUN_KEYS = {"t_end_ns"}


class DatasetError(ValueError):
    """A data set that cannot be used; the message names the file, the field and a fix."""


@dataclass
class Run:
    name: str
    source: str
    split: str
    windows: int
    inputs: str
    targets: str
    yaw: str
    t_end_ns: str | None = None


@dataclass
class Manifest:
    root: str
    window: int
    sample_rate_hz: float
    frame: str
    runs: list[Run]
    warnings: list[str] = field(default_factory=list)
    raw: dict = field(default_factory=dict)

    def runs_in(self, split: str) -> list[Run]:
        return [r for r in self.runs if r.split == split]

    def summary(self) -> dict:
        out = {}
        for s in SPLITS:
            rs = self.runs_in(s)
            out[s] = {
                "runs": len(rs),
                "windows": sum(r.windows for r in rs),
                "sources": sorted({r.source for r in rs}),
                "names": [r.name for r in rs],
            }
        return out


def _err(path: str, where: str, problem: str, fix: str) -> DatasetError:
    return DatasetError(f"{path}: {where}: {problem}. Fix: {fix}")


def _is_int(v) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v) -> bool:
    return (isinstance(v, (int, float)) and not isinstance(v, bool)) and math.isfinite(v)


def _check_rel_file(mpath: str, root: str, where: str, value, suffix: str) -> str:
    if not isinstance(value, str) or not value:
        raise _err(mpath, where, f"expected a non-empty file name string, got {value!r}",
                   f"give the file name relative to the manifest's folder, ending in '{suffix}'")
    if os.path.isabs(value) or value.startswith(("/", "\\")):
        raise _err(mpath, where, f"absolute path {value!r} is not allowed",
                   "store file names relative to the folder that holds manifest.json")
    parts = value.replace("\\", "/").split("/")
    if ".." in parts:
        raise _err(mpath, where, f"path {value!r} leaves the data set folder",
                   "keep every data file inside the folder that holds manifest.json")
    if not value.endswith(suffix):
        raise _err(mpath, where, f"file name {value!r} does not end in '{suffix}'",
                   f"name the file '<stem>{suffix}' as the exporter does")
    full = os.path.join(root, value)
    if not os.path.isfile(full):
        raise _err(mpath, where, f"file {value!r} does not exist in {root}",
                   "re-run `piggyback dataset export` or copy the missing file next to the manifest")
    return value


def load_manifest(root: str) -> Manifest:
    """Read and strictly validate DIR/manifest.json (and the sizes of the files it names)."""
    root = os.fspath(root)
    mpath = os.path.join(root, MANIFEST)
    if not os.path.isdir(root):
        raise DatasetError(f"{root}: not a directory. Fix: pass the folder written by "
                           "`piggyback dataset export RUNS... -o DIR`")
    if not os.path.isfile(mpath):
        raise DatasetError(f"{mpath}: missing. Fix: pass the folder written by "
                           "`piggyback dataset export RUNS... -o DIR` (it holds manifest.json)")
    try:
        with open(mpath, "r", encoding="utf-8") as f:
            raw = json.load(f)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{mpath}: not valid JSON ({e}). Fix: re-run the export") from None
    if not isinstance(raw, dict):
        raise _err(mpath, "top level", f"expected a JSON object, got {type(raw).__name__}",
                   "re-run the export")

    warnings = []
    for k in sorted(set(raw) - _TOP_KEYS):
        warnings.append(f"{mpath}: unknown field '{k}' ignored")
    missing = sorted(_TOP_KEYS - set(raw))
    if missing:
        raise _err(mpath, "fields " + ", ".join(f"'{k}'" for k in missing), "missing",
                   "re-run the export with a current piggyback")

    if raw["format"] != FORMAT:
        raise _err(mpath, "field 'format'", f"expected {FORMAT!r}, got {raw['format']!r}",
                   "this folder is not a piggyback window data set; export one with "
                   "`piggyback dataset export`")
    if not _is_int(raw["version"]) or raw["version"] != VERSION:
        raise _err(mpath, "field 'version'", f"expected {VERSION}, got {raw['version']!r}",
                   f"this trainer reads version {VERSION}; update training/ or re-export")
    window = raw["window"]
    if not _is_int(window) or window < 8:
        raise _err(mpath, "field 'window'", f"expected an integer >= 8, got {window!r}",
                   "re-run the export (the paper uses 64)")
    if raw["channels"] != CHANNELS:
        raise _err(mpath, "field 'channels'", f"expected {CHANNELS}, got {raw['channels']!r}",
                   "export acc then gyr, x y z each, in that order")
    if raw["frame"] != "hacf":
        raise _err(mpath, "field 'frame'", f"expected 'hacf', got {raw['frame']!r}",
                   "export the windows in the HACF frame; the heading frame is derived here "
                   "with --frame heading")
    rate = raw["sample_rate_hz"]
    if not _is_number(rate) or rate <= 0:
        raise _err(mpath, "field 'sample_rate_hz'", f"expected a positive number, got {rate!r}",
                   "re-run the export")
    if rate != 50:
        warnings.append(f"{mpath}: sample_rate_hz is {rate}, the runtime stage expects 50")

    runs_raw = raw["runs"]
    if not isinstance(runs_raw, list) or not runs_raw:
        raise _err(mpath, "field 'runs'", "expected a non-empty list",
                   "export at least one run")
    runs: list[Run] = []
    seen_names: set[str] = set()
    seen_files: set[str] = set()
    for i, r in enumerate(runs_raw):
        where = f"runs[{i}]"
        if not isinstance(r, dict):
            raise _err(mpath, where, f"expected an object, got {type(r).__name__}", "re-run the export")
        missing = sorted(_RUN_KEYS - set(r))
        if missing:
            raise _err(mpath, where, "missing field(s) " + ", ".join(missing), "re-run the export")
        for k in sorted(set(r) - _RUN_KEYS - _OPTIONAL_RUN_KEYS):
            warnings.append(f"{mpath}: {where}: unknown field '{k}' ignored")
        name = r["name"]
        if not isinstance(name, str) or not name:
            raise _err(mpath, f"{where}.name", f"expected a non-empty string, got {name!r}",
                       "give every run a name")
        where = f"runs[{i}] ({name!r})"
        if name in seen_names:
            raise _err(mpath, f"{where}.name", "duplicate run name",
                       "give every run a unique name (validation is split by run)")
        seen_names.add(name)
        if not isinstance(r["source"], str):
            raise _err(mpath, f"{where}.source", f"expected a string, got {r['source']!r}",
                       "describe where the run came from, e.g. 'sim' or 'ronin'")
        if r["split"] not in SPLITS:
            raise _err(mpath, f"{where}.split", f"expected one of {list(SPLITS)}, got {r['split']!r}",
                       "set split to train, val or test")
        n = r["windows"]
        if not _is_int(n) or n < 0:
            raise _err(mpath, f"{where}.windows", f"expected an integer >= 0, got {n!r}",
                       "re-run the export")
        files = {}
        keys = [("inputs", ".inputs.f32", 6 * window, 4, "float32"), ("targets", ".targets.f32", 2, 4, "float32"),
                ("yaw", ".yaw.f32", 1, 4, "float32")]
        if "t_end_ns" in r:
            keys.append(("t_end_ns", ".t_end_ns.u64", 1, 8, "u64"))
        for key, suffix, per, itemsize, unit in keys:
            rel = _check_rel_file(mpath, root, f"{where}.{key}", r[key], suffix)
            norm = os.path.normpath(rel)
            if norm in seen_files:
                raise _err(mpath, f"{where}.{key}", f"file {rel!r} is named by another entry too",
                           "give every run its own files")
            seen_files.add(norm)
            size = os.path.getsize(os.path.join(root, rel))
            want = n * per * itemsize
            if size != want:
                got = size / (per * itemsize)
                raise _err(mpath, f"{where}.{key}",
                           f"{rel} has {size} bytes, expected {want} ({n} windows x {per} {unit}); "
                           f"the file holds {got:g} windows",
                           "re-export the run, or set 'windows' to the number of windows written")
            files[key] = rel
        runs.append(Run(name=name, source=r["source"], split=r["split"], windows=n,
                        inputs=files["inputs"], targets=files["targets"], yaw=files["yaw"],
                        t_end_ns=files.get("t_end_ns")))
    return Manifest(root=root, window=window, sample_rate_hz=float(rate), frame="hacf",
                    runs=runs, warnings=warnings, raw=raw)


def _read_f32(path: str, shape: tuple[int, ...]) -> np.ndarray:
    a = np.fromfile(path, dtype="<f4")
    return a.reshape(shape).astype(np.float32, copy=False)


def load_run(manifest: Manifest, run: Run) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Inputs [N,6,T], targets [N,2], yaw [N] of one run, as stored (HACF)."""
    n, t = run.windows, manifest.window
    x = _read_f32(os.path.join(manifest.root, run.inputs), (n, 6, t))
    y = _read_f32(os.path.join(manifest.root, run.targets), (n, 2))
    yaw = _read_f32(os.path.join(manifest.root, run.yaw), (n,))
    for arr, key, fname in ((x, "inputs", run.inputs), (y, "targets", run.targets), (yaw, "yaw", run.yaw)):
        bad = ~np.isfinite(arr.reshape(n, -1)).all(axis=1) if n else np.zeros(0, bool)
        if bad.any():
            first = int(np.flatnonzero(bad)[0])
            raise DatasetError(
                f"{os.path.join(manifest.root, fname)}: run {run.name!r}, {key}: "
                f"{int(bad.sum())} window(s) hold NaN or infinity (first: window {first}). "
                "Fix: drop those windows in the export (gaps, bad samples)")
    return x, y, yaw


def load_times(manifest: Manifest, run: Run) -> np.ndarray:
    """Each window's newest sample time [N] (u64 ns), for a velocity file of `method =
    "recorded"`; a DatasetError for a data set exported before the exporter wrote them."""
    if run.t_end_ns is None:
        raise DatasetError(
            f"{os.path.join(manifest.root, MANIFEST)}: run {run.name!r} has no 't_end_ns' (window "
            "times). Fix: re-export with a current `piggyback dataset export`")
    return np.fromfile(os.path.join(manifest.root, run.t_end_ns), dtype="<u8").reshape(run.windows)


VELOCITY_HEADER = "t_ns,vx,vy,cov_xx,cov_xy,cov_yy"


def spread_covariance(members: np.ndarray) -> np.ndarray:
    """The covariance [N,2,2] of K answers [K,N,2] per window, over n − 1 as the RAE stage's
    (`rae::spread_covariance`, without its floor); zero for one answer."""
    d = members - members.mean(axis=0)
    return np.einsum("kni,knj->nij", d, d) / max(members.shape[0] - 1, 1)


def write_velocities(path: str, t_ns: np.ndarray, velocity: np.ndarray, covariance: np.ndarray) -> None:
    """A velocity file of `method = "recorded"` (plugins/rae-odometry/src/recorded.rs): per
    window its time (ns), its velocity [N,2] in the window's HACF frame (m/s) and covariance
    [N,2,2] ((m/s)²; the stage adds its floor), in time order."""
    with open(path, "w", encoding="utf-8") as f:
        f.write(VELOCITY_HEADER + "\n")
        for t, v, c in zip(np.asarray(t_ns).tolist(), np.asarray(velocity, np.float64), np.asarray(covariance, np.float64)):
            f.write(f"{t},{v[0]:.9g},{v[1]:.9g},{c[0, 0]:.9g},{c[0, 1]:.9g},{c[1, 1]:.9g}\n")


def rotate_xy(x: np.ndarray, y: np.ndarray, angle: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotate windows [N,6,T] (acc xy, gyr xy) and velocities [N,2] by +angle [N] about z."""
    c = np.cos(angle).astype(np.float32)
    s = np.sin(angle).astype(np.float32)
    xr = x.copy()
    for i in (0, 3):
        ax, ay = x[:, i, :], x[:, i + 1, :]
        xr[:, i, :] = c[:, None] * ax - s[:, None] * ay
        xr[:, i + 1, :] = s[:, None] * ax + c[:, None] * ay
    yr = np.empty_like(y)
    yr[:, 0] = c * y[:, 0] - s * y[:, 1]
    yr[:, 1] = s * y[:, 0] + c * y[:, 1]
    return xr, yr


def to_frame(x: np.ndarray, y: np.ndarray, yaw: np.ndarray, frame: str) -> tuple[np.ndarray, np.ndarray]:
    if frame == "hacf":
        return x, y
    if frame == "heading":
        return rotate_xy(x, y, -yaw.astype(np.float64))
    raise ValueError(f"unknown frame {frame!r}; expected one of {list(FRAMES)}")


def load_split(manifest: Manifest, split: str, frame: str = "hacf") -> tuple[np.ndarray, np.ndarray]:
    """All windows of one split, concatenated, in the requested target frame."""
    xs, ys = [], []
    for run in manifest.runs_in(split):
        x, y, yaw = load_run(manifest, run)
        x, y = to_frame(x, y, yaw, frame)
        xs.append(x)
        ys.append(y)
    t = manifest.window
    if not xs:
        return np.zeros((0, 6, t), np.float32), np.zeros((0, 2), np.float32)
    return np.ascontiguousarray(np.concatenate(xs)), np.ascontiguousarray(np.concatenate(ys))


def write_dataset(root: str, runs: list[dict], window: int = 64, sample_rate_hz: float = 50) -> str:
    """Write a data set in the exporter's format (used by synth.py and the tests).

    Each entry of `runs`: name, source, split, inputs [N,6,T], targets [N,2], yaw [N].
    """
    os.makedirs(root, exist_ok=True)
    entries = []
    for r in runs:
        stem = r["name"]
        x = np.asarray(r["inputs"], dtype="<f4")
        y = np.asarray(r["targets"], dtype="<f4")
        yaw = np.asarray(r["yaw"], dtype="<f4")
        n = x.shape[0]
        assert x.shape == (n, 6, window) and y.shape == (n, 2) and yaw.shape == (n,)
        np.ascontiguousarray(x).tofile(os.path.join(root, f"{stem}.inputs.f32"))
        np.ascontiguousarray(y).tofile(os.path.join(root, f"{stem}.targets.f32"))
        np.ascontiguousarray(yaw).tofile(os.path.join(root, f"{stem}.yaw.f32"))
        entries.append({"name": r["name"], "source": r.get("source", "synthetic"),
                        "split": r["split"], "windows": int(n),
                        "inputs": f"{stem}.inputs.f32", "targets": f"{stem}.targets.f32",
                        "yaw": f"{stem}.yaw.f32"})
    manifest = {"format": FORMAT, "version": VERSION, "window": window, "channels": CHANNELS,
                "frame": "hacf", "sample_rate_hz": sample_rate_hz, "runs": entries}
    with open(os.path.join(root, MANIFEST), "w", encoding="utf-8") as f:
        json.dump(manifest, f, indent=2)
    return root


if __name__ == "__main__":
    import argparse
    import sys

    ap = argparse.ArgumentParser(description="Validate a window data set and print its summary.")
    ap.add_argument("dir")
    ap.add_argument("--read", action="store_true", help="also read every file and check for NaN")
    a = ap.parse_args()
    try:
        m = load_manifest(a.dir)
        if a.read:
            for r in m.runs:
                load_run(m, r)
    except DatasetError as e:
        print(f"error: {e}", file=sys.stderr)
        sys.exit(2)
    for w in m.warnings:
        print(f"warning: {w}", file=sys.stderr)
    print(json.dumps({"window": m.window, "sample_rate_hz": m.sample_rate_hz,
                      "splits": m.summary()}, indent=2))
