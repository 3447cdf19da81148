"""Each claim of the paper (design §10) set beside what torchbc measured.

    torchbc claims --eval runs/paper --train runs/paper/train_complex [--out claims.md]

reads a combined evaluation (`torchbc paper run` or `evaluate.py` over
several targets) and the `train.py` summary of the Complex source, and writes a
Markdown table: for every claim (its id R1-R8 of design §10.2), the measured numbers
with standard errors, the paired test behind the verdict (McNemar's exact test on the
same test tasks), and the verdict. A difference counts as shown when its two-sided
p < 0.05; otherwise the claim is "not shown at this task count", which is not the same
as refuted. R1 ("SPIRIT_I2S outperforms all other methods") is judged against the
paper's methods (`PAPER_METHODS`); the autoencoder, torchbc's extension, is set beside
I2S in a row of its own.
"""

from __future__ import annotations

import json
import os
from typing import NamedTuple

import numpy as np

from torchbc.analysis.curves import mcnemar
from torchbc.errors import UsageError
from torchbc.fileio import SUMMARY, read_csv
from torchbc.maze.domains import PAPER_SOURCES

ALPHA = 0.05
NON_SPIRIT_BASELINES = ("fitness", "ns_xy", "ns_action_history")  # what SPIRIT is compared with
PAPER_METHODS = (*NON_SPIRIT_BASELINES, "ns_spirit", "ns_spirit_xs")
"""The paper's methods other than SPIRIT_I2S: what R1 compares I2S with (Figure 6 has no autoencoder)."""


class Claim(NamedTuple):
    """One row of the claims table: `id` is design §10.2's (R1 ... R8), "" for rows that are not paper claims."""

    id: str
    claim: str
    measured: str
    verdict: str


def _load(path: str) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except (OSError, json.JSONDecodeError) as e:
        raise UsageError(f"cannot read {path!r} ({type(e).__name__})") from None


def evaluations_to_solve(folder: str) -> dict[str, np.ndarray]:
    """label -> per task, in task order: the evaluations a solved run used, −1 for an unsolved one."""
    out: dict[str, list] = {}
    for r in read_csv(
        os.path.join(folder, "per_task.csv"), ("method", "task_seed", "solved", "evaluations"), "per_task"
    ):
        e = int(r["evaluations"]) if r["solved"] == "1" else -1
        out.setdefault(r["method"], []).append((int(r["task_seed"]), e))
    return {m: np.array([e for _, e in sorted(v)], dtype=np.int64) for m, v in out.items()}


def per_task(folder: str, budget: "int | None" = None) -> dict[str, np.ndarray]:
    """label -> per task, in task order: solved (bool), or with `budget` the speed score
    1 − evaluations / budget if solved, else 0 (its mean is the area under the percent-solved curve)."""
    evals = evaluations_to_solve(folder)
    if budget is None:
        return {m: e >= 0 for m, e in evals.items()}
    return {m: np.where(e >= 0, 1 - e / budget, 0.0) for m, e in evals.items()}


def paired_mean(a: np.ndarray, b: np.ndarray) -> tuple[float, float, float]:
    """Mean of a − b over tasks, its standard error, and the two-sided paired t-test p-value."""
    from scipy.stats import ttest_rel

    d = np.asarray(a, float) - np.asarray(b, float)
    se = float(d.std(ddof=1) / np.sqrt(d.size)) if d.size > 1 else float("nan")
    p = 1.0 if not np.any(d) else float(ttest_rel(a, b).pvalue)
    return float(d.mean()), se, p


def _i2s(target: str, labels, kind: str = "ns_spirit_i2s") -> str | None:
    for src in PAPER_SOURCES.get(target, ()):
        if f"{kind}@{src}" in labels:
            return f"{kind}@{src}"
    return kind if kind in labels else None


def _fmt(p: float, se: float) -> str:
    return f"{100 * p:.1f} ± {100 * se:.1f}"


def _cmp(solved: dict, a: str, b: str) -> tuple[dict, str]:
    t = mcnemar(solved[a], solved[b])
    d = f"{100 * t['difference']:+.1f} ± {100 * t['difference_stderr']:.1f} pts (p = {t['p_value']:.2g})"
    return t, d


def _kind(label: str) -> str:
    """The method of a label (`ns_spirit_i2s@simple_forest` -> `ns_spirit_i2s`)."""
    return label.split("@")[0]


