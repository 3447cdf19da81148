"""Where does I2S gain or lose against SPIRIT? The paired outcomes of a committed evaluation by maze complexity.

For each closed-maze target of an evaluation folder (default results/paper), the test tasks are
split into thirds by their maze's complexity (the start-goal path length, design §1.3), and per
third it reports SPIRIT's and I2S's solved % and McNemar's exact test on the discordant tasks;
then a Mann-Whitney test of whether the tasks only I2S solves are more complex than those only
SPIRIT solves. Exploratory: the thirds were not planned before the results were seen, so their
p-values are uncorrected. Reads per_task.csv and regenerates the mazes (same (domain, seed), same
maze). `torchbc analyze discordant` (torchbc.cli.analyze) prints `report`'s lines.
"""

from __future__ import annotations

import collections
import csv
from pathlib import Path

import numpy as np
from scipy.stats import mannwhitneyu

from torchbc.analysis.curves import mcnemar
from torchbc.errors import UsageError
from torchbc.maze import get_domain

TARGETS = ("simple", "complex", "simple_open", "complex_open")


def report(folder: Path, target: str, a_name: str = "ns_spirit_i2s", b_name: str = "ns_spirit") -> list[str]:
    """The Markdown lines of target `target` of evaluation folder `folder` (its `target`/per_task.csv)."""
    path = folder / target / "per_task.csv"
    by: dict[str, dict[int, int]] = collections.defaultdict(dict)
    try:
        with open(path, encoding="utf-8") as f:
            for r in csv.DictReader(f):
                by[r["method"]][int(r["task_seed"])] = int(r["solved"])
    except FileNotFoundError:
        raise UsageError(f"{str(path)!r} does not exist; allowed: an evaluation folder holding {target}/") from None
    except (OSError, KeyError, ValueError, TypeError) as e:
        raise UsageError(f"{str(path)!r} is not an evaluation's per_task.csv ({type(e).__name__}: {e})") from None
    for m in (a_name, b_name):
        if m not in by:
            raise UsageError(f"{str(path)!r} has no {m!r} rows; it has: {', '.join(sorted(by)) or 'none'}")
    a, b = by[a_name], by[b_name]
    seeds = sorted(set(a) & set(b))
    if len(seeds) < 3:
        raise UsageError(f"{str(path)!r}: {a_name} and {b_name} share {len(seeds)} tasks; allowed: 3 or more")
    comp = {m.seed: m.complexity for m in get_domain(target).tasks(seeds)}
    c = np.array([comp[s] for s in seeds])
    cuts = np.quantile(c, [1 / 3, 2 / 3])
    lines = [f"## {target} ({len(seeds)} tasks): {a_name} vs {b_name} by maze complexity", ""]
    lines += ["| third | tasks | complexity | " + b_name + " | " + a_name + " | discordant (a only / b only) | p |"]
    lines += ["|---|---|---|---|---|---|---|"]
    for name, lo, hi in (("low", -1, cuts[0]), ("middle", cuts[0], cuts[1]), ("high", cuts[1], np.inf)):
        ss = [s for s in seeds if lo < comp[s] <= hi]
        if not ss:  # ties at a cut can leave a third empty
            lines.append(f"| {name} | 0 | – | – | – | – | – |")
            continue
        t = mcnemar(np.array([a[s] for s in ss]), np.array([b[s] for s in ss]))
        lines.append(
            f"| {name} | {len(ss)} | {min(comp[s] for s in ss)}–{max(comp[s] for s in ss)} | "
            f"{100 * np.mean([b[s] for s in ss]):.1f} | {100 * np.mean([a[s] for s in ss]):.1f} | "
            f"{t['only_a']} / {t['only_b']} | {t['p_value']:.2g} |"
        )
    only_a = [comp[s] for s in seeds if a[s] and not b[s]]
    only_b = [comp[s] for s in seeds if b[s] and not a[s]]
    p = mannwhitneyu(only_a, only_b).pvalue if only_a and only_b else float("nan")
    lines += [
        "",
        f"Mean complexity of the tasks only {a_name} solves: {np.mean(only_a):.1f} ({len(only_a)}); only "
        f"{b_name}: {np.mean(only_b):.1f} ({len(only_b)}); Mann-Whitney p = {p:.2g}.",
        "",
    ]
    return lines
