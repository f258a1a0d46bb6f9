"""The trajectory score's reading of `piggyback eval --json` and its command line (no torch:
these run in CI; `tests/e2e.rs` runs the scorer against the real binary)."""

from __future__ import annotations

import json
import os
import sys

import pytest

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.dirname(HERE))

import trajectory_score  # noqa: E402
from trajectory_score import ScoreError, eval_command, row_score  # noqa: E402


def _grid(g, rte):
    return {"grid_m": g, "rte_m": rte, "rte_metric_m": rte + 0.05, "rre_rad": 0.1,
            "coverage": 0.98, "samples": 100, "scale": 1.0}


REPORT = {
    "runs": [["val-000", "RAE (K=5)", [_grid(0.5, 1.0), _grid(1.0, 1.2)]],
             ["val-001", "RAE (K=5)", [_grid(0.5, 2.0), _grid(1.0, 2.4)]],
             ["val-000", "RoNIN (K=1)", [_grid(0.5, 3.0), _grid(1.0, 3.1)]]],
    "table": [{"method": "RoNIN (K=1)", "grids": [_grid(0.5, 3.0), _grid(1.0, 3.1)]},
              {"method": "RAE (K=5)", "grids": [_grid(0.5, 1.5), _grid(1.0, 1.8)]}],
    "skipped": [["RIO (K=5)", "no model"]],
}


def test_the_row_at_the_1_m_grid_and_its_runs():
    s = row_score(REPORT, "RAE (K=5)")
    assert s["rte_m"] == 1.8 and abs(s["rte_metric_m"] - 1.85) < 1e-12
    assert s["runs"] == 2 and s["per_run_rte_m"] == {"val-000": 1.2, "val-001": 2.4}


def test_a_missing_row_or_grid_is_named():
    with pytest.raises(ScoreError, match=r"no row 'RIO \(K=5\)' \(skipped: no model\)"):
        row_score(REPORT, "RIO (K=5)")
    with pytest.raises(ScoreError, match=r"no row 'X'.*\['RoNIN \(K=1\)', 'RAE \(K=5\)'\]"):
        row_score(REPORT, "X")
    half = {"table": [{"method": "RAE (K=5)", "grids": [_grid(0.5, 1.0)]}]}
    with pytest.raises(ScoreError, match="no 1 m grid. Fix: run eval with --grid 1"):
        row_score(half, "RAE (K=5)")
    with pytest.raises(ScoreError, match="no 'table' list"):
        row_score({"rows": []}, "RAE (K=5)")


def test_each_kind_is_scored_by_its_own_row_and_flag():
    hacf = eval_command("pb", "m.onnx", "hacf", ["a.mcap"], "o.json")
    assert hacf[:3] == ["pb", "eval", "a.mcap"]
    assert hacf[hacf.index("--row") + 1] == "RAE (K=5)"
    assert hacf[hacf.index("--model") + 1] == "m.onnx" and "--no-loop-closure" in hacf
    heading = eval_command("pb", "h.onnx", "heading", ["a.mcap"], "o.json", config="c.toml")
    assert heading[heading.index("--heading-model") + 1] == "h.onnx" and "--heading-only" in heading
    assert heading[heading.index("--row") + 1] == "Heading-frame network (K=1)"
    assert heading[heading.index("--config") + 1] == "c.toml"
    rio = eval_command("pb", "r.onnx", "rio", ["a.mcap"], "o.json")
    assert rio[rio.index("--rio-model") + 1] == "r.onnx"
    assert rio[rio.index("--row") + 1] == "RIO (K=5)"


def test_cli_reads_a_report_and_refuses_a_missing_binary(tmp_path, capsys):
    p = tmp_path / "eval.json"
    p.write_text(json.dumps(REPORT))
    assert trajectory_score.main(["--read-json", str(p)]) == 0
    assert json.loads(capsys.readouterr().out)["rte_m"] == 1.8
    assert trajectory_score.main(["--piggyback", str(tmp_path / "nope"), "--model", "m.onnx",
                                  "a.mcap"]) == 2
    assert "cannot run it" in capsys.readouterr().err
    assert trajectory_score.main(["--piggyback", "pb", "--model", "m.onnx"]) == 2
    assert "no validation runs" in capsys.readouterr().err
