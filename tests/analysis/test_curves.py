"""Percent-solved curves and paired tests (torchbc.analysis.curves) against direct computations."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from torchbc.analysis.curves import eval_grid, mcnemar, solved_curve, summary_stats
from torchbc.errors import UsageError


def test_grid_runs_from_zero_to_the_budget() -> None:
    g = eval_grid(10_000, 101)
    assert g[0] == 0 and g[-1] == 10_000 and len(g) == 101 and np.all(np.diff(g) == 100)
    assert list(eval_grid(3, 101)) == [0, 1, 2, 3]  # distinct counts only
    with pytest.raises(UsageError):
        eval_grid(10, 1)


@settings(max_examples=50, deadline=None)
@given(st.lists(st.tuples(st.booleans(), st.integers(1, 1000)), min_size=1, max_size=40))
def test_curve_is_the_fraction_solved_within_each_budget(runs) -> None:
    solved = np.array([s for s, _ in runs])
    ev = np.array([e for _, e in runs])
    grid = eval_grid(1000, 11)
    p, se = solved_curve(solved, ev, grid)
    for i, e in enumerate(grid):
        want = sum(s and v <= e for s, v in runs) / len(runs)
        assert p[i] == pytest.approx(want)
        assert se[i] == pytest.approx(np.sqrt(want * (1 - want) / len(runs)))
    assert np.all(np.diff(p) >= 0) and p[-1] == pytest.approx(solved.mean())


def test_summary_statistics() -> None:
    s = summary_stats(np.array([True, False, True, True]), np.array([100, 10_000, 300, 200]))
    assert s["solved"] == 3 and s["solved_fraction"] == 0.75
    assert s["stderr"] == pytest.approx(np.sqrt(0.75 * 0.25 / 4))
    assert s["mean_evaluations_to_solve"] == 200 and s["median_evaluations_to_solve"] == 200
    assert s["mean_evaluations_to_solve_stderr"] == pytest.approx(100 / np.sqrt(3))
    none = summary_stats(np.array([False]), np.array([10]))
    assert none["mean_evaluations_to_solve"] is None


def test_mcnemar_exact_p_values() -> None:
    a = np.array([1] * 10 + [0] * 2 + [1] * 5 + [0] * 3, dtype=bool)
    b = np.array([0] * 10 + [1] * 2 + [1] * 5 + [0] * 3, dtype=bool)
    t = mcnemar(a, b)
    assert (t["only_a"], t["only_b"]) == (10, 2)
    # two-sided exact binomial: 2 * P(X <= 2 | n = 12, p = 1/2) = 2 * 79 / 4096
    assert t["p_value"] == pytest.approx(2 * 79 / 4096)
    assert t["difference"] == pytest.approx(0.4)
    assert mcnemar(a, a)["p_value"] == 1.0
    assert mcnemar(b, a)["p_value"] == pytest.approx(t["p_value"]) and mcnemar(b, a)["difference"] == -0.4
    with pytest.raises(UsageError):
        mcnemar(a, b[:3])
