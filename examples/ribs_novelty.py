"""Novelty search and MAP-Elites with pyribs on torchbc mazes: `python examples/ribs_novelty.py`.

Needs the ribs extra (`pip install -e '.[ribs]'`). On each test task it runs novelty
search (a ProximityArchive and CMA-ES emitters ranked by novelty) with the measures
of each --methods entry: the method names of `torchbc evaluate` (ns_spirit and
ns_xy, and the learned BCs of --bcs: ns_spirit_i2s, ns_spirit_xs, ns_autoencoder;
SPIRIT and I2S/XS-weighted SPIRIT are randomly projected to 32-d, an autoencoder
gives its 8-d code). Then the pyribs-only runs of --ribs-runs: `online`, novelty
search with an autoencoder learned on the fly (refitted on the archive every 20
iterations); `random`, random measures (the control); `map_elites`, MAP-Elites
(CMA-ME) on a CVT archive over the --bcs autoencoder's code. It prints each
archive's size and when the maze was solved.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch

from torchbc.cli.common import Parser, run_main
from torchbc.errors import UsageError, check_int_range
from torchbc.experiment.methods import get_method, method_names
from torchbc.experiment.tasks import TEST

BCS = "results/paper/train_complex"  # the committed BC set (the replication's)
BASELINES = {"ns_spirit": "spirit", "ns_xy": "xy"}  # registry method -> the measures pyribs uses for it
RIBS_RUNS = {
    "online": "ribs:autoencoder_online",  # an autoencoder learned during the search, fresh on each task
    "random": "ribs:random",  # random measures: the control
    "map_elites": "ribs:map_elites",  # MAP-Elites over the --bcs autoencoder's code
}


def build_parser() -> Parser:
    p = Parser(
        prog="python examples/ribs_novelty.py",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("--domain", default="simple", help="a domain with the sensors of the --bcs source")
    p.add_argument("--first-task", type=int, default=0, metavar="K", help="first test task (offset in the test range)")
    p.add_argument("--tasks", type=int, default=3, metavar="N", help="how many test tasks")
    p.add_argument("--max-evals", type=int, default=2000, help="evaluation budget of each search")
    p.add_argument("--bcs", default=BCS, metavar="DIR", help="a torchbc train output folder")
    p.add_argument(
        "--methods",
        nargs="+",
        default=["ns_spirit", "ns_spirit_i2s", "ns_autoencoder"],
        metavar="NAME",
        help="novelty-search methods by their torchbc evaluate names: " + ", ".join(supported()),
    )
    p.add_argument(
        "--ribs-runs",
        nargs="*",
        default=list(RIBS_RUNS),
        choices=list(RIBS_RUNS),
        metavar="RUN",
        help="pyribs-only runs after the methods: " + ", ".join(RIBS_RUNS) + " (none: give the flag alone)",
    )
    return p


def supported() -> list[str]:
    """The registry's methods this example runs: the baselines pyribs has measures for, and the learned BCs."""
    return [m for m in method_names() if m in BASELINES or get_method(m).learner is not None]


def measures_of(method: str, folder) -> object:
    """What MazeTask takes as measures for registry method `method` (a name, or the folder's learner)."""
    if method in BASELINES:
        return BASELINES[method]
    learner = get_method(method).learner
    if learner not in folder.learners:
        raise UsageError(
            f"--methods {method}: --bcs {folder.path!r} has no learned {learner}; it has: {', '.join(folder.learners)}"
        )
    return folder.learners[learner]


def run_all(args) -> int:
    try:
        from torchbc.ribs import (
            AutoencoderCode,
            MazeTask,
            calibrate_threshold,
            cvt_archive,
            es_emitters,
            measure_ranges,
            novelty_archive,
            run,
            scheduler,
        )
    except ImportError as e:
        raise UsageError(f"this example needs pyribs ({e}); allowed: pip install -e '.[ribs]'") from None
    from torchbc.experiment.evaluate import load_bc_folder
    from torchbc.maze import get_domain

    check_int_range("--tasks", args.tasks, 1, None)
    check_int_range("--max-evals", args.max_evals, 1, None)
    seeds = TEST.seeds(args.first_task, args.tasks)
    domain = get_domain(args.domain)
    folder = load_bc_folder(args.bcs)
    if domain.n_states != folder.n_states:
        raise UsageError(
            f"--domain {args.domain!r} has {domain.n_sensors} sensors, but --bcs {args.bcs!r} was learned on "
            f"{folder.source!r} ({get_domain(folder.source).n_sensors}); allowed: a domain with as many sensors"
        )
    methods = [x.strip() for item in args.methods for x in item.split(",") if x.strip()]
    for m in methods:
        if m not in supported():
            get_method(m)  # an unknown name: the registry's own error, listing every method
            raise UsageError(f"--methods {m}: not a novelty-search method here; allowed: {', '.join(supported())}")
    for m in methods:
        measures_of(m, folder)  # every check before the first search
    runs = {m: (lambda m=m: measures_of(m, folder)) for m in methods}
    if "online" in args.ribs_runs:
        runs[RIBS_RUNS["online"]] = lambda: AutoencoderCode(epochs=20, hidden=(64,))  # a fresh one per task
    if "random" in args.ribs_runs:
        runs[RIBS_RUNS["random"]] = lambda: "random"
    if "map_elites" in args.ribs_runs:
        runs[RIBS_RUNS["map_elites"]] = lambda: measures_of("ns_autoencoder", folder)
    torch.set_num_threads(1)  # batches of 36 controllers: one thread is fastest
    for seed in seeds:
        for name, measures in runs.items():
            task = MazeTask.from_domain(args.domain, seed, measures=measures())
            random_controllers = np.random.default_rng(0).normal(size=(200, task.n_params))
            online = name == RIBS_RUNS["online"]
            if online:  # fit on 200 random controllers' behaviours before the search starts
                task.fit_measures(random_controllers)
            if name == RIBS_RUNS["map_elites"]:
                ranges = measure_ranges(task.evaluate(random_controllers).measures)
                archive = cvt_archive(task, ranges, cells=256)
                emitters = es_emitters(archive, ranker="2imp")
            else:
                archive = novelty_archive(task, calibrate_threshold(task), seed=0)
                emitters = es_emitters(archive, ranker="nov")
            log = run(scheduler(archive, emitters), task, args.max_evals, refit_every=20 if online else 0)
            outcome = f"solved after {log.evaluations} evaluations" if log.solved else "unsolved"
            size, best = log.archive_size, log.best_objective
            print(f"{args.domain}#{seed} {name:24s} archive {size:5d}  best {best:5.1f}  {outcome}", flush=True)
    return 0


def main(argv: "list[str] | None" = None) -> int:
    return run_main(lambda: run_all(build_parser().parse_args(argv)))


if __name__ == "__main__":
    sys.exit(main())
