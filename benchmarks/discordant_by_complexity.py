"""Where does I2S gain or lose against SPIRIT? The paired outcomes of a committed evaluation by maze complexity.

For each closed-maze target of an evaluation folder (default results/paper), the test tasks are
split into thirds by their maze's complexity (the start-goal path length, design §1.3), and per
third it reports SPIRIT's and I2S's solved % and McNemar's exact test on the discordant tasks;
then a Mann-Whitney test of whether the tasks only I2S solves are more complex than those only
SPIRIT solves. Exploratory: the thirds were not planned before the results were seen, so their
p-values are uncorrected. Reads per_task.csv and regenerates the mazes (same (domain, seed), same
maze); writes nothing but stdout.

    python benchmarks/discordant_by_complexity.py [--results results/paper] [--targets complex complex_open ...]
"""

from __future__ import annotations

import argparse
import collections
import csv
from pathlib import Path

import numpy as np
from scipy.stats import mannwhitneyu

from torchbc.analysis.curves import mcnemar
from torchbc.maze import get_domain

TARGETS = ("simple", "complex", "simple_open", "complex_open")


def report(folder: Path, target: str, a_name: str = "ns_spirit_i2s", b_name: str = "ns_spirit") -> list[str]:
    by: dict[str, dict[int, int]] = collections.defaultdict(dict)
    with open(folder / target / "per_task.csv") as f:
        for r in csv.DictReader(f):
            by[r["method"]][int(r["task_seed"])] = int(r["solved"])
    a, b = by[a_name], by[b_name]
    seeds = sorted(set(a) & set(b))
    comp = {m.seed: m.complexity for m in get_domain(target).tasks(seeds)}
    c = np.array([comp[s] for s in seeds])
    cuts = np.quantile(c, [1 / 3, 2 / 3])
    lines = [f"## {target} ({len(seeds)} tasks): {a_name} vs {b_name} by maze complexity", ""]
    lines += ["| third | tasks | complexity | " + b_name + " | " + a_name + " | discordant (a only / b only) | p |"]
    lines += ["|---|---|---|---|---|---|---|"]
    for name, lo, hi in (("low", -1, cuts[0]), ("middle", cuts[0], cuts[1]), ("high", cuts[1], np.inf)):
        ss = [s for s in seeds if lo < comp[s] <= hi]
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


def main(argv: "list[str] | None" = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--results", default="results/paper", help="a combined evaluation folder (default results/paper)")
    ap.add_argument("--targets", nargs="+", default=list(TARGETS), choices=list(TARGETS), help="closed-maze targets")
    args = ap.parse_args(argv)
    for t in args.targets:
        print("\n".join(report(Path(args.results), t)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
