"""`torchbc train`: learn BCs from novelty-search runs on a source domain (design §7-8).

Runs novelty search with SPIRIT on source tasks (the training seed range, never
used for testing), keeps the first and the successful behaviour of every run
that succeeds (the sets I and S), fits every learner on them, and writes the
learned BCs with the data, tables, figures and TensorBoard logs into --out.
Progress is checkpointed after each batch of runs; `--resume` continues an
interrupted training without losing or repeating a source run.
"""

from __future__ import annotations

from torchbc.cli import common
from torchbc.experiment import train
from torchbc.experiment.resources import estimate
from torchbc.experiment.settings import TrainConfig
from torchbc.learners.registry import default_learners
from torchbc.maze import DOMAINS


def build_parser() -> common.Parser:
    p = common.Parser(
        prog="torchbc train",
        description=__doc__.split("\n\n")[0],
        epilog="Outputs in --out: dataset.npz (I and S), bcs/<learner>.safetensors, runs.csv, summary.json, "
        "figure4.png, figure5.png, tb/ (TensorBoard), config.toml (the settings used). "
        "Domains: " + ", ".join(DOMAINS) + ".",
    )
    common.add_setting(p, "--source", TrainConfig, "source", "source domain (default: the config's, else complex)")
    common.add_setting(
        p,
        "--runs",
        TrainConfig,
        "runs",
        f"number of source runs (default {TrainConfig.__dataclass_fields__['runs'].default}; the paper gathered "
        "20,649 behaviours on complex, I and S together: configs/train_complex.toml)",
    )
    common.add_setting(
        p,
        "--seed",
        TrainConfig,
        "seed",
        "experiment seed: each run's random stream comes from (seed, task seed); default 0",
    )
    common.add_setting(
        p,
        "--first-task",
        TrainConfig,
        "first_task",
        "offset of the first source task in the training seed range (default 0)",
        metavar="K",
    )
    common.add_setting(
        p,
        "--learners",
        TrainConfig,
        "learners.names",
        f"learners to fit, space- or comma-separated (default: {' '.join(default_learners())})",
        metavar="NAME",
    )
    common.add_setting(
        p,
        "--batch-runs",
        TrainConfig,
        "batch_runs",
        "source runs searched together; a checkpoint follows each batch (default 64)",
    )
    common.add_run_flags(
        p, TrainConfig, out="runs/train_<source>, where torchbc evaluate looks for learned BCs", what="training"
    )
    return p


def _main(argv: "list[str] | None") -> int:
    from torchbc.experiment.config import load_config

    args = build_parser().parse_args(argv)
    overrides = common.setting_overrides(args)
    if args.out is None:  # runs/train_<source> of the source the flags and config give
        args.out = train.default_out(load_config(TrainConfig, args.config, overrides).source)
    cfg = common.resolve_settings(TrainConfig, args, overrides, train.NOT_RESULTS, train.CONFIG)
    common.apply_threads(args.threads)
    need = estimate([cfg.source], cfg.search, cfg.batch_runs * train.SHARD_BATCHES, cfg.runs)  # a shard's mazes
    return common.run_with_executor(
        cfg.ray,
        args.device,
        need,
        lambda executor: train.run_training(cfg, args.out, executor, resume=args.resume, quiet=args.quiet),
        workers=args.workers,
    )


def main(argv: "list[str] | None" = None) -> int:
    return common.run_main(lambda: _main(argv))
