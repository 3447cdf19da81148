"""Did the science move when the arithmetic changed? Regenerate a sample of the committed replication
with today's code and test it against the committed rows, pair by pair (docs/reproducibility.md).

    python benchmarks/arithmetic_equivalence.py run [--tasks 200] [--targets ...]   # resumable
    python benchmarks/arithmetic_equivalence.py report                               # the tables

`run` evaluates the first --tasks test tasks of each target with the committed replication's own
settings (`results/paper_v2/<target>/config.toml`: its DNN, seed, BC folders and pairing) into
`results/arithmetic/<target>` (`--resume` when the folder exists). `report` compares those rows with
the committed ones on the same task seeds (torchbc.analysis.equivalence) and writes
`results/arithmetic/equivalence.md` and `equivalence.json`. Margins: see MARGINS.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchbc.analysis.equivalence import compare, pooled, table  # noqa: E402

TARGETS = ("simple", "complex", "simple_open", "complex_open", "simple_open_forest", "complex_open_forest")
BUDGET = 10_000
# Per pair (200 paired tasks): the smallest margins the sample can show. The new arithmetic draws new random
# numbers, so each pair's runs are fresh draws and about half the tasks are discordant; the paired
# standard error of a solved fraction near 50 % is then ~3.5 points, and a TOST at ±10 points needs an
# observed difference within ~4 points. Pooled over every pair (~9,600 runs, s.e. ~0.7 points) the
# margins are five times tighter.
MARGINS = {"pair": (0.10, 0.10), "pooled": (0.02, 0.02)}


def run(tasks: int, targets: "list[str]", out: Path, threads: int) -> None:
    for t in targets:
        folder = out / t
        cmd = [sys.executable, str(ROOT / "evaluate.py"), "--out", str(folder)]
        if (folder / "config.toml").exists():
            cmd += ["--resume"]
        else:
            cmd += ["--config", str(ROOT / "results" / "paper_v2" / t / "config.toml"), "--tasks", str(tasks)]
        cmd += ["--threads", str(threads), "--quiet"]
        print(" ".join(cmd), flush=True)
        subprocess.run(cmd, check=True, cwd=ROOT)


def report(out: Path, targets: "list[str]", write: bool = True) -> tuple[dict, str]:
    """(equivalence.json's content, equivalence.md's text) of the folders in `out`; written there unless
    `write` is false."""
    old = {t: str(ROOT / "results" / "paper_v2" / t) for t in targets}
    new = {t: str(out / t) for t in targets if (out / t / "per_task.csv").exists()}
    rows = compare(old, new, BUDGET, *MARGINS["pair"])
    pool = pooled(old, new, BUDGET, *MARGINS["pooled"])
    text = ["# The committed replication regenerated with torchbc's own arithmetic", ""]
    text.append("Made by `python benchmarks/arithmetic_equivalence.py run` then `report` (docs/reproducibility.md).")
    text += ["", table(rows, *MARGINS["pair"], BUDGET)]
    text.append(
        f"Pooled over {pool.runs:,} runs: solved {100 * pool.solved_diff:+.2f} ± {100 * pool.solved_diff_se:.2f} "
        f"points (TOST ±{100 * MARGINS['pooled'][0]:.0f}: p = {pool.solved_tost_p:.2g}), evaluations "
        f"{pool.evals_diff:+,.0f} ± {pool.evals_diff_se:,.0f} (TOST ±{MARGINS['pooled'][1] * BUDGET:,.0f}: "
        f"p = {pool.evals_tost_p:.2g})."
    )
    verdict = {
        "pairs": len(rows),
        "different": [f"{r.target}/{r.method}" for r in rows if r.different()],
        "equivalent": sum(r.equivalent() for r in rows),
        "pooled_equivalent": pool.solved_tost_p < 0.05 and pool.evals_tost_p < 0.05,
    }
    text.append("")
    text.append(
        f"Verdict: {len(verdict['different'])} of {len(rows)} pairs differ after Holm; "
        f"{verdict['equivalent']} are equivalent at the per-pair margins; "
        f"pooled equivalent: {verdict['pooled_equivalent']}."
    )
    summary = {"margins": MARGINS, "rows": [asdict(r) for r in rows], "pooled": asdict(pool), "verdict": verdict}
    summary = json.loads(json.dumps(summary))  # as equivalence.json reads back
    md = "\n".join(text) + "\n"
    if write:
        (out / "equivalence.md").write_text(md)
        (out / "equivalence.json").write_text(json.dumps(summary, indent=1) + "\n")
    return summary, md


def main(argv: "list[str] | None" = None) -> None:
    p = argparse.ArgumentParser(
        description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("step", choices=("run", "report"))
    p.add_argument("--tasks", type=int, default=200, help="test tasks per target (default 200)")
    p.add_argument("--targets", nargs="+", default=list(TARGETS), choices=TARGETS)
    p.add_argument("--out", type=Path, default=ROOT / "results" / "arithmetic")
    p.add_argument("--threads", type=int, default=1)
    a = p.parse_args(argv)
    os.makedirs(a.out, exist_ok=True)
    if a.step == "run":
        run(a.tasks, a.targets, a.out, a.threads)
    else:
        print(report(a.out, a.targets)[1])


if __name__ == "__main__":
    main()
