"""`torchbc diagnose`: is a BC any good? Short searches with every BC, watched generation by generation.

Every method torchbc evaluate would run on each target (the same --bcs folders and
labels) searches held-out test tasks with a short budget (default 32 tasks from
test offset 500,000, 2,000 evaluations), and each method gets: coverage (distinct
final cells and poses of all evaluated individuals, and of the novelty archive),
neighbourhood preservation (BC neighbours vs final-position neighbours, beside
chance), the rank correlation of novelty with fitness, and archive uniformity.
With --reference (a finished evaluation, e.g. results/paper) each diagnostic is
rank-correlated with the BCs' Figure 6 ranking there. A target's outputs are
written when it finishes; --resume skips the finished targets.
"""

from __future__ import annotations

import sys
from typing import Any

from torchbc.cli import common
from torchbc.cli.evaluate import check_bcs_serve
from torchbc.experiment import diagnose, evaluate
from torchbc.experiment.diagnose import DiagnoseConfig
from torchbc.experiment.methods import method_names
from torchbc.maze import DOMAINS


def build_parser() -> common.Parser:
    p = common.Parser(
        prog="torchbc diagnose",
        description=__doc__.split("\n\n")[0],
        epilog="Outputs in --out: <target>/ (per_task.csv, per_generation.csv, coverage.csv, coverage.png, "
        "coverage_maps.png, diagnostics.png, per_generation.png, summary.json, tb/) per target; summary.json over "
        "all, and with --reference rank_correlation.md and rank_correlation.png. Methods: "
        + ", ".join(method_names())
        + ". "
        "Domains: " + ", ".join(DOMAINS) + ".",
    )
    common.add_setting(p, "--target", DiagnoseConfig, "targets", "target domain(s) (default simple_open)")
    common.add_setting(
        p,
        "--bcs",
        DiagnoseConfig,
        "bcs",
        "`torchbc train` output folder(s) holding learned BCs (default: the finished runs/train_<source> of the "
        "paper's sources, as torchbc evaluate)",
        metavar="DIR",
    )
    common.add_setting(p, "--methods", DiagnoseConfig, "methods", "methods (default: all the BCs allow)")
    common.add_setting(
        p,
        "--first-task",
        DiagnoseConfig,
        "first_test",
        "offset of the first task in the test seed range (default 500,000: clear of evaluations' tasks; the "
        "config key is first_test)",
        metavar="K",
    )
    common.add_setting(
        p, "--tasks", DiagnoseConfig, "tasks", "diagnostic test tasks per target (default 32)", metavar="N"
    )
    common.add_setting(
        p,
        "--pairing",
        DiagnoseConfig,
        "pairing",
        "which BC folders serve a target (as torchbc evaluate; default paper)",
        choices=("compatible", "paper"),
    )
    common.add_setting(
        p, "--max-evals", DiagnoseConfig, "search.max_evals", "evaluation budget per run (default 2,000)", type=int
    )
    common.add_setting(p, "--seed", DiagnoseConfig, "seed", "experiment seed (as torchbc evaluate)")
    common.add_setting(p, "--batch-runs", DiagnoseConfig, "batch_runs", "runs searched together (default 64)")
    p.add_argument(
        "--reference",
        metavar="DIR",
        help="a finished `torchbc evaluate` output (one target's folder, or one holding <target>/ such as "
        "results/paper): rank-correlate each diagnostic with its solved %% over the BCs",
    )
    p.add_argument(
        "--stream",
        metavar="DIR",
        help="instead: the drift of a task stream's BC (torchbc stream's --out) between successive "
        "updates, replayed from its checkpoint; writes drift.csv, drift.png, summary.json, tb/ in --out",
    )
    common.add_run_flags(p, DiagnoseConfig, out="runs/diagnose", what="diagnosis", ray=False)
    return p


