"""Are two evaluations of the same tasks statistically the same science? (paired tests, design §8.5)

Used when the arithmetic changes and results are made again (docs/reproducibility: the own-arithmetic
contract): for every (target, method) present in both folders, on the task seeds both hold,

- **difference tests**: McNemar's exact test on solved/unsolved and the paired t-test on evaluations
  (an unsolved run counts the whole budget), Holm-corrected across every test of the comparison;
- **equivalence tests** (TOST, two one-sided paired tests at α = 0.05): the solved fraction within
  ±`solved_margin` and the mean evaluations within ±`evals_margin` (a fraction of the budget).

A pair is *equivalent* when both TOSTs reject, and *different* when a Holm-corrected difference test
rejects. Margins are the caller's to state and justify; `docs/reproducibility.md` justifies the ones
the committed check uses.
"""

from __future__ import annotations

import math
import os
from dataclasses import asdict, dataclass

import numpy as np

from torchbc.analysis.curves import mcnemar
from torchbc.errors import UsageError
from torchbc.fileio import read_csv


@dataclass(frozen=True)
class PairResult:
    """One (target, method): old vs new on the same `tasks` task seeds."""

    target: str
    method: str
    tasks: int
    solved_old: float
    solved_new: float
    solved_diff: float
    solved_diff_se: float
    mcnemar_p: float
    solved_tost_p: float
    evals_old: float
    evals_new: float
    evals_diff: float
    evals_diff_se: float
    evals_t_p: float
    evals_tost_p: float
    mcnemar_p_holm: float = float("nan")
    evals_t_p_holm: float = float("nan")

    def equivalent(self, alpha: float = 0.05) -> bool:
        return self.solved_tost_p < alpha and self.evals_tost_p < alpha

    def different(self, alpha: float = 0.05) -> bool:
        return self.mcnemar_p_holm < alpha or self.evals_t_p_holm < alpha


def read_runs(folder: str) -> dict[str, dict[int, tuple[bool, int]]]:
    """{method: {task_seed: (solved, evaluations)}} of an evaluation folder's per_task.csv."""
    out: dict[str, dict[int, tuple[bool, int]]] = {}
    path = os.path.join(folder, "per_task.csv")
    for r in read_csv(path, ("method", "task_seed", "solved", "evaluations"), "per_task"):
        out.setdefault(r["method"], {})[int(r["task_seed"])] = (r["solved"] == "1", int(r["evaluations"]))
    return out


def _tost(d: np.ndarray, margin: float) -> float:
    """The TOST p-value that the mean of paired differences d lies within ±margin (t distribution)."""
    from scipy.stats import t as student

    n = d.size
    se = float(d.std(ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
    m = float(d.mean())
    if not se > 0:  # identical pairs (or one task): equivalent iff the mean is inside
        return 0.0 if abs(m) < margin else 1.0
    lower = 1 - student.cdf((m + margin) / se, n - 1)  # H0: mean <= -margin
    upper = student.cdf((m - margin) / se, n - 1)  # H0: mean >= +margin
    return float(max(lower, upper))


def _paired_t(d: np.ndarray) -> float:
    from scipy.stats import t as student

    n = d.size
    se = float(d.std(ddof=1) / math.sqrt(n)) if n > 1 else float("nan")
    if not se > 0:
        return 1.0 if not np.any(d) else 0.0
    return float(2 * student.sf(abs(float(d.mean()) / se), n - 1))


def holm(p: "list[float]") -> list[float]:
    """Holm's step-down adjusted p-values, in the input's order."""
    order = sorted(range(len(p)), key=lambda i: p[i])
    out = [0.0] * len(p)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (len(p) - rank) * p[i]))
        out[i] = running
    return out


