"""Novelty search and MAP-Elites with pyribs on torchbc mazes: `python examples/ribs_novelty.py`.

Needs the ribs extra (`pip install -e '.[ribs]'`). On each test task it runs
novelty search (a ProximityArchive and CMA-ES emitters ranked by novelty) with
SPIRIT and I2S-weighted SPIRIT (both randomly projected to 32-d), the 8-d code
of the autoencoder in --bcs, an autoencoder learned on the fly (refitted on the
archive every 20 iterations) and random measures (the control), then
MAP-Elites (CMA-ME) on a CVT archive over the --bcs autoencoder's code. It
prints each archive's size and when the maze was solved.
"""

from __future__ import annotations

import argparse
import os

import numpy as np
import torch

from torchbc.learners import load_learner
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


def main(argv: "list[str] | None" = None) -> None:
    ap = argparse.ArgumentParser(description="novelty search and MAP-Elites with pyribs on torchbc mazes")
    ap.add_argument("--domain", default="simple", help="a 10-sensor domain (the BCs were learned on complex)")
    ap.add_argument("--tasks", type=int, default=3, help="how many test tasks (seeds 1,000,000 and up)")
    ap.add_argument("--max-evals", type=int, default=2000, help="evaluation budget of each search")
    ap.add_argument("--bcs", default="results/train_complex", help="a train.py output folder")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)  # batches of 36 controllers: one thread is fastest
    bcs = {n: load_learner(os.path.join(args.bcs, "bcs", f"{n}.safetensors")) for n in ("i2s", "autoencoder")}
    methods = {
        "ns_spirit": lambda: "spirit",
        "ns_i2s": lambda: bcs["i2s"],
        "ns_autoencoder": lambda: bcs["autoencoder"],
        "ns_autoencoder_online": lambda: AutoencoderCode(epochs=20, hidden=(64,)),  # a fresh one per task
        "ns_random": lambda: "random",
        "map_elites_cvt": lambda: bcs["autoencoder"],
    }
    for seed in range(1_000_000, 1_000_000 + args.tasks):
        for name, measures in methods.items():
            task = MazeTask.from_domain(args.domain, seed, measures=measures())
            random_controllers = np.random.default_rng(0).normal(size=(200, task.n_params))
            online = name == "ns_autoencoder_online"
            if online:  # fit on 200 random controllers' behaviours before the search starts
                task.fit_measures(random_controllers)
            if name == "map_elites_cvt":
                ranges = measure_ranges(task.evaluate(random_controllers).measures)
                archive = cvt_archive(task, ranges, cells=256)
                emitters = es_emitters(archive, ranker="2imp")
            else:
                archive = novelty_archive(task, calibrate_threshold(task), seed=0)
                emitters = es_emitters(archive, ranker="nov")
            log = run(scheduler(archive, emitters), task, args.max_evals, refit_every=20 if online else 0)
            outcome = f"solved after {log.evaluations} evaluations" if log.solved else "unsolved"
            size, best = log.archive_size, log.best_objective
            print(f"{args.domain}#{seed} {name:22s} archive {size:5d}  best {best:5.1f}  {outcome}", flush=True)


if __name__ == "__main__":
    main()
