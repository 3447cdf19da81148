"""`python evaluate.py`: every method on held-out test tasks, and the Figure 6 curves (design §8).

Each method (objective search, novelty search with a hand-made, generic or
learned BC) runs once on each of the same N test tasks, drawn from the test seed
range, which never overlaps the training range. Results per task, percent-solved
curves with standard errors, paired significance tests, figures and TensorBoard
logs go to --out. Progress is checkpointed after each batch of runs; `--resume`
finishes an interrupted evaluation with the same results.
"""

from __future__ import annotations

import sys
from typing import Any

from torchbc.cli.common import (
    Parser,
    add_ray_flag,
    add_setting,
    add_threads_flag,
    apply_threads,
    resolve_settings,
    run_main,
    setting_overrides,
)
from torchbc.cli.maze import parse_seed_range
from torchbc.errors import UsageError
from torchbc.experiment.distributed import make_executor
from torchbc.experiment.evaluate import CONFIG, NOT_RESULTS, load_bc_folder, plan_methods, run_evaluation
from torchbc.experiment.methods import method_names
from torchbc.experiment.resources import estimate
from torchbc.experiment.settings import EvalConfig
from torchbc.experiment.tasks import TEST
from torchbc.maze import DOMAINS


def build_parser() -> Parser:
    p = Parser(
        prog="evaluate.py",
        description=__doc__.split("\n\n")[0],
        epilog="Outputs in --out (one target): curves.csv, per_task.csv, summary.json, figure6_<target>.png, tb/, "
        "config.toml. Several targets: one such folder per target, plus figure6.png, table.md, table.csv, curves.csv "
        "and summary.json over all. Methods: " + ", ".join(method_names()) + ". Domains: " + ", ".join(DOMAINS) + ".",
    )
    add_setting(p, "--target", EvalConfig, "targets", "target domain(s) (default: the config's targets, else simple_open)")
    add_setting(p, "--bcs", EvalConfig, "bcs", "train.py output folder(s) holding learned BCs", metavar="DIR")
    add_setting(p, "--methods", EvalConfig, "methods", "methods, space- or comma-separated (default: all that the given BCs allow)")
    p.add_argument("--tasks", type=int, help="run on the first N test tasks (default 100; the paper used 5,000)")
    p.add_argument("--test-seeds", metavar="A:B", help="run on test tasks A to B-1 of the test range (which holds "
                   f"{len(TEST):,} tasks), so separate experiments can use separate tasks")
    add_setting(p, "--pairing", EvalConfig, "pairing", "which BC folders serve a target: every one whose sensors fit "
                "(compatible, the default) or only the target's sources in design §8 (paper)", choices=("compatible", "paper"))
    add_setting(p, "--max-evals", EvalConfig, "search.max_evals", "evaluation budget per run (default 10,000)", type=int)
    p.add_argument("--out", default="runs/evaluate", help="output folder; new or empty unless --resume (default runs/evaluate)")
    p.add_argument("--config", help="a TOML settings file (e.g. configs/paper.toml); flags override it")
    p.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:N")
    add_setting(p, "--seed", EvalConfig, "seed", "experiment seed: each run's random stream comes from (seed, task seed)")
    add_setting(p, "--batch-runs", EvalConfig, "batch_runs", "runs searched together; a checkpoint follows each batch (default 64)")
    p.add_argument("--resume", action="store_true", help="finish the interrupted evaluation in --out with its saved settings")
    add_ray_flag(p, EvalConfig)
    add_threads_flag(p)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def task_overrides(args: Any) -> dict:
    """`--tasks N` or `--test-seeds A:B` as the settings `tasks` and `first_test`."""
    if args.test_seeds is None:
        return {"tasks": args.tasks}
    if args.tasks is not None:
        raise UsageError("give --tasks N or --test-seeds A:B, not both")
    r = parse_seed_range(args.test_seeds, "--test-seeds")
    if r.stop > len(TEST):
        raise UsageError(f"--test-seeds {args.test_seeds!r} goes past the test range; allowed: A:B with B <= {len(TEST)}")
    return {"tasks": len(r), "first_test": r.start}


def _main(argv: "list[str] | None") -> int:
    args = build_parser().parse_args(argv)
    cfg = resolve_settings(EvalConfig, args, {**setting_overrides(args), **task_overrides(args)}, NOT_RESULTS, CONFIG)
    apply_threads(args.threads)
    folders = [load_bc_folder(p) for p in cfg.bcs]
    plans = {t: plan_methods(cfg, t, folders) for t in cfg.targets}
    need = estimate(cfg.targets, cfg.search, cfg.batch_runs, cfg.tasks)
    executor = make_executor(cfg.ray, args.device, need)  # before any output: bad device, cluster or memory fail here
    try:
        return run_evaluation(cfg, plans, args.out, executor, resume=args.resume, quiet=args.quiet)
    finally:
        executor.close()


def main(argv: "list[str] | None" = None) -> int:
    return run_main(lambda: _main(argv))


if __name__ == "__main__":
    sys.exit(main())
