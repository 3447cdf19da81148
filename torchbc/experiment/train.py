"""The training pipeline behind `train.py` (design §7-8): source runs → I and S → learned BCs.

`run_training(cfg, out, executor)` does it all: the source runs go out as
shards (`collect`), finished ones are checkpointed after every shard
(`Progress`), then every configured learner is fitted and saved
(`fit_learners`), Figures 4 and 5 are drawn (`make_figures`) and the results
written (`write_results`, summary.json last, so its presence marks a finished
training).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import sys
import time
from typing import Any

import numpy as np

from torchbc.errors import UsageError
from torchbc.experiment.checkpoint import CHECKPOINT, Checkpoint
from torchbc.experiment.checkpoint import result_hash as _result_hash
from torchbc.experiment.config import to_dict
from torchbc.experiment.runfolder import CONFIG, SUMMARY, finish, peak_rss_mb, prepare_out, versions, write_config
from torchbc.experiment.settings import TrainConfig
from torchbc.experiment.shards import log
from torchbc.experiment.tasks import TRAIN
from torchbc.fileio import read_csv, write_atomic, write_csv, write_json
from torchbc.learners.dataset import BehaviourSet
from torchbc.maze import get_domain
from torchbc.setting import not_results

RUNS_HEADER = ("task_seed", "solved", "evaluations", "best_fitness")
SUMMARY_FORMAT = "torchbc.train"


SHARD_BATCHES = 2
"""A shard (and a checkpoint) holds at most this many batches of source runs; its batch of `batch_runs`
stays full until the shard's runs are all started, so a slow last run no longer holds up a whole batch."""

NOT_RESULTS = not_results(TrainConfig)
"""Settings a resume may change (declared in TrainConfig's fields, `results=False`): scheduling (batch_runs,
ray), the run count (source run i always uses training task first_task + i, so the finished runs are a prefix
of any longer training) and the learners' settings that `fit` never reads (design §7.5)."""


LATER_LEARNERS = ("schedule", "stepping")
"""Learners registered after trainings were first checkpointed (docs/beyond.md): their settings count only
where they are fitted, so every earlier training keeps its hash (and resumes)."""


def result_hash(cfg: TrainConfig) -> str:
    """The hash of the settings that determine the results (what a checkpoint must match)."""
    later = tuple(f"learners.{n}" for n in LATER_LEARNERS if n not in cfg.learners.names)
    return _result_hash(cfg, not_results=NOT_RESULTS + later)


def default_out(source: str) -> str:
    """Where `train.py --source S` writes without --out, and where evaluate.py looks for S's learned BCs."""
    return os.path.join("runs", f"train_{source}")


def records_lineages(cfg: TrainConfig) -> bool:
    """Whether the source runs record lineages: when a configured learner is fitted on them (docs/beyond.md)."""
    from torchbc.learners import get_learner

    return any(getattr(get_learner(n).cls, "fits_lineages", False) for n in cfg.learners.names)


def checkpoint(cfg: TrainConfig, out: str) -> Checkpoint:
    """The checkpoint of the train in folder `out`."""
    return Checkpoint(os.path.join(out, CHECKPOINT), "train", result_hash(cfg))


# ----------------------------------------------------------------------------- checkpoint


