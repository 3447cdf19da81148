"""The golden sample: a 4-run training and a few tasks of every method on two targets, whose files must
come out byte-identical on any x86-64 CPU, thread count and library code path (docs/reproducibility.md).

    python tests/golden/make.py OUT [--threads N]     # make the sample into OUT
    python tests/golden/make.py --update              # remake the committed copy (tests/golden/files)

tests/experiment/test_golden.py makes it under several switches (1 and 2 threads, MKL_CBWR=COMPATIBLE,
ATEN_CPU_CAPABILITY=default) and compares every file with the committed copy, byte for byte.
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
FILES = Path(__file__).resolve().parent / "files"
TRAIN = ["--config", str(Path(__file__).resolve().parent / "train.toml")]
BASELINES = ["--methods", "fitness", "ns_xy", "ns_action_history", "ns_spirit"]
# (flags, folder, whether the Complex training's BCs are given): the forest target's 16 sensors take no BC
# learned on Complex, so it runs the baselines (an explicit --bcs that serves no method would be an error)
EVALUATE = [
    (["--target", "complex", "complex_open", "--tasks", "3", "--max-evals", "2000"], "evaluate", True),
    (["--target", "complex_open_forest", *BASELINES, "--tasks", "2", "--max-evals", "1500"], "evaluate_forest", False),
]
# The files that hold results (summary.json also records timings and memory, config.toml paths).
KEPT = ("per_task.csv", "runs.csv", "curves.csv", "dataset.npz")


def make(out: Path, threads: int) -> list[Path]:
    """Make the sample into `out`; the kept files, relative to out."""
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        common = ["--threads", str(threads), "--quiet"]
        train = work / "train_complex"
        subprocess.run([sys.executable, str(ROOT / "train.py"), *TRAIN, "--out", str(train), *common], check=True)
        for args, name, bcs in EVALUATE:
            cmd = [sys.executable, str(ROOT / "evaluate.py"), *args, *(["--bcs", str(train)] if bcs else [])]
            cmd += ["--out", str(work / name)]
            subprocess.run([*cmd, *common], check=True)
        kept = []
        for f in sorted(work.rglob("*")):
            rel = f.relative_to(work)
            if f.is_file() and (f.name in KEPT or rel.parts[1:2] == ("bcs",)):
                dst = out / rel
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copyfile(f, dst)
                kept.append(rel)
        return kept


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("out", nargs="?", type=Path)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--update", action="store_true", help="remake tests/golden/files")
    a = p.parse_args()
    if a.update == (a.out is not None):
        p.error("give OUT or --update")
    if a.update:
        shutil.rmtree(FILES, ignore_errors=True)
    for rel in make(FILES if a.update else a.out, a.threads):
        print(rel)


if __name__ == "__main__":
    main()
