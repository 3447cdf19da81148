"""The sensitivity study's report: per-cell tables and paired tests from evaluate.py-shaped folders."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from torchbc.analysis.curves import mcnemar
from torchbc.cli.sensitivity import main, parse_cell


def _cell(root: Path, target: str, solved: dict[str, list[bool]]) -> None:
    d = root / target
    d.mkdir(parents=True)
    lines = ["method,task_seed,solved,evaluations"]
    for m, v in solved.items():
        lines += [f"{m},{1_000_000 + i},{int(s)},{5000 if s else 10000}" for i, s in enumerate(v)]
    (d / "per_task.csv").write_text("\n".join(lines) + "\n")
    (d / "summary.json").write_text("{}")


def test_report_tables_and_paired_tests(tmp_path: Path, capsys) -> None:
    rng = np.random.default_rng(0)
    draws = {
        c: {m: list(rng.random(30) < p) for m, p in (("fitness", 0.3), ("ns_spirit", 0.8), ("ns_spirit_i2s", 0.85))}
        for c in ("w1_egocentric", "w5_egocentric")
    }
    for c, d in draws.items():
        for t in ("complex", "complex_open"):
            _cell(tmp_path / c, t, d)
    assert main(["report", "--out", str(tmp_path)]) == 0
    out = json.loads((tmp_path / "sensitivity.json").read_text())
    row = next(r for r in out["rows"] if r["target"] == "complex" and r["method"] == "ns_spirit")
    assert row["w5_egocentric"]["solved"] == pytest.approx(np.mean(draws["w5_egocentric"]["ns_spirit"]))
    test = next(x for x in out["tests"] if x["comparison"] == "init 5 vs 1 (egocentric)" and x["method"] == "fitness")
    want = mcnemar(np.array(draws["w5_egocentric"]["fitness"]), np.array(draws["w1_egocentric"]["fitness"]))
    assert (test["only_a"], test["only_b"], test["p_value"]) == (want["only_a"], want["only_b"], want["p_value"])
    assert any(x["comparison"] == "I2S vs SPIRIT (w5_egocentric)" for x in out["tests"])
    assert "| complex | ns_spirit |" in (tmp_path / "sensitivity.md").read_text()
    assert "compass" not in json.dumps(out["cells"])  # only the cells that exist


def test_bad_cells_and_empty_study(tmp_path: Path, capsys) -> None:
    assert parse_cell("w5_compass") == (5.0, "compass")
    for bad in ("w0_egocentric", "x5_compass", "w5_polar", "w_compass"):
        with pytest.raises(Exception, match="allowed: wW_F"):
            parse_cell(bad)
    assert main(["report", "--out", str(tmp_path)]) == 2
    assert "no finished cell" in capsys.readouterr().err
    assert main(["run", "--cells", "w5_polar", "--out", str(tmp_path)]) == 2
    assert "cell 'w5_polar' is not valid" in capsys.readouterr().err