class Progress:
    """The source runs finished so far, with their behaviours; saved atomically after each finished shard.

    rows are kept in task order. Shards may finish out of order (worker processes,
    Ray), and each is checkpointed when it finishes, so the rows may have gaps
    (runs of a shard still searching); `prefix` counts the runs up to the first gap
    (what TensorBoard has logged).
    """

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        self.rows: list[tuple[int, bool, int, float]] = []
        self.parts: list[BehaviourSet] = []
        self.elapsed = 0.0

    @property
    def done(self) -> int:
        return len(self.rows)

    @property
    def successes(self) -> int:
        return sum(r[1] for r in self.rows)

    def prefix(self) -> int:
        """How many of the source runs, from the first, are finished without a gap."""
        seeds = TRAIN.seeds(self.cfg.first_task, self.cfg.runs)
        n = 0
        while n < len(self.rows) and n < len(seeds) and self.rows[n][0] == seeds[n]:
            n += 1
        return n

    def add(self, results: list) -> None:
        """A finished shard's runs (RunResults), wherever they fall in task order."""
        self.rows = sorted(self.rows + [(r.task_seed, r.solved, r.evaluations, r.best_fitness) for r in results])
        self.parts.append(BehaviourSet.from_runs(self.cfg.source, results))

    def behaviours(self) -> BehaviourSet:
        """I and S in task order (each solved run's first behaviour, then its success), however its shards came."""
        d = BehaviourSet.concat(self.cfg.source, self.parts)
        order = np.argsort(d.task_seed, kind="stable")
        if np.any(order != np.arange(len(order))):
            d = d.take(order)
        return d

    def save(self, ckpt: Checkpoint) -> None:
        data = self.behaviours()
        rows = np.array(self.rows, dtype=np.float64).reshape(-1, 4)
        ckpt.save({"runs_done": self.done, "elapsed_s": self.elapsed}, {"runs": rows, **data.arrays()})

    @classmethod
    def from_outputs(cls, cfg: TrainConfig, out: str) -> "Progress":
        """A finished training's runs and behaviours, read back from runs.csv and dataset.npz (to extend it)."""
        prog = cls(cfg)
        for r in read_csv(os.path.join(out, "runs.csv"), RUNS_HEADER, "runs.csv"):
            prog.rows.append((int(r["task_seed"]), r["solved"] == "1", int(r["evaluations"]), float(r["best_fitness"])))
        data = BehaviourSet.load(os.path.join(out, "dataset.npz"))
        if data.n_success != prog.successes or data.domain != cfg.source:
            raise UsageError(f"{out!r}: dataset.npz and runs.csv disagree; start again in another --out")
        prog.parts = [data]
        try:
            with open(os.path.join(out, SUMMARY), encoding="utf-8") as f:
                prog.elapsed = float(json.load(f).get("search_s", 0.0))
        except (OSError, ValueError, TypeError):
            pass
        return prog.truncated(cfg.runs)

    def truncated(self, runs: int) -> "Progress":
        """Only the first `runs` source runs (a resume with fewer runs)."""
        keep = set(TRAIN.seeds(self.cfg.first_task, runs))
        if any(r[0] not in keep for r in self.rows):
            self.rows = [r for r in self.rows if r[0] in keep]
            d = self.behaviours()
            m = np.isin(d.task_seed, list(keep))
            self.parts = [d.take(m)]
        return self

    @classmethod
    def load(cls, ckpt: Checkpoint, cfg: TrainConfig) -> "Progress":
        header, z = ckpt.load({"runs": "f", "states": "i", "actions": "i", "success": "b", "task_seed": "i"})
        prog = cls(cfg)
        try:
            prog.rows = sorted((int(r[0]), bool(r[1]), int(r[2]), float(r[3])) for r in z["runs"])
            prog.elapsed = float(header.get("elapsed_s", 0.0))
            prog.parts = [BehaviourSet.from_arrays(cfg.source, z)]
        except (UsageError, ValueError, TypeError, IndexError) as e:
            raise ckpt.damaged(type(e).__name__) from None
        if (
            prog.done != header.get("runs_done")
            or len({r[0] for r in prog.rows}) != prog.done
            or prog.behaviours().n_success != prog.successes
        ):
            raise UsageError(f"checkpoint {ckpt.path!r} is inconsistent; start again in another --out")
        return prog.truncated(cfg.runs)


# ----------------------------------------------------------------------------- stages


