"""`torchbc stream`: a stream of test tasks whose learned BC keeps learning (issue 15, design §7.5).

Test tasks are solved in waves; on each wave novelty search with the BC learned
so far (`stream`), plain SPIRIT (`spirit`) and, with --bcs, the `torchbc train` learner
never updated (`frozen`) run on the same tasks, and then the stream's learner is
updated with `partial_fit` on the wave's I and S (first and successful
behaviour of every solved `stream` run). A checkpoint follows every wave;
`--resume` continues an interrupted stream, or extends a finished one with a
larger --tasks, with the same results as an uninterrupted run.
"""

from __future__ import annotations

from torchbc.cli import common
from torchbc.errors import UsageError
from torchbc.experiment import stream
from torchbc.experiment.resources import estimate
from torchbc.experiment.stream import StreamConfig
from torchbc.learners import LEARNERS
from torchbc.maze import DOMAINS


def build_parser() -> common.Parser:
    p = common.Parser(
        prog="torchbc stream",
        description=__doc__.split("\n\n")[0],
        epilog="Outputs in --out: per_task.csv, stream.csv, curves.csv, stream.png, summary.json, "
        "bcs/<learner>.safetensors (the stream learner, with its running statistics), stream_dataset.npz (the "
        "stream runs' I and S), tb/ (TensorBoard), config.toml, checkpoint.npz (the state a --resume extends). "
        "Domains: " + ", ".join(DOMAINS) + ". Learners: " + ", ".join(LEARNERS) + ".",
    )
    common.add_setting(
        p, "--domain", StreamConfig, "target", "domain of the test tasks (default complex_open)", metavar="DOMAIN"
    )
    common.add_setting(p, "--tasks", StreamConfig, "tasks", "test tasks in the stream (default 2000)")
    p.add_argument(
        "--learners",
        nargs="+",
        metavar="NAME",
        help="the learner the stream learns (one name, as train's --learners takes): "
        + ", ".join(LEARNERS)
        + " (default i2s; settings in [learners.<name>]; the config key is learner)",
    )
    common.add_setting(
        p,
        "--bcs",
        StreamConfig,
        "bcs",
        "a `torchbc train` output folder: the stream starts from its learner (statistics from its dataset.npz) and the "
        "'frozen' method searches with that learner unchanged (default: start from scratch, no 'frozen')",
        metavar="DIR",
    )
    common.add_setting(p, "--wave", StreamConfig, "wave", "tasks per wave (default 64)")
    common.add_setting(
        p,
        "--update-every",
        StreamConfig,
        "update_every",
        "update the learner after every N tasks, a multiple of --wave (default: after every wave)",
        metavar="N",
    )
    common.add_setting(
        p,
        "--first-task",
        StreamConfig,
        "first_test",
        "offset of the first task in the test seed range (default 0; the config key is first_test)",
        metavar="K",
    )
    common.add_setting(
        p, "--window", StreamConfig, "window", "tasks in the moving window of the solved-vs-task curve (default 200)"
    )
    common.add_setting(
        p, "--segments", StreamConfig, "segments", "parts of the stream reported separately (default 4: quarters)"
    )
    common.add_setting(
        p, "--max-evals", StreamConfig, "search.max_evals", "evaluation budget per run (default 10,000)", type=int
    )
    common.add_setting(
        p, "--seed", StreamConfig, "seed", "experiment seed: each run's random stream comes from (seed, task seed)"
    )
    common.add_setting(
        p, "--batch-runs", StreamConfig, "batch_runs", "runs searched together within a wave (default 64)"
    )
    common.add_run_flags(p, StreamConfig, out="runs/stream_<domain>_<learner>", what="stream")
    return p


def learner_override(names: "list[str] | None") -> dict:
    """--learners NAME as the setting `learner` (a stream learns one BC; names may be comma-separated)."""
    if names is None:
        return {}
    names = [x.strip() for item in names for x in item.split(",") if x.strip()]
    if len(names) != 1:
        raise UsageError(
            f"--learners {' '.join(names) or repr('')}: a stream learns one learner; allowed: one of "
            + ", ".join(LEARNERS)
        )
    return {"learner": names[0]}


def _main(argv: "list[str] | None") -> int:
    from torchbc.experiment.config import load_config

    args = build_parser().parse_args(argv)
    overrides = {**common.setting_overrides(args), **learner_override(args.learners)}
    if args.out is None:
        args.out = stream.default_out(load_config(StreamConfig, args.config, overrides))
    cfg = common.resolve_settings(StreamConfig, args, overrides, stream.NOT_RESULTS, stream.CONFIG)
    common.apply_threads(args.threads)
    start = stream.load_start(cfg)  # every check of --bcs before anything is written
    need = estimate([cfg.target], cfg.search, cfg.batch_runs, cfg.wave * len(cfg.methods()))
    return common.run_with_executor(
        cfg.ray,
        args.device,
        need,
        lambda executor: stream.run_stream(cfg, args.out, executor, start, resume=args.resume, quiet=args.quiet),
        workers=args.workers,
    )


def main(argv: "list[str] | None" = None) -> int:
    return common.run_main(lambda: _main(argv))
