"""The observer of diagnostic searches (design §12): per run, the cells its evaluated individuals end in,
its novelty archive (as `Archive.add` records its additions), the BC's and the ground truth's neighbours,
and novelty against fitness; `METRICS`, the diagnostics of one run, follow from them."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from torchbc.analysis.diagnostics import (
    DistinctSet,
    cell_codes,
    mean_se,
    neighbourhood_preservation,
    spearman_rows,
    uniformity_cv,
)
from torchbc.core.run import Generation

# The diagnostics of one run, in per_task.csv order: (column, what, which way is better).
METRICS: tuple[tuple[str, str, int], ...] = (
    ("solved", "solved within the short budget (fraction)", +1),
    ("cells", "distinct final cells of the evaluated individuals", +1),
    ("poses", "distinct final poses (cell and heading)", +1),
    ("cells_per_1000", "distinct final cells per 1,000 evaluations used", +1),
    ("archive_cells", "distinct final cells of the novelty archive's members", +1),
    ("neighbours", "neighbourhood preservation: BC k-NN near in final position", +1),
    ("neighbours_excess", "neighbourhood preservation above chance", +1),
    ("novelty_progress", "Spearman(novelty, fitness) within a generation", +1),
    ("archive_cv", "archive uniformity: CV of nearest-neighbour distances (lower: more even)", -1),
)


@dataclass
class _Run:
    owner: int
    evals: int = 0
    coverage: list = field(default_factory=list)  # (evaluations, cells, poses) after each generation
    archive: list = field(default_factory=list)  # final-cell codes of the archive's members, in slot order
    neighbours: list = field(default_factory=list)
    chance: list = field(default_factory=list)
    progress: list = field(default_factory=list)
    archive_cv: float = float("nan")


class Collector:
    """The observer of one target's searches: per run (job key) coverage, archive and per-generation measures."""

    def __init__(self, k: int, map_tasks: "set | None" = None) -> None:
        self.k = k
        self.runs: dict[Any, _Run] = {}
        self.cells, self.poses = DistinctSet(), DistinctSet()
        self.map_tasks = map_tasks or set()
        self.visits: dict[Any, dict[int, int]] = {}  # key -> {cell code: individuals ending there}
        self.per_gen: dict[tuple[Any, int], list] = {}  # (group, run's generation) -> [(neighbours, chance, progress)]

    def __call__(self, g: Generation) -> None:
        search, cfg = g.search, g.search.config
        r, p = len(g.keys), cfg.pop_size
        for key in g.keys:
            if key not in self.runs:
                self.runs[key] = _Run(owner=len(self.runs))
        runs = [self.runs[key] for key in g.keys]
        evals = search.evaluations_now
        inc = torch.tensor([e - run.evals for e, run in zip(evals, runs)])
        counted = torch.arange(p)[None, :] < inc[:, None]  # [R, P]: the individuals this generation counted
        xy = g.episodes.final_xy.reshape(r, p, 2).cpu()
        cells = cell_codes(xy)
        poses = cell_codes(xy, g.episodes.final_heading.reshape(r, p).cpu())
        owner = torch.tensor([run.owner for run in runs])[:, None].expand(r, p)
        self.cells.add(owner[counted], cells[counted])
        self.poses.add(owner[counted], poses[counted])
        n_cells = self.cells.count([run.owner for run in runs])
        n_poses = self.poses.count([run.owner for run in runs])
        for j, (key, run) in enumerate(zip(g.keys, runs)):
            run.evals = evals[j]
            run.coverage.append((run.evals, n_cells[j], n_poses[j]))
            if key[1] in self.map_tasks:
                v = self.visits.setdefault(key, {})
                for c in cells[j][counted[j]].tolist():
                    v[c] = v.get(c, 0) + 1
        if g.features is None:  # no BC (fitness search): coverage only
            return
        d_bc = g.bc.distance(g.features, g.features)
        d_true = torch.cdist(xy.to(torch.float64), xy.to(torch.float64))
        nb, ch = neighbourhood_preservation(d_bc.cpu(), d_true, self.k)
        prog = spearman_rows(search.scores.cpu(), g.fitness.cpu())
        added, slots = (a.cpu() for a in search.archive.added)  # what this generation's Archive.add did
        for j, run in enumerate(runs):
            gen = len(run.neighbours)  # this run's own generation (runs of a method start at different times)
            self.per_gen.setdefault((g.group, gen), []).append((float(nb[j]), float(ch[j]), float(prog[j])))
            run.neighbours.append(float(nb[j]))
            run.chance.append(float(ch[j]))
            run.progress.append(float(prog[j]))
            # the archive's additions as Archive.add recorded them, in order: an append or a replacement
            for i, slot in zip(added[j].tolist(), slots[j].tolist()):
                if i >= p:
                    break
                if slot == len(run.archive):
                    run.archive.append(int(cells[j, i]))
                else:
                    run.archive[slot] = int(cells[j, i])
        for j in g.ended:
            members = search.archive.members(j)
            if members.shape[0] >= 3:
                runs[j].archive_cv = uniformity_cv(g.bc.distance(members[None], members[None])[0].cpu())

    def row(self, key: Any, max_evals: int, solved: bool) -> dict:
        """The diagnostics of one finished run (see METRICS)."""
        run = self.runs[key]
        cov = run.coverage
        nb, ch, pr = (mean_se(x)[0] for x in (run.neighbours, run.chance, run.progress))
        return {
            "evaluations": run.evals,
            "solved": float(solved),
            "cells": cov[-1][1],
            "poses": cov[-1][2],
            "cells_per_1000": cov[-1][1] * 1000.0 / max(run.evals, 1),
            "archive_cells": len(set(run.archive)) if run.neighbours else float("nan"),
            "neighbours": nb,
            "neighbours_excess": nb - ch,
            "novelty_progress": pr,
            "archive_cv": run.archive_cv,
        }

    def coverage_at(self, key: Any, points: list[int]) -> np.ndarray:
        """float [len(points), 2]: (cells, poses) after each evaluation count (a run that ended
        earlier, by solving its task, keeps its last figures)."""
        cov = self.runs[key].coverage
        out = np.zeros((len(points), 2))
        for i, e in enumerate(points):
            last = [c for c in cov if c[0] <= e]
            out[i] = last[-1][1:] if last else (0, 0)
        return out
