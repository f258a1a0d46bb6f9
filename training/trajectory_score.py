"""A model's trajectory-level score: RTE@1 m of `piggyback eval` on validation runs.

    python training/trajectory_score.py --piggyback BIN --model M.onnx --kind hacf|heading|rio \
        RUNS... [--config FILE] [--row LABEL]

Window RMSE ranks models by how well they fit one window at a time; the product integrates
thousands of windows, and a model with the lower RMSE can integrate worse (a small bias in a
fixed direction, a speed scale). This runs the model as the product runs it — the Rust
odometry stage through `piggyback eval`, the same code, runs and metric as Table I — and
returns the row's mean RTE@1 m. `train.py --select-by trajectory` calls it on every candidate.

No torch: CI tests it (`training/tests`, and `tests/e2e.rs` against the real binary).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile


class ScoreError(RuntimeError):
    """The model could not be scored; printed without a traceback, naming what to fix."""


# The open row each kind of model is scored by: the HACF model as the paper runs it (RAE,
# K = 5), the heading-frame model as the default config runs it (K = 1), a HACF model trained
# with RIO's equivariance loss as RIO's row (K = 5).
DEFAULT_ROWS = {"hacf": "RAE (K=5)", "heading": "Heading-frame network (K=1)", "rio": "RIO (K=5)"}
GRID_M = 1.0


def eval_command(piggyback: str, model: str, kind: str, runs: list[str], json_path: str,
                 row: str | None = None, config: str | None = None) -> list[str]:
    """The `piggyback eval` command line that scores `model` by one open row."""
    row = row or DEFAULT_ROWS[kind]
    cmd = [piggyback, "eval", *runs, "--no-loop-closure", "--grid", f"{GRID_M:g}",
           "--row", row, "--json", json_path]
    if kind == "heading":
        cmd += ["--heading-model", model, "--heading-only"]
    elif kind == "rio":
        cmd += ["--rio-model", model]
    else:
        cmd += ["--model", model]
    if config:
        cmd += ["--config", config]
    return cmd


def row_score(report: dict, row: str, source: str = "eval JSON") -> dict:
    """The mean RTE / RTE-metric at the 1 m grid of `row` in an eval report, and per run."""
    table = report.get("table")
    if not isinstance(table, list):
        raise ScoreError(f"{source}: no 'table' list; is it `piggyback eval --json` output?")
    found = next((r for r in table if r.get("method") == row), None)
    if found is None:
        have = [r.get("method") for r in table]
        skipped = {label: why for label, why in report.get("skipped", [])}
        why = f" (skipped: {skipped[row]})" if row in skipped else ""
        raise ScoreError(f"{source}: no row {row!r}{why}; the rows are {have}")
    grid = next((g for g in found.get("grids", []) if abs(g.get("grid_m", 0) - GRID_M) < 1e-9),
                None)
    if grid is None:
        raise ScoreError(f"{source}: row {row!r} has no {GRID_M:g} m grid. Fix: run eval "
                            f"with --grid {GRID_M:g}")
    per_run = {}
    for rec, label, grids in report.get("runs", []):
        if label == row:
            g = next((g for g in grids if abs(g["grid_m"] - GRID_M) < 1e-9), None)
            if g is not None:
                per_run[rec] = g["rte_m"]
    return {"row": row, "grid_m": GRID_M, "rte_m": grid["rte_m"],
            "rte_metric_m": grid["rte_metric_m"], "coverage": grid["coverage"],
            "runs": len(per_run), "per_run_rte_m": per_run}


def score(piggyback: str, model: str, kind: str, runs: list[str], row: str | None = None,
          config: str | None = None, timeout_s: float | None = None) -> dict:
    """Runs `piggyback eval` on `runs` with `model` and returns [`row_score`] of its row."""
    if not runs:
        raise ScoreError("trajectory score: no validation runs. Fix: pass --val-runs "
                            "RUNS.mcap (simulate --batch --split val)")
    row = row or DEFAULT_ROWS[kind]
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "eval.json")
        cmd = eval_command(piggyback, model, kind, runs, out, row, config)
        try:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s)
        except FileNotFoundError as e:
            raise ScoreError(f"{piggyback}: cannot run it ({e}). Fix: build it "
                                "(cargo build --release -p piggyback) or pass --piggyback") from e
        except subprocess.TimeoutExpired as e:
            raise ScoreError(f"{' '.join(cmd)}: still running after {timeout_s} s") from e
        if done.returncode != 0:
            tail = "\n".join(done.stderr.strip().splitlines()[-5:])
            raise ScoreError(f"{' '.join(cmd)}: exit {done.returncode}: {tail}")
        with open(out, encoding="utf-8") as f:
            report = json.load(f)
    return row_score(report, row, source=f"eval of {model}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description="A model's RTE@1 m on runs, through piggyback eval.")
    ap.add_argument("runs", nargs="*", help="recordings with truth (the validation runs)")
    ap.add_argument("--piggyback", default="target/release/piggyback")
    ap.add_argument("--model", help="the ONNX model")
    ap.add_argument("--kind", choices=sorted(DEFAULT_ROWS), default="hacf",
                    help="which row scores it: hacf RAE (K=5), heading the heading-frame "
                         "network, rio RIO (K=5)")
    ap.add_argument("--row", help="another open row of Table I")
    ap.add_argument("--config", help="the daemon config eval runs with")
    ap.add_argument("--read-json", metavar="FILE",
                    help="score an existing `piggyback eval --json` report instead of running it")
    a = ap.parse_args(argv)
    try:
        if a.read_json:
            with open(a.read_json, encoding="utf-8") as f:
                result = row_score(json.load(f), a.row or DEFAULT_ROWS[a.kind], a.read_json)
        else:
            if not a.model:
                ap.error("--model is needed (or --read-json)")
            result = score(a.piggyback, a.model, a.kind, a.runs, a.row, a.config)
    except ScoreError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except (OSError, json.JSONDecodeError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(json.dumps(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())
