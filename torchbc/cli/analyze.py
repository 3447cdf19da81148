"""`torchbc analyze`: analyses of finished results.

    torchbc analyze i2s-vs-spirit [--bcs results/paper/train_complex] [--tasks 16] [--out FILE.json]

why novelty search with I2S-weighted SPIRIT performs like plain SPIRIT: selection overlap
of the two BCs on the same populations, what I2S up-weights, and λ (torchbc.analysis.i2s_vs_spirit);

    torchbc analyze discordant [--eval results/paper] [--targets complex complex_open ...]

I2S against SPIRIT on the paired outcomes of a finished evaluation, by maze complexity
(torchbc.analysis.discordant).
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path

from torchbc.cli.common import Parser, run_main
from torchbc.errors import UsageError, check_int_range
from torchbc.fileio import write_atomic

BCS = "results/paper/train_complex"  # the committed BC set (the replication's)
EVAL = "results/paper"  # the committed evaluation
DRIVERS = ("spirit", "i2s", "i2s_lam1", "i2s_lam10", "i2s_shuffled")
DNN_CHOICES = ("source", "pre0.2", "0.2", "current")


def dnn_of(choice: str, bcs: str):
    """(DNNConfig, name) of --dnn `choice`: `source` is the DNN the --bcs folder was trained with."""
    from torchbc.cli.common import saved_settings
    from torchbc.core.controllers import DNN_0_2, LEGACY_DNN, DNNConfig

    if choice == "source":
        path = os.path.join(bcs, "config.toml")
        if not os.path.isfile(path):
            raise UsageError(f"--bcs {bcs!r} has no config.toml (its DNN); allowed: --dnn pre0.2, 0.2, current")
        dnn = saved_settings(path)["dnn"]
        for name, known in (("pre0.2", LEGACY_DNN), ("0.2", DNN_0_2)):
            if all(dnn.get(k) == v for k, v in known.items()):
                return DNNConfig(**dnn), f"source ({name})"
        return DNNConfig(**dnn), "source"
    return {"pre0.2": DNNConfig(**LEGACY_DNN), "0.2": DNNConfig(**DNN_0_2), "current": DNNConfig()}[choice], choice


def i2s_vs_spirit(args) -> int:
    import torch

    from torchbc.analysis.i2s_vs_spirit import study
    from torchbc.experiment.evaluate import load_bc_folder
    from torchbc.experiment.tasks import TEST
    from torchbc.maze import get_domain

    check_int_range("--tasks", args.tasks, 1, None)
    check_int_range("--first-task", args.first_task, 0, None)
    check_int_range("--generations", args.generations, 1, 10_000)
    check_int_range("--seed", args.seed, 0, 2**63 - 1)
    seeds = list(TEST.seeds(args.first_task, args.tasks))
    folder = load_bc_folder(args.bcs)
    if "i2s" not in folder.learners:
        raise UsageError(f"--bcs {args.bcs!r} holds no learned I2S (bcs/i2s.safetensors); it has: "
                         f"{', '.join(folder.learners)}")  # fmt: skip
    if not os.path.isfile(os.path.join(args.bcs, "dataset.npz")):
        raise UsageError(f"--bcs {args.bcs!r} has no dataset.npz (the I and S the learners were fitted on)")
    for d in args.domains:
        if get_domain(d).n_states != folder.n_states:
            raise UsageError(
                f"--domains {d!r} has {get_domain(d).n_sensors} sensors, but --bcs {args.bcs!r} was learned on "
                f"{folder.source!r} ({get_domain(folder.source).n_sensors}); allowed: domains with as many sensors"
            )
    out = args.out
    if os.path.isdir(out):
        raise UsageError(f"--out {out!r} is a folder; allowed: a .json file path (the .md is written beside it)")
    dnn, dnn_name = dnn_of(args.dnn, args.bcs)
    torch.set_num_threads(1)
    report, text = study(args.bcs, seeds, args.domains, args.drivers, args.generations, dnn, dnn_name, args.seed)
    print(text)
    os.makedirs(os.path.dirname(os.path.abspath(out)), exist_ok=True)
    write_atomic(out, lambda f: json.dump(report, f, indent=1))
    write_atomic(os.path.splitext(out)[0] + ".md", lambda f: f.write(text))
    print(f"wrote {out} ({report['settings']['seconds']} s)")
    return 0


def discordant(args) -> int:
    from torchbc.analysis.discordant import report

    if not os.path.isdir(args.eval):
        raise UsageError(f"--eval {args.eval!r} is not a folder; allowed: a finished evaluation folder")
    for t in args.targets:
        print("\n".join(report(Path(args.eval), t)))
    return 0


def build_parser() -> Parser:
    from torchbc.analysis.discordant import TARGETS
    from torchbc.maze import DOMAINS

    p = Parser(prog="torchbc analyze", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", metavar="ANALYSIS", required=True, parser_class=Parser)
    fmt = {"formatter_class": argparse.ArgumentDefaultsHelpFormatter}
    a = sub.add_parser(
        "i2s-vs-spirit",
        help="selection overlap of I2S and SPIRIT on the same populations; what I2S weights",
        description="Why does novelty search with I2S-weighted SPIRIT perform like plain SPIRIT? Searches on test "
        "tasks driven by each --drivers BC, every population scored under every probe BC; then what the learned "
        "I2S weights. Writes --out (JSON) and the same name with .md.",
        **fmt,
    )
    a.add_argument("--bcs", default=BCS, metavar="DIR", help="a torchbc train output with dataset.npz and bcs/i2s")
    a.add_argument("--first-task", type=int, default=0, metavar="K", help="first test task (offset in the test range)")
    a.add_argument("--tasks", type=int, default=16, metavar="N", help="test tasks")
    a.add_argument("--generations", type=int, default=30, help="generations per run (fewer if it succeeds)")
    a.add_argument("--seed", type=int, default=0, help="experiment seed of the runs' random streams")
    a.add_argument(
        "--domains",
        nargs="+",
        default=["complex", "complex_open"],
        choices=list(DOMAINS),
        metavar="D",
        help="target domains (10-sensor ones for Complex-trained BCs)",
    )
    a.add_argument(
        "--drivers",
        nargs="+",
        default=["spirit", "i2s"],
        choices=DRIVERS,
        metavar="BC",
        help="BCs that drive the searches: " + " ".join(DRIVERS),
    )
    a.add_argument(
        "--dnn",
        choices=DNN_CHOICES,
        default="source",
        help="DNN of the searches: source (the one --bcs was trained with, from its config.toml), pre0.2 (torchbc "
        "0.1's), 0.2 (torchbc 0.2's), current (today's defaults)",
    )
    a.add_argument("--out", default="runs/analysis/i2s_vs_spirit.json", metavar="FILE", help="JSON report path")
    a.set_defaults(func=i2s_vs_spirit)
    d = sub.add_parser(
        "discordant",
        help="I2S vs SPIRIT on a finished evaluation's paired outcomes, by maze complexity",
        description="Where does I2S gain or lose against SPIRIT? Per closed-maze target, the test tasks in thirds "
        "by maze complexity: solved % and McNemar's exact test on the discordant tasks, then a Mann-Whitney test "
        "of the complexity of the tasks only one of them solves. Exploratory (uncorrected p-values); prints "
        "Markdown, writes nothing.",
        **fmt,
    )
    d.add_argument("--eval", default=EVAL, metavar="DIR", help="a finished evaluation holding <target>/per_task.csv")
    d.add_argument(
        "--targets",
        nargs="+",
        default=list(TARGETS),
        choices=list(TARGETS),
        metavar="T",
        help="targets: " + " ".join(TARGETS),
    )
    d.set_defaults(func=discordant)
    return p


def main(argv: "list[str] | None" = None) -> int:
    def body() -> int:
        args = build_parser().parse_args(argv)
        return args.func(args)

    return run_main(body)
