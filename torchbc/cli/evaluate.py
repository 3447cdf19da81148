"""`torchbc evaluate`: every method on held-out test tasks, and the Figure 6 curves (design §8).

Each method (objective search, novelty search with a hand-made, generic or
learned BC) runs once on each of the same N test tasks, drawn from the test seed
range, which never overlaps the training range. Results per task, percent-solved
curves with standard errors, paired significance tests, figures and TensorBoard
logs go to --out. Progress is checkpointed after each batch of runs; `--resume`
finishes an interrupted evaluation with the same results.
"""

from __future__ import annotations

from typing import Any

from torchbc.cli import common
from torchbc.errors import UsageError
from torchbc.experiment import evaluate
from torchbc.experiment.methods import method_names
from torchbc.experiment.resources import estimate
from torchbc.experiment.settings import EvalConfig
from torchbc.experiment.tasks import TEST
from torchbc.maze import DOMAINS


def build_parser() -> common.Parser:
    p = common.Parser(
        prog="torchbc evaluate",
        description=__doc__.split("\n\n")[0],
        epilog="Outputs in --out (one target): curves.csv, per_task.csv, summary.json, figure6_<target>.png, tb/, "
        "config.toml. Several targets: one such folder per target, plus figure6.png, table.md, table.csv, curves.csv "
        "and summary.json over all. Methods: " + ", ".join(method_names()) + ". Domains: " + ", ".join(DOMAINS) + ".",
    )
    common.add_setting(
        p, "--target", EvalConfig, "targets", "target domain(s) (default: the config's targets, else simple_open)"
    )
    common.add_setting(
        p,
        "--bcs",
        EvalConfig,
        "bcs",
        "`torchbc train` output folder(s) holding learned BCs (default: the finished ones among runs/train_<source> "
        "for the paper's sources of each target, the folders torchbc train --source writes by default)",
        metavar="DIR",
    )
    common.add_setting(
        p,
        "--methods",
        EvalConfig,
        "methods",
        "methods, space- or comma-separated (default: all that the given BCs allow)",
    )
    common.add_setting(
        p,
        "--first-task",
        EvalConfig,
        "first_test",
        f"offset of the first test task in the test seed range, which holds {len(TEST):,} tasks (default 0), so "
        "separate experiments can use separate tasks; the config key is first_test",
        metavar="K",
    )
    common.add_setting(
        p,
        "--tasks",
        EvalConfig,
        "tasks",
        "test tasks: K .. K+N-1 (default 100; the paper used 5,000); a --resume with more extends the evaluation",
        metavar="N",
    )
    common.add_setting(
        p,
        "--pairing",
        EvalConfig,
        "pairing",
        "which BC folders serve a target: every one whose sensors fit "
        "(compatible, the default) or only the target's sources in design §8 (paper)",
        choices=("compatible", "paper"),
    )
    common.add_setting(
        p, "--max-evals", EvalConfig, "search.max_evals", "evaluation budget per run (default 10,000)", type=int
    )
    common.add_setting(
        p, "--seed", EvalConfig, "seed", "experiment seed: each run's random stream comes from (seed, task seed)"
    )
    common.add_setting(
        p,
        "--batch-runs",
        EvalConfig,
        "batch_runs",
        "runs searched together; a checkpoint follows each batch (default 64)",
    )
    common.add_run_flags(
        p, EvalConfig, out="runs/evaluate_<target>; runs/evaluate for several targets", what="evaluation"
    )
    return p


def check_bcs_serve(cfg: Any, folders: list, plans: dict) -> None:
    """An explicit --bcs folder that serves none of the requested methods on any target is a UsageError
    naming the folder, the targets and the targets its BCs serve (rather than a run of the baselines alone).

    Only when a requested method (every method, without --methods) uses a learned BC: a folder that
    no requested method needs is simply not used.
    """
    from torchbc.experiment.methods import PAPER_SOURCES, get_method, method_names
    from torchbc.maze import get_domain

    wanted = cfg.methods or method_names()
    if not any(get_method(m).learner for m in wanted):
        return
    for f in folders:
        if any(m.folder is f for ms in plans.values() for m in ms):
            continue
        fits = [d for d in DOMAINS if get_domain(d).n_states == f.n_states]
        if cfg.pairing == "paper":
            fits = [d for d in fits if f.source in PAPER_SOURCES.get(d, (f.source,))]
        learned = [m for m in wanted if get_method(m).learner in f.learners]
        serves = f"{', '.join(learned)} on {', '.join(fits)}" if learned and fits else "no requested method"
        n = get_domain(f.source).n_sensors
        raise UsageError(
            f"--bcs {f.path!r} serves none of the methods on target{'s' * (len(cfg.targets) > 1)} "
            f"{', '.join(cfg.targets)}: its BCs were learned "
            f"on {f.source} ({n} sensors) and serve {serves}"
            + (" with --pairing paper" if cfg.pairing == "paper" else "")
            + "; allowed: a BC folder learned on a source that fits the target (or drop it)"
        )


def _main(argv: "list[str] | None") -> int:
    from dataclasses import replace

    from torchbc.experiment.config import load_config
    from torchbc.experiment.methods import get_method

    args = build_parser().parse_args(argv)
    overrides = common.setting_overrides(args)
    if args.out is None:  # runs/evaluate_<target> of the targets the flags and config give
        args.out = evaluate.default_out(load_config(EvalConfig, args.config, overrides).targets)
    cfg = common.resolve_settings(EvalConfig, args, overrides, evaluate.NOT_RESULTS, evaluate.CONFIG)
    common.apply_threads(args.threads)
    notice = ""
    if not cfg.bcs and not args.resume and (not cfg.methods or any(get_method(m).learner for m in cfg.methods)):
        # no --bcs: the train.py folders of the paper's sources, where they exist (saved in the
        # config, so a resume keeps them)
        folders, notice = evaluate.find_trained_bcs(cfg)
        cfg = replace(cfg, bcs=tuple(f.path for f in folders))
        named = False
    else:
        folders = [evaluate.load_bc_folder(p) for p in cfg.bcs]
        named = not args.resume  # BC folders the user named (a resume keeps its own)
    plans = {t: evaluate.plan_methods(cfg, t, folders) for t in cfg.targets}
    if named:
        check_bcs_serve(cfg, folders, plans)
    used = {id(m.folder): m.folder for ms in plans.values() for m in ms if m.folder is not None}
    notice = "\n".join([notice, *evaluate.dnn_notes(cfg, list(used.values()))]).strip("\n")
    need = estimate(cfg.targets, cfg.search, cfg.batch_runs, cfg.tasks)
    return common.run_with_executor(
        cfg.ray,
        args.device,
        need,
        lambda executor: evaluate.run_evaluation(
            cfg, plans, args.out, executor, resume=args.resume, quiet=args.quiet, notice=notice
        ),
        workers=args.workers,
    )


def main(argv: "list[str] | None" = None) -> int:
    return common.run_main(lambda: _main(argv))