def claims(eval_dir: str, train_summary: dict | None) -> list[Claim]:
    """The claims table's rows, in design §10.2's order (with the speed and autoencoder rows after R2)."""
    combined = _load(os.path.join(eval_dir, SUMMARY))
    if combined.get("format") != "torchbc.evaluate-combined":
        raise UsageError(f"{eval_dir!r} does not hold a combined evaluation (summary.json of several targets)")
    folders = {s["target"]: os.path.join(eval_dir, f) for s, f in zip(combined["targets"], combined["folders"])}
    stats = {s["target"]: s["methods"] for s in combined["targets"]}
    solved = {t: per_task(f) for t, f in folders.items()}
    rows = []

    # R1. I2S best everywhere (against the paper's methods); R2. I2S > XS everywhere; our autoencoder vs I2S
    best, vs_xs, vs_ae = [], [], []
    for t, m in stats.items():
        a = _i2s(t, m)
        if a is None:
            continue
        others = [o for o in m if _kind(o) in PAPER_METHODS]
        if not others:
            continue
        worst_p = 0.0
        lines = []
        for o in others:
            res, d = _cmp(solved[t], a, o)
            worst_p = max(worst_p, res["p_value"] if res["difference"] > 0 else 1.0)
            lines.append((o, res, d))
        top = max(
            [o for o in m if _kind(o) in (*PAPER_METHODS, "ns_spirit_i2s")], key=lambda k: m[k]["solved_fraction"]
        )
        close = min(lines, key=lambda x: x[1]["difference"])
        best.append((t, a, top, close, worst_p))
        x = _i2s(t, m, "ns_spirit_xs")
        if x is not None:
            vs_xs.append((t, *_cmp(solved[t], a, x)))
        e = _i2s(t, m, "ns_autoencoder")
        if e is not None:
            vs_ae.append((t, e, *_cmp(solved[t], e, a)))
    if best:
        meas = "; ".join(
            f"{t}: {a} {_fmt(stats[t][a]['solved_fraction'], stats[t][a]['stderr'])}, closest {c[0]} {c[2]}"
            for t, a, top, c, _ in best
        )
        n_top = sum(top.startswith("ns_spirit_i2s") for _, _, top, _, _ in best)
        n_sig = sum(p < ALPHA for *_, p in best)
        verdict = (
            f"highest in {n_top}/{len(best)} targets; significantly above every paper method in {n_sig}/{len(best)}"
        )
        what = "ns_spirit_i2s is best in all six targets (against the paper's methods: " + ", ".join(PAPER_METHODS)
        rows.append(Claim("R1", what + ")", meas, verdict))
    if vs_xs:
        meas = "; ".join(f"{t}: {d}" for t, _, d in vs_xs)
        n_pos = sum(r["difference"] > 0 for _, r, _ in vs_xs)
        n_sig = sum(r["difference"] > 0 and r["p_value"] < ALPHA for _, r, _ in vs_xs)
        rows.append(
            Claim(
                "R2",
                "ns_spirit_i2s > ns_spirit_xs everywhere",
                meas,
                f"i2s ahead in {n_pos}/{len(vs_xs)}, significantly in {n_sig}/{len(vs_xs)}",
            )
        )
    if vs_ae:
        meas = "; ".join(f"{t}: {e} {d}" for t, e, _, d in vs_ae)
        n_pos = sum(r["difference"] > 0 and r["p_value"] < ALPHA for _, _, r, _ in vs_ae)
        n_neg = sum(r["difference"] < 0 and r["p_value"] < ALPHA for _, _, r, _ in vs_ae)
        rows.append(
            Claim(
                "",
                "(torchbc's extension, not a paper method) ns_autoencoder against ns_spirit_i2s, same source",
                meas,
                f"autoencoder significantly ahead in {n_pos}/{len(vs_ae)}, behind in {n_neg}/{len(vs_ae)}",
            )
        )

    # 2b. speed: does I2S solve sooner than plain SPIRIT (area under the curve, paired per task)?
    speed = []
    for t, m in stats.items():
        a = _i2s(t, m)
        if a is None or "ns_spirit" not in m:
            continue
        budget = int(next(s for s in combined["targets"] if s["target"] == t)["settings"]["search"]["max_evals"])
        sc = per_task(folders[t], budget)
        speed.append((t, *paired_mean(sc[a], sc["ns_spirit"])))
    if speed:
        meas = "; ".join(f"{t}: {100 * d:+.1f} ± {100 * se:.1f} pts (p = {p:.2g})" for t, d, se, p in speed)
        n_pos = sum(d > 0 for _, d, _, _ in speed)
        n_sig = sum(d > 0 and p < ALPHA for _, d, _, p in speed)
        rows.append(
            Claim(
                "",
                "(speed, not a paper claim) ns_spirit_i2s solves sooner than ns_spirit: area under the "
                "percent-solved curve, paired per task",
                meas,
                f"i2s ahead in {n_pos}/{len(speed)}, significantly in {n_sig}/{len(speed)}",
            )
        )

    # 3. SPIRIT vs baselines without trees / with trees
    for forest in (False, True):
        ts = [t for t in stats if ("forest" in t) == forest and "ns_spirit" in stats[t]]
        parts, wins, sig = [], 0, 0
        for t in ts:
            for b in NON_SPIRIT_BASELINES:
                if b in stats[t]:
                    r, d = _cmp(solved[t], "ns_spirit", b)
                    parts.append(f"{t} vs {b}: {d}")
                    wins += r["difference"] > 0
                    sig += r["p_value"] < ALPHA
        if not parts:
            continue
        if forest:
            rows.append(
                Claim(
                    "R4",
                    "In forest targets ns_spirit does about as well as the baselines",
                    "; ".join(parts),
                    f"{sig}/{len(parts)} comparisons differ significantly (spirit ahead in {wins})",
                )
            )
        else:
            rows.append(
                Claim(
                    "R3",
                    "Without trees, ns_spirit beats every other baseline",
                    "; ".join(parts),
                    f"spirit ahead in {wins}/{len(parts)}, significantly in {sig}/{len(parts)}",
                )
            )

    # 4. gain of learned BCs grows with difficulty, largest in complex_open_forest
    gains = {}
    for t, m in stats.items():
        a = _i2s(t, m)
        base = [b for b in (*NON_SPIRIT_BASELINES, "ns_spirit") if b in m]
        if a is None or not base:
            continue
        b = max(base, key=lambda k: m[k]["solved_fraction"])
        r = mcnemar(solved[t][a], solved[t][b])
        gains[t] = (r["difference"], r["difference_stderr"], b)
    if gains:
        order = sorted(gains, key=lambda t: -gains[t][0])
        meas = "; ".join(
            f"{t}: {100 * g:+.1f} ± {100 * se:.1f} pts over {b}"
            for t, (g, se, b) in sorted(gains.items(), key=lambda x: -x[1][0])
        )
        rows.append(
            Claim(
                "R5",
                "The gain of learned BCs grows with difficulty; largest in complex_open_forest",
                meas,
                f"largest gain in {order[0]}"
                + (" (as claimed)" if order[0] == "complex_open_forest" else " (not as claimed)"),
            )
        )

    # 5. forest targets: simple_forest-trained beat simple_open_forest-trained
    parts, pos, sig = [], 0, 0
    for t, m in stats.items():
        for kind in ("ns_spirit_i2s", "ns_spirit_xs", "ns_autoencoder"):
            a, b = f"{kind}@simple_forest", f"{kind}@simple_open_forest"
            if a in m and b in m:
                r, d = _cmp(solved[t], a, b)
                parts.append(f"{t} {kind}: {d}")
                pos += r["difference"] > 0
                sig += r["difference"] > 0 and r["p_value"] < ALPHA
    if parts:
        rows.append(
            Claim(
                "R6",
                "In forest targets, learners trained on simple_forest beat those trained on simple_open_forest",
                "; ".join(parts),
                f"closed-source ahead in {pos}/{len(parts)}, significantly in {sig}/{len(parts)}",
            )
        )

    # 6, 7: figures 4 and 5 from the Complex training
    if train_summary is not None:
        f4 = train_summary.get("figure4", {})
        if "i2s λ=1" in f4 and "i2s λ=8" in f4:
            meas = "; ".join(
                f"{k}: top 200 hold {100 * v['top_200']:.1f} % of the weight (of {v['nonzero']} non-zero features)"
                for k, v in f4.items()
                if "top_200" in v
            )
            conc = all(f4[f"{n} λ=8"]["top_200"] > f4[f"{n} λ=1"]["top_200"] for n in ("i2s", "xs") if f"{n} λ=8" in f4)
            rows.append(
                Claim(
                    "R7",
                    "Figure 4: weight mass concentrates in the top couple hundred features, more for λ = 8",
                    meas,
                    "reproduced" if conc and f4["i2s λ=8"]["top_200"] > 0.8 else "not reproduced",
                )
            )
        g = train_summary.get("figure5_against_greedy", {}).get("i2s λ=1")
        if g:
            meas = (
                f"against the greedy move: {100 * g['top_10']:.0f} % of the 10 strongest, {100 * g['top_50']:.0f} % of "
                f"the 50 strongest, {100 * g['base_rate']:.0f} % of all {g['n_positive']} non-zero features"
            )
            rows.append(
                Claim(
                    "R8",
                    "Figure 5: most of the strongest I2S features go against the greedy move",
                    meas,
                    "reproduced" if g["top_10"] > 0.5 and g["top_10"] > g["base_rate"] else "not reproduced",
                )
            )
    return rows


def markdown(rows: list[Claim]) -> str:
    lines = [
        "| id | claim (design §10.2) | measured (solved %, ± standard error; paired differences) | verdict |",
        "|---|---|---|---|",
    ]
    lines += [f"| {r.id} | {r.claim} | {r.measured} | {r.verdict} |" for r in rows]
    return "\n".join(lines) + "\n"
