"""Percent-solved curves and paired statistics over test tasks (design §8, paper Figure 6).

A run either solves its task after `evaluations` evaluations or fails within
the budget. The curve at budget e is the fraction of tasks solved with at most e
evaluations, with the binomial standard error sqrt(p(1 − p) / n). Methods run on
the same tasks, so they are compared pairwise per task: McNemar's exact test on
solved/unsolved at the full budget.
"""

from __future__ import annotations

import math

import numpy as np

from torchbc.errors import UsageError


def eval_grid(max_evals: int, points: int = 101) -> np.ndarray:
    """int64: `points` evaluation counts from 0 to `max_evals` (evenly spaced, rounded, distinct)."""
    if points < 2:
        raise UsageError(f"curve points={points} is out of range; allowed: 2 or more")
    return np.unique(np.round(np.linspace(0, max_evals, points)).astype(np.int64))


def solved_curve(solved: np.ndarray, evaluations: np.ndarray, grid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(fraction solved, standard error) at each grid budget, over the given tasks."""
    solved = np.asarray(solved, dtype=bool)
    ev = np.asarray(evaluations, dtype=np.int64)
    n = solved.size
    if n == 0:
        raise UsageError("a curve needs at least one task")
    hit = solved[None, :] & (ev[None, :] <= np.asarray(grid)[:, None])
    p = hit.mean(axis=1)
    return p, np.sqrt(p * (1 - p) / n)


def summary_stats(solved: np.ndarray, evaluations: np.ndarray) -> dict:
    """Solved fraction with its standard error, and mean / median evaluations to solve (solved runs only)."""
    solved = np.asarray(solved, dtype=bool)
    ev = np.asarray(evaluations, dtype=np.float64)
    n = solved.size
    p = float(solved.mean())
    e = ev[solved]
    return {
        "tasks": int(n),
        "solved": int(solved.sum()),
        "solved_fraction": p,
        "stderr": math.sqrt(p * (1 - p) / n),
        "mean_evaluations_to_solve": float(e.mean()) if e.size else None,
        "mean_evaluations_to_solve_stderr": float(e.std(ddof=1) / math.sqrt(e.size)) if e.size > 1 else None,
        "median_evaluations_to_solve": float(np.median(e)) if e.size else None,
    }


def mcnemar(a: np.ndarray, b: np.ndarray) -> dict:
    """McNemar's exact test of two methods solved/unsolved on the same tasks.

    only_a / only_b: tasks solved by one method and not the other; p_value: the
    two-sided exact binomial test of only_a against only_b (1.0 when they tie
    on every task). difference: solved fraction a − b, with its paired standard error.
    """
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    if a.shape != b.shape or a.size == 0:
        raise UsageError(f"paired test needs two equal-length, non-empty solved vectors, got {a.shape} and {b.shape}")
    only_a, only_b = int((a & ~b).sum()), int((~a & b).sum())
    from scipy.stats import binomtest  # here: scipy.stats is ≈ 0.6 s of a CLI's start-up (measured)

    p = 1.0 if only_a + only_b == 0 else float(binomtest(only_a, only_a + only_b, 0.5).pvalue)
    d = a.astype(float) - b.astype(float)
    se = float(d.std(ddof=1) / math.sqrt(d.size)) if d.size > 1 else float("nan")
    return {"only_a": only_a, "only_b": only_b, "p_value": p, "difference": float(d.mean()), "difference_stderr": se}
