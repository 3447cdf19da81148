"""Beyond I2S (docs/beyond.md): the staged learners' pictures, and the head to head as one resumable plan.

`draw_stages` is what train.py draws for a learner whose BC changes during a run:
figure_<name>.png (one row per stage: what the stage's weights emphasise,
`torchbc.analysis.stages`) and the same picture in TensorBoard (tb/<name>).

`plan(...)` lists the steps of the head to head: one training per source that records
lineages and fits I2S, XS and the staged learners, then one evaluation per target of
`HEAD_TO_HEAD` on the same test tasks (paired). `torchbc beyond run` carries
them out; every step is a train.py / evaluate.py run in its own folder, so the command
continues where it stopped when it is run again.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

from torchbc.experiment.methods import PAPER_SOURCES
from torchbc.fileio import write_atomic
from torchbc.maze import get_domain

LEARNERS = ("i2s", "xs", "schedule", "stepping")
"""What each training of the head to head fits."""

HEAD_TO_HEAD = ("ns_spirit", "ns_spirit_i2s", "ns_spirit_schedule", "ns_spirit_stepping")
"""The methods compared on every target: the two references (issue 32) and the new learners."""

TRAIN_RUNS = 2000
"""Source runs per source (as the settling experiment's trainings: ≈ 1,780 Complex lineages)."""


def draw_stages(est: Any, name: str, source: str, out: str) -> None:
    """figure_<name>.png and its TensorBoard image (tb/<name>, tag figures/stages) of a staged learner."""
    from torch.utils.tensorboard import SummaryWriter

    from torchbc.analysis.stages import stage_figure
    from torchbc.experiment.tblog import add_figure
    from torchbc.maze.render import save_figure

    fig = stage_figure(est.stages(), get_domain(source).n_sensors, title=f"{name}: the stages learned on {source}")
    write_atomic(os.path.join(out, f"figure_{name}.png"), lambda f: save_figure(fig, f, "png"), binary=True)
    writer = SummaryWriter(os.path.join(out, "tb", name))
    try:
        add_figure(writer, "figures/stages", fig)
    finally:
        writer.close()


@dataclass(frozen=True)
class Step:
    """One step of the head to head: `kind` "train" or "evaluate", its folder and its fresh arguments."""

    kind: str
    folder: str
    argv: tuple[str, ...]


def plan(
    out: str,
    targets: "tuple[str, ...]" = tuple(PAPER_SOURCES),
    tasks: int = 1000,
    train_runs: int = TRAIN_RUNS,
    max_evals: "int | None" = None,
    extra: "tuple[str, ...]" = (),
) -> list[Step]:
    """The trainings (train_<source>) and evaluations (<target>) under `out`, in the order they run.

    extra: arguments every step gets (device, DNN flags). Evaluations use the paper's pairing
    (design §8): each target's methods learned on its paper sources.
    """
    sources = sorted({s for t in targets for s in PAPER_SOURCES[t]})
    steps, folder = [], {}
    for src in sources:
        folder[src] = os.path.join(out, f"train_{src}")
        argv = ("--source", src, "--runs", str(train_runs), "--learners", ",".join(LEARNERS), *extra)
        steps.append(Step("train", folder[src], argv))
    for t in targets:
        argv = ("--target", t, "--bcs", *[folder[s] for s in PAPER_SOURCES[t]], "--pairing", "paper")
        argv += ("--methods", ",".join(HEAD_TO_HEAD), "--tasks", str(tasks), *extra)
        argv += ("--max-evals", str(max_evals)) if max_evals else ()
        steps.append(Step("evaluate", os.path.join(out, t), argv))
    return steps