def _main(argv: "list[str] | None") -> int:
    from dataclasses import replace

    from torchbc.cli.common import pick_device, prepare_out
    from torchbc.experiment.config import dump_toml
    from torchbc.fileio import write_atomic

    args = build_parser().parse_args(argv)
    if args.stream is not None:
        return _drift(args)
    overrides: dict[str, Any] = common.setting_overrides(args)
    if args.out is None:
        args.out = "runs/diagnose"
    cfg = common.resolve_settings(DiagnoseConfig, args, overrides, diagnose.NOT_RESULTS, diagnose.CONFIG)
    common.apply_threads(args.threads)
    device = pick_device(args.device)
    if not cfg.bcs and not args.resume:
        folders, notice = evaluate.find_trained_bcs(cfg)
        cfg = replace(cfg, bcs=tuple(f.path for f in folders))
        if notice and not args.quiet:
            print(notice, file=sys.stderr)
        named = False
    else:
        folders = [evaluate.load_bc_folder(p) for p in cfg.bcs]
        named = not args.resume  # BC folders the user named (a resume keeps its own)
    plans = {t: evaluate.plan_methods(cfg, t, folders) for t in cfg.targets}
    if named:
        check_bcs_serve(cfg, folders, plans)
    if args.reference:  # every check of --reference before anything runs
        for t in cfg.targets:
            diagnose.reference_solved(args.reference, t)
    prepare_out(args.out, args.resume, diagnose.CONFIG)
    write_atomic(f"{args.out}/{diagnose.CONFIG}", lambda f: f.write(dump_toml(cfg)))
    extra = {"settings": diagnose.settings_dict(cfg), "bc_files": evaluate.bc_files(cfg), "versions": common.versions()}
    summary = diagnose.run_diagnosis(cfg, plans, args.out, device, args.reference, args.quiet, extra)
    if not args.quiet:
        print(diagnose.summary_text(summary), end="")
    return 0


def no_update_reason(stream: str) -> "str | None":
    """Why the task stream in folder `stream` has no update to measure drift over (None if it has one):
    read from its stream.csv (a row per wave: tasks done, whether the learner was updated after it),
    config.toml (wave, update_every) and per_task.csv (which stream runs solved their task)."""
    import csv
    import os

    from torchbc.experiment.config import load_toml
    from torchbc.fileio import read_csv

    path = os.path.join(stream, "stream.csv")
    if not os.path.isfile(path):
        return "the stream has finished no wave yet (no stream.csv)"
    head = ("tasks_done", "updated_after")
    with open(path, encoding="utf-8") as f:
        header = f.readline().strip().split(",")
    if not set(head) <= set(header):
        return None
    rows = read_csv(path, header, "stream.csv")
    cfg = load_toml(os.path.join(stream, "config.toml"))
    every = int(cfg.get("update_every") or 0) or int(cfg.get("wave", 64))
    done = int(rows[-1]["tasks_done"]) if rows else 0
    if any(r["updated_after"] == "1" for r in rows):
        return None
    if done < every:
        return f"its learner updates every {every} tasks and the stream has done {done}"
    tasks = os.path.join(stream, "per_task.csv")
    if os.path.isfile(tasks):
        with open(tasks, encoding="utf-8") as f:
            solved = [r for r in csv.DictReader(f) if r.get("method") == "stream" and r.get("solved") == "1"]
        if not solved:
            return f"no 'stream' run solved its task in the {done} tasks done, so no update fed the learner anything"
    return None


def _drift(args: Any) -> int:
    from torchbc.cli.common import pick_device, prepare_out

    if args.out is None:
        args.out = "runs/diagnose_drift"
    common.apply_threads(args.threads)
    device = pick_device(args.device)
    diagnose.check_stream_folder(args.stream)  # before anything is written
    why = no_update_reason(args.stream)
    prepare_out(args.out, args.resume, diagnose.SUMMARY)
    extra = {"versions": common.versions(), **({"no_updates_because": why} if why else {})}
    s = diagnose.write_drift(args.stream, args.out, device, 15, extra)
    if not args.quiet:
        nd = s["neighbour_drift"]
        because = f" ({why})" if s["updates"] == 0 and why else ""
        print(
            f"{s['stream']}: {s['updates']} updates over {s['tasks']} tasks{because}; neighbour drift first "
            f"{nd['first']}, last {nd['last']}; replayed learner equals the stream's: {s['replay_equal']}"
        )
    return 0


def main(argv: "list[str] | None" = None) -> int:
    return common.run_main(lambda: _main(argv))
