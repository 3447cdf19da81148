"""`python train.py`: learn BCs from novelty-search runs on a source domain (design §7-8).

Runs novelty search with SPIRIT on source tasks (the training seed range, never
used for testing), keeps the first and the successful behaviour of every run
that succeeds (the sets I and S), fits every learner on them, and writes the
learned BCs with the data, tables, figures and TensorBoard logs into --out.
Progress is checkpointed after each batch of runs; `--resume` continues an
interrupted training without losing or repeating a source run.
"""

from __future__ import annotations

import sys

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
from torchbc.experiment.distributed import make_executor
from torchbc.experiment.resources import estimate
from torchbc.experiment.settings import TrainConfig
from torchbc.experiment.train import CONFIG, NOT_RESULTS, run_training
from torchbc.learners import LEARNERS
from torchbc.maze import DOMAINS


def build_parser() -> Parser:
    p = Parser(
        prog="train.py",
        description=__doc__.split("\n\n")[0],
        epilog="Outputs in --out: dataset.npz (I and S), bcs/<learner>.safetensors, runs.csv, summary.json, "
        "figure4.png, figure5.png, tb/ (TensorBoard), config.toml (the settings used). "
        "Domains: " + ", ".join(DOMAINS) + ".",
    )
    add_setting(p, "--source", TrainConfig, "source", "source domain (default: the config's, else complex)")
    add_setting(p, "--runs", TrainConfig, "runs", "number of source runs (default 200; the paper used about 10,400 on complex)")
    p.add_argument("--out", default="runs/train", help="output folder; must be new or empty unless --resume (default runs/train)")
    p.add_argument("--config", help="a TOML settings file (e.g. configs/paper.toml); flags override it")
    p.add_argument("--device", default="cpu", help="torch device for search and autoencoder training: cpu, cuda, cuda:N")
    add_setting(p, "--seed", TrainConfig, "seed", "experiment seed: each run's random stream comes from (seed, task seed); default 0")
    add_setting(p, "--first-task", TrainConfig, "first_task", "offset of the first source task in the training seed range (default 0)")
    add_setting(p, "--learners", TrainConfig, "learners.names",
                f"learners to fit, space- or comma-separated (default: {' '.join(n for n, e in LEARNERS.items() if e.default)})")
    add_setting(p, "--batch-runs", TrainConfig, "batch_runs", "source runs searched together; a checkpoint follows each batch (default 64)")
    p.add_argument("--resume", action="store_true", help="continue the interrupted training in --out with its saved settings")
    add_ray_flag(p, TrainConfig)
    add_threads_flag(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def _main(argv: "list[str] | None") -> int:
    args = build_parser().parse_args(argv)
    cfg = resolve_settings(TrainConfig, args, setting_overrides(args), NOT_RESULTS, CONFIG)
    apply_threads(args.threads)
    need = estimate([cfg.source], cfg.search, cfg.batch_runs, cfg.runs)
    executor = make_executor(cfg.ray, args.device, need)  # before any output: bad device, cluster or memory fail here
    try:
        return run_training(cfg, args.out, executor, resume=args.resume, quiet=args.quiet)
    finally:
        executor.close()


def main(argv: "list[str] | None" = None) -> int:
    return run_main(lambda: _main(argv))


if __name__ == "__main__":
    sys.exit(main())