def compare(
    old: "dict[str, str]",
    new: "dict[str, str]",
    budget: int,
    solved_margin: float,
    evals_margin: float,
    methods: "list[str] | None" = None,
) -> list[PairResult]:
    """Every (target, method) of both {target: folder} maps, on their common task seeds (see module doc).
    evals_margin is a fraction of `budget`."""
    rows: list[PairResult] = []
    for target in sorted(set(old) & set(new)):
        a, b = read_runs(old[target]), read_runs(new[target])
        for method in sorted(set(a) & set(b)):
            if methods is not None and method not in methods:
                continue
            seeds = sorted(set(a[method]) & set(b[method]))
            if len(seeds) < 2:
                raise UsageError(f"{target} / {method}: {len(seeds)} common tasks; at least 2 are needed")
            sa = np.array([a[method][s][0] for s in seeds])
            sb = np.array([b[method][s][0] for s in seeds])
            ea = np.array([a[method][s][1] for s in seeds], float)
            eb = np.array([b[method][s][1] for s in seeds], float)
            m = mcnemar(sb, sa)
            d_solved = sb.astype(float) - sa.astype(float)
            d_evals = eb - ea
            rows.append(
                PairResult(
                    target=target,
                    method=method,
                    tasks=len(seeds),
                    solved_old=float(sa.mean()),
                    solved_new=float(sb.mean()),
                    solved_diff=m["difference"],
                    solved_diff_se=m["difference_stderr"],
                    mcnemar_p=m["p_value"],
                    solved_tost_p=_tost(d_solved, solved_margin),
                    evals_old=float(ea.mean()),
                    evals_new=float(eb.mean()),
                    evals_diff=float(d_evals.mean()),
                    evals_diff_se=float(d_evals.std(ddof=1) / math.sqrt(d_evals.size)),
                    evals_t_p=_paired_t(d_evals),
                    evals_tost_p=_tost(d_evals, evals_margin * budget),
                )
            )
    adjusted = holm([r.mcnemar_p for r in rows] + [r.evals_t_p for r in rows])
    n = len(rows)
    return [
        PairResult(**{**asdict(r), "mcnemar_p_holm": adjusted[i], "evals_t_p_holm": adjusted[n + i]})
        for i, r in enumerate(rows)
    ]


@dataclass(frozen=True)
class Pooled:
    """Every pair's paired differences pooled (one per run): the overall shift, with TOSTs at tighter margins."""

    runs: int
    solved_diff: float
    solved_diff_se: float
    solved_tost_p: float
    evals_diff: float
    evals_diff_se: float
    evals_tost_p: float


def pooled(
    old: "dict[str, str]", new: "dict[str, str]", budget: int, solved_margin: float, evals_margin: float
) -> Pooled:
    """The differences of every (target, method, task) that both maps hold, pooled; TOST at the margins."""
    ds, de = [], []
    for target in sorted(set(old) & set(new)):
        a, b = read_runs(old[target]), read_runs(new[target])
        for method in sorted(set(a) & set(b)):
            for s in sorted(set(a[method]) & set(b[method])):
                ds.append(float(b[method][s][0]) - float(a[method][s][0]))
                de.append(float(b[method][s][1] - a[method][s][1]))
    d_s, d_e = np.array(ds), np.array(de)
    if d_s.size < 2:
        raise UsageError(f"{d_s.size} common runs; at least 2 are needed")
    return Pooled(
        runs=int(d_s.size),
        solved_diff=float(d_s.mean()),
        solved_diff_se=float(d_s.std(ddof=1) / math.sqrt(d_s.size)),
        solved_tost_p=_tost(d_s, solved_margin),
        evals_diff=float(d_e.mean()),
        evals_diff_se=float(d_e.std(ddof=1) / math.sqrt(d_e.size)),
        evals_tost_p=_tost(d_e, evals_margin * budget),
    )


def table(rows: "list[PairResult]", solved_margin: float, evals_margin: float, budget: int) -> str:
    """A Markdown table of `compare`'s rows with a verdict line."""
    lines = [
        f"Margins: solved fraction ±{100 * solved_margin:.0f} points, mean evaluations ±{evals_margin * budget:,.0f} "
        f"({100 * evals_margin:.0f} % of the {budget:,} budget); TOST and Holm at α = 0.05.",
        "",
        "| target | method | tasks | solved old → new (pts) | diff ± se | McNemar p (Holm) | TOST p | "
        "evals old → new | diff ± se | t p (Holm) | TOST p | verdict |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        verdict = "different" if r.different() else ("equivalent" if r.equivalent() else "inconclusive")
        lines.append(
            f"| {r.target} | {r.method} | {r.tasks} | {100 * r.solved_old:.1f} → {100 * r.solved_new:.1f} | "
            f"{100 * r.solved_diff:+.1f} ± {100 * r.solved_diff_se:.1f} | {r.mcnemar_p_holm:.2g} | "
            f"{r.solved_tost_p:.2g} | {r.evals_old:,.0f} → {r.evals_new:,.0f} | "
            f"{r.evals_diff:+,.0f} ± {r.evals_diff_se:,.0f} | {r.evals_t_p_holm:.2g} | {r.evals_tost_p:.2g} | "
            f"{verdict} |"
        )
    n_eq = sum(r.equivalent() for r in rows)
    n_diff = sum(r.different() for r in rows)
    lines += [
        "",
        f"{len(rows)} pairs: {n_eq} equivalent, {n_diff} different, {len(rows) - n_eq - n_diff} inconclusive.",
    ]
    return "\n".join(lines) + "\n"
