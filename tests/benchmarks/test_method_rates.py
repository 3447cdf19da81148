"""benchmarks/method_rates.py: the estimate from measured rates (the measuring itself runs evaluate.py,
timed in the README; here the arithmetic and the reading of the committed results)."""

from __future__ import annotations

import csv
import importlib.util
from pathlib import Path

import pytest
from cli_helpers import ROOT

_spec = importlib.util.spec_from_file_location("method_rates", ROOT / "benchmarks" / "method_rates.py")
mr = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(mr)
RESULTS = ROOT / "results" / "paper"


def test_committed_results_are_read_per_base_method() -> None:
    evals, tasks, bcs = mr.committed(RESULTS, "complex_open_forest")
    rows = list(csv.DictReader((RESULTS / "complex_open_forest" / "per_task.csv").open()))
    assert tasks == len({r["task_seed"] for r in rows}) >= 1000  # the committed evaluation's task count
    assert sum(evals.values()) == sum(int(r["evaluations"]) for r in rows)
    assert "ns_spirit_i2s" in evals and not any("@" in m for m in evals)  # both sources under one method
    assert len(bcs) == 2 and all(Path(b).is_dir() for b in bcs)


def test_estimate_scales_every_row_by_its_methods_rate() -> None:
    stands = sorted(set(mr.STANDS_FOR.values()))
    methods = {m for t in mr.STANDS_FOR for m in mr.committed(RESULTS, t)[0]}
    rate = {(t, m): 1000.0 for t in stands for m in methods}
    slow = {**rate, ("complex", "fitness"): 500.0}  # halving one rate doubles only its rows' time
    base, other = mr.estimate(RESULTS, rate, 5000), mr.estimate(RESULTS, slow, 5000)
    for target in mr.STANDS_FOR:
        evals, tasks, _ = mr.committed(RESULTS, target)
        n_full, core_s, left_s = base[target]
        assert n_full == pytest.approx(sum(evals.values()) * 5000 / tasks)
        assert core_s == pytest.approx(n_full / 1000.0) and left_s == pytest.approx(core_s * (5000 - tasks) / 5000)
        extra = evals["fitness"] * 5000 / tasks / 1000.0 if mr.STANDS_FOR[target] == "complex" else 0.0
        assert other[target][1] == pytest.approx(core_s + extra)
    rate.pop(("simple_open", "ns_xy"))
    partial = mr.estimate(RESULTS, rate, 5000)
    assert partial["simple_open"] == "simple_open not measured for ns_xy" and isinstance(partial["complex"], tuple)


def test_together_rates_time_every_target_at_its_own_rate() -> None:
    rate = {(t, mr.TOGETHER): 2000.0 for t in mr.STANDS_FOR}
    rate["complex_open_forest", mr.TOGETHER] = 1000.0
    est = mr.estimate(RESULTS, rate, 5000)
    for target in mr.STANDS_FOR:
        evals, tasks, _ = mr.committed(RESULTS, target)
        n_full = sum(evals.values()) * 5000 / tasks
        assert est[target][0] == pytest.approx(n_full)
        assert est[target][1] == pytest.approx(n_full / (1000.0 if target == "complex_open_forest" else 2000.0))
    rate.pop(("simple", mr.TOGETHER))
    partial = mr.estimate(RESULTS, rate, 5000)
    assert partial["simple"] == "simple not measured" and isinstance(partial["complex"], tuple)