def collect(cfg: TrainConfig, out: str, executor: Any, quiet: bool, prog: Progress) -> Progress:
    """Run the remaining source runs shard by shard, checkpointing each shard as it finishes.

    The runs still to do are cut into shards of at most SHARD_BATCHES batches, as
    many as the executor runs at once or a multiple of it (`shards.blocks`). Shards
    may finish out of order (worker processes, Ray): each is checkpointed when it
    finishes (a kill loses only the shards still searching), its rows kept in task
    order, and TensorBoard logs the runs in task order as the finished prefix grows,
    so the files never depend on the order.
    """
    from torch.utils.tensorboard import SummaryWriter

    from torchbc.experiment.progress import SearchProgress
    from torchbc.experiment.shards import Shard, blocks

    have = {r[0] for r in prog.rows}
    seeds = [s for s in TRAIN.seeds(cfg.first_task, cfg.runs) if s not in have]
    shards = [
        Shard(
            i,
            cfg.domain(cfg.source),
            tuple(("novelty", s) for s in seeds[r.start : r.stop]),
            (("novelty", "novelty", "spirit"),),
            cfg.search,
            cfg.seed,
            cfg.dnn,
            slots=cfg.batch_runs,
            lineages=records_lineages(cfg),
        )
        for i, r in enumerate(blocks(len(seeds), SHARD_BATCHES * cfg.batch_runs, executor.parallel))
    ]
    logged = prog.prefix()
    # purge_step: on resume, TensorBoard drops any point logged after the checkpoint's prefix
    writer = SummaryWriter(os.path.join(out, "tb", "collect"), purge_step=logged + 1)
    bar = SearchProgress(
        cfg.runs - prog.done,
        cfg.search.max_evals,
        f"source runs ({cfg.source})",
        quiet,
        runs_before=prog.done,
        solved_before=prog.successes,
    )
    t_last = time.perf_counter()
    try:
        for shard, results in executor.map(shards, progress=bar.callback):
            bar.shard_done(shard, results)
            prog.add([r for _, r in results])
            now = time.perf_counter()
            prog.elapsed += now - t_last
            t_last = now
            # TensorBoard first, then the checkpoint: a kill between the two leaves logged steps
            # past the checkpoint, which the resume's purge_step drops; never a checkpointed run unlogged
            # once the prefix reaches it
            upto = prog.prefix()
            succ = sum(r[1] for r in prog.rows[:logged])
            for step in range(logged + 1, upto + 1):
                succ += prog.rows[step - 1][1]
                writer.add_scalar("collect/successes", succ, step)
                writer.add_scalar("collect/behaviours", 2 * succ, step)
                writer.add_scalar("collect/success_rate", succ / step, step)
            logged = upto
            writer.flush()
            prog.save(checkpoint(cfg, out))
    finally:
        bar.close()
        writer.close()
    if not quiet:
        print(bar.summary(), file=sys.stderr)
    return prog


def make_figures(source: str, x: Any, y: np.ndarray, out: str, images: "dict | None" = None) -> dict:
    """figure4.png (weight concentration, λ ∈ {1, 8}) and figure5.png (strongest/weakest I2S features, λ = 1).

    Returns their statistics; `images`, if given, receives the figures by name (for TensorBoard).
    """
    from torchbc.analysis.features import against_greedy_stats, cumulative_weight
    from torchbc.analysis.figures import figure4, figure5
    from torchbc.learners import I2S, XS
    from torchbc.maze.render import save_figure

    n_sensors = get_domain(source).n_sensors
    curves, stats = {}, {}
    for lam in (1.0, 8.0):
        for cls, name in ((I2S, "i2s"), (XS, "xs")):
            w = cls(lam=lam).fit(x, y).weights_
            label = f"{name} λ={lam:g}"
            if not w.sum() > 0:  # e.g. XS from a single success: no feature varies
                stats[label] = {"nonzero": 0}
                continue
            curves[label] = w
            cum = cumulative_weight(w, top=500)
            stats[label] = {
                "top_50": float(cum[min(49, len(cum) - 1)]),
                "top_200": float(cum[min(199, len(cum) - 1)]),
                "top_500": float(cum[-1]),
                "nonzero": int((w > 0).sum()),
            }
    if "i2s λ=1" not in curves:
        raise UsageError("every I2S weight is zero (initial and successful behaviours are identical); nothing to learn")
    figs = {
        "figure4": figure4(curves, top=500),
        "figure5": figure5(curves["i2s λ=1"], n_sensors, n=10, title=f"I2S (λ = 1) features learned on {source}"),
    }
    for name, fig in figs.items():
        write_atomic(os.path.join(out, f"{name}.png"), lambda f, fig=fig: save_figure(fig, f, "png"), binary=True)
    if images is not None:
        images.update(figs)
    greedy = {k: against_greedy_stats(curves[k], n_sensors) for k in ("i2s λ=1", "i2s λ=8") if k in curves}
    return {"figure4": stats, "figure5_against_greedy": greedy}


