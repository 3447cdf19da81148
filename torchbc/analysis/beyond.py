"""The head to head's paired tests (docs/beyond.md): each new learner against ns_spirit_i2s and ns_spirit.

For every target folder (an evaluate.py output of the head to head) and every label of a
new method (`ns_spirit_schedule`, `ns_spirit_stepping`, with `@source` where a target has
two sources), McNemar's exact test on the paired tasks against `ns_spirit_i2s` of the same
source and against `ns_spirit`; the p-values of one (method, source kind, reference) are
Holm-corrected across the targets (six at full size), as issue 32 asks. `by_budget` tabulates
the percent solved within several budgets, which splits a run into the stretches each stage of a
staged BC guided.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from torchbc.analysis.claims import evaluations_to_solve, per_task
from torchbc.analysis.curves import mcnemar
from torchbc.analysis.equivalence import holm
from torchbc.errors import UsageError

NEW = ("ns_spirit_schedule", "ns_spirit_stepping")
REFERENCES = ("ns_spirit_i2s", "ns_spirit")
BUDGETS = (500, 1000, 2500, 5000)
"""Budgets of `by_budget.md` below the full one: about where the staged BCs' stages begin (300 to 5,000)."""


@dataclass(frozen=True)
class Row:
    """One paired comparison: `method` against `reference` on `target` (labels as in per_task.csv)."""

    target: str
    method: str
    reference: str
    tasks: int
    solved: float  # fraction of the method
    solved_reference: float
    only_method: int
    only_reference: int
    p_value: float
    p_holm: float


def _reference(label: str, kind: str, labels) -> str:
    """The label of reference `kind` for `label`: the same source's where the target has one per source."""
    src = label.split("@")[1] if "@" in label else ""
    return f"{kind}@{src}" if src and f"{kind}@{src}" in labels else kind


def head_to_head(folders: "dict[str, str]") -> list[Row]:
    """The rows for {target: evaluate.py folder}, Holm-corrected across the targets per (method, reference)."""
    rows: list[dict] = []
    for target, folder in folders.items():
        if not os.path.isfile(os.path.join(folder, "per_task.csv")):
            raise UsageError(f"{folder!r} has no per_task.csv: not an evaluate.py output")
        solved = per_task(folder)
        for label in sorted(solved):
            if label.split("@")[0] not in NEW:
                continue
            for ref_kind in REFERENCES:
                ref = _reference(label, ref_kind, solved)
                if ref not in solved:
                    continue
                a, b = solved[label], solved[ref]
                t = mcnemar(a, b)
                rows.append(
                    dict(
                        target=target,
                        method=label,
                        reference=ref,
                        tasks=int(a.size),
                        solved=float(a.mean()),
                        solved_reference=float(b.mean()),
                        only_method=t["only_a"],
                        only_reference=t["only_b"],
                        p_value=t["p_value"],
                        family=(label.split("@")[0], ref_kind),
                    )
                )
    families: dict = {}
    for i, r in enumerate(rows):
        families.setdefault(r["family"], []).append(i)
    adjusted = [0.0] * len(rows)
    for idx in families.values():
        for i, p in zip(idx, holm([rows[i]["p_value"] for i in idx])):
            adjusted[i] = p
    return [Row(**{k: v for k, v in r.items() if k != "family"}, p_holm=adjusted[i]) for i, r in enumerate(rows)]


def markdown(rows: "list[Row]") -> str:
    """The rows as a table (percent solved; discordant pairs; raw and Holm-corrected p)."""
    out = [
        "| target | method | against | tasks | solved % | reference % | only method | only reference | p | p (Holm) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        out.append(
            f"| {r.target} | {r.method} | {r.reference} | {r.tasks} | {100 * r.solved:.1f} | "
            f"{100 * r.solved_reference:.1f} | {r.only_method} | {r.only_reference} | "
            f"{r.p_value:.3g} | {r.p_holm:.3g} |"
        )
    return "\n".join(out) + "\n"


def by_budget(folders: "dict[str, str]", budgets: "tuple[int, ...]") -> str:
    """Percent of tasks solved within each budget, per (target, method): where in a run a method gains or loses.

    A staged BC searches with its first stage until the second begins, so the budgets at which
    stages begin split a run into the stretches each stage guided (docs/beyond.md). A new
    learner's cell adds its paired difference from the same source's I2S within that budget
    (points, McNemar's exact p, uncorrected).
    """
    out = [
        "| target | method | " + " | ".join(f"≤ {b:,}" for b in budgets) + " |",
        "|---|---|" + "---|" * len(budgets),
    ]
    for target, folder in folders.items():
        e = evaluations_to_solve(folder)
        for label, x in e.items():
            ref = _reference(label, "ns_spirit_i2s", e)
            cells = []
            for b in budgets:
                a = (x >= 0) & (x <= b)
                cell = f"{100 * a.mean():.1f}"
                if label.split("@")[0] in NEW and ref in e:
                    t = mcnemar(a, (e[ref] >= 0) & (e[ref] <= b))
                    cell += f" ({100 * t['difference']:+.1f}, p = {t['p_value']:.2g})"
                cells.append(cell)
            out.append(f"| {target} | {label} | " + " | ".join(cells) + " |")
    return "\n".join(out) + "\n"
