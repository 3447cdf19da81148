"""Markdown tables of evaluation summaries: what `evaluate` writes as table.md and the README quotes."""

from __future__ import annotations


def table_markdown(summaries: list[dict]) -> str:
    """Solved fraction ± standard error per (target, method): the README / report table.

    Methods in the order they first appear over the targets; a method a target did not run is an empty cell.
    """
    labels: list[str] = []
    for s in summaries:
        labels += [m for m in s["methods"] if m not in labels]
    head = "| method | " + " | ".join(f"{s['target']} (n={s['tasks']})" for s in summaries) + " |"
    lines = [head, "|---|" + "---|" * len(summaries)]
    for label in labels:
        cells = []
        for s in summaries:
            m = s["methods"].get(label)
            cells.append("" if m is None else f"{100 * m['solved_fraction']:.1f} ± {100 * m['stderr']:.1f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