def draw_figures(source: str, x: Any, y: np.ndarray, out: str) -> tuple[dict, dict[str, np.ndarray]]:
    """`make_figures`, returning its statistics and the figures' RGB pixels (for TensorBoard): all of it pickles,
    so an idle worker process can draw them while this process fits the learners."""
    from torchbc.experiment.tblog import figure_array

    images: dict = {}
    stats = make_figures(source, x, y, out, images)
    return stats, {name: figure_array(fig) for name, fig in images.items()}


def _mean_se(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    m = float(np.mean(values))
    se = float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else None
    return m, se


def write_tensorboard_summary(cfg: TrainConfig, summary: dict, images: dict, out: str) -> None:
    """tb/summary: Figures 4 and 5 as images (`images`: name → RGB pixels), and the settings with the headline
    results as hparams.

    Written whole at the end (a resumed training rewrites it), like the figures.
    """
    from torch.utils.tensorboard import SummaryWriter

    from torchbc.experiment.tblog import add_hparams

    tb = os.path.join(out, "tb", "summary")
    shutil.rmtree(tb, ignore_errors=True)
    writer = SummaryWriter(tb)
    try:
        for name, rgb in images.items():
            writer.add_image(f"figures/{name}", rgb, 0, dataformats="HWC")  # as tblog.add_figure
        metrics = {
            "result/success_rate": summary["success_rate"],
            "result/successful_runs": summary["successful_runs"],
            "result/size_S": summary["size_S"],
            "result/mean_evaluations_solved": summary["mean_evaluations_solved"],
        }
        for name, facts in summary["learners"].items():
            if isinstance(facts.get("final_loss"), (int, float)):
                metrics[f"result/{name}_final_loss"] = facts["final_loss"]
        add_hparams(writer, {"command": "train", **to_dict(cfg)}, metrics)
    finally:
        writer.close()


def write_results(cfg: TrainConfig, prog: Progress, out: str, executor: Any, quiet: bool) -> dict:
    """Fit the learners and draw Figures 4 and 5 (side by side when a worker process is idle), then write
    every output, summary.json last."""
    from torchbc.experiment.fit import fit_learners
    from torchbc.experiment.shards import aside

    device, ran_on = executor.local_device, executor.description
    data = prog.behaviours()
    if data.n_success == 0:
        raise UsageError(
            f"none of the {prog.done} source runs on {cfg.source!r} succeeded, so there is nothing to learn from; "
            f"use more --runs or an easier source"
        )
    t0 = time.perf_counter()
    x, y = data.spirit(), data.success.astype(np.int64)
    figures = aside(executor, draw_figures, cfg.source, x, y, out)  # on an idle worker, or here after the fit
    learners = fit_learners(cfg, data, x, y, out, device, quiet, executor)
    figs, images = figures.result()
    learn_s = time.perf_counter() - t0
    data.save(os.path.join(out, "dataset.npz"))
    write_csv(os.path.join(out, "runs.csv"), RUNS_HEADER, [(t, int(s), e, repr(float(b))) for t, s, e, b in prog.rows])
    solved = [r[1] for r in prog.rows]
    rate, rate_se = _mean_se([float(s) for s in solved])
    evals_solved = [r[2] for r in prog.rows if r[1]]
    total_evals = sum(r[2] for r in prog.rows)
    seeds = TRAIN.seeds(cfg.first_task, cfg.runs)
    summary = {
        "format": SUMMARY_FORMAT,
        "version": 1,
        "source": cfg.source,
        "runs": prog.done,
        "successful_runs": int(sum(solved)),
        "success_rate": rate,
        "success_rate_stderr": rate_se,
        "mean_evaluations_solved": _mean_se([float(e) for e in evals_solved])[0],
        "median_evaluations_solved": float(np.median(evals_solved)) if evals_solved else None,
        "size_I": data.n_initial,
        "size_S": data.n_success,
        "behaviours": len(data),
        "task_seeds": {"range": TRAIN.name, "first": seeds.start, "last": seeds.stop - 1},
        "settings": to_dict(cfg),
        "config_hash": result_hash(cfg),
        "learners": learners,
        **figs,
        "evaluations_total": int(total_evals),
        "search_s": round(prog.elapsed, 2),
        "evaluations_per_s": round(total_evals / prog.elapsed, 1) if prog.elapsed > 0 else None,
        "learn_s": round(learn_s, 2),
        "wall_time_s": round(prog.elapsed + learn_s, 2),
        "device": str(device),
        "ran_on": ran_on,
        "peak_rss_mb": peak_rss_mb(),
        "versions": versions(),
        "files": [
            "dataset.npz",
            *[learners[n]["file"] for n in learners],
            "runs.csv",
            "figure4.png",
            "figure5.png",
            "tb/",
            CONFIG,
            SUMMARY,
        ],
    }
    write_tensorboard_summary(cfg, summary, images, out)
    write_json(os.path.join(out, SUMMARY), summary)  # last: its presence marks a finished training
    checkpoint(cfg, out).remove()
    return summary


def run_training(
    cfg: TrainConfig, out: str, executor: Any, resume: bool = False, quiet: bool = False, overwrite: bool = False
) -> int:
    """The whole of train.py once its settings are resolved: search, learn, write (or continue with `resume`)."""
    prepare_out(out, resume, CONFIG, overwrite)
    ckpt = checkpoint(cfg, out)
    if resume and ckpt.exists():
        prog = Progress.load(ckpt, cfg)
        write_config(out, cfg)  # runs may have changed
    elif resume and os.path.isfile(os.path.join(out, SUMMARY)):
        try:
            with open(os.path.join(out, SUMMARY), encoding="utf-8") as f:
                finished = json.load(f).get("runs")
        except (OSError, UnicodeDecodeError, ValueError, AttributeError):
            raise UsageError(
                f"--resume: {out!r} has an unreadable summary.json; start again in another --out"
            ) from None
        if finished == cfg.runs:
            print(f"{out}: training already finished (summary.json exists); nothing to do")
            finish(out)
            return 0
        prog = Progress.from_outputs(cfg, out)
        write_config(out, cfg)
    else:
        write_config(out, cfg)
        prog = Progress(cfg)
    if not quiet:
        print(
            f"train: {cfg.runs} source runs on {cfg.source!r} (tasks {TRAIN.name}[{cfg.first_task}:"
            f"{cfg.first_task + cfg.runs}]), {prog.done} already done; learners {', '.join(cfg.learners.names)}",
            file=sys.stderr,
        )
    log(executor, quiet)
    prog = collect(cfg, out, executor, quiet, prog)
    s = write_results(cfg, prog, out, executor, quiet)
    print(
        f"{s['successful_runs']}/{s['runs']} source runs succeeded: |I| = {s['size_I']}, |S| = {s['size_S']}; "
        f"learned {', '.join(s['learners'])} in {s['wall_time_s']:.0f} s -> {out}"
    )
    finish(out)
    return 0
