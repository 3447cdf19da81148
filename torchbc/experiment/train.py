"""`python train.py`: learn BCs from novelty-search runs on a source domain (SPEC §6).

Runs novelty search with SPIRIT on source tasks (the training seed range, never
used for testing), keeps the first and the successful behaviour of every run
that succeeds (the sets I and S), fits every learner on them, and writes the
learned BCs with the data, tables, figures and TensorBoard logs into --out.
Progress is checkpointed after each batch of runs; `--resume` continues an
interrupted training without losing or repeating a source run.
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

from torchbc.cli.common import (
    Parser,
    add_ray_flag,
    add_threads_flag,
    apply_threads,
    peak_rss_mb,
    prepare_out,
    resolve_settings,
    run_main,
    versions,
)
from torchbc.cli.common import result_hash as _result_hash
from torchbc.experiment.config import dump_toml, to_dict
from torchbc.learners.dataset import BehaviourSet
from torchbc.experiment.distributed import log, make_executor
from torchbc.experiment.resources import estimate
from torchbc.errors import UsageError
from torchbc.fileio import load_npz, meta_string, read_csv, save_npz, write_atomic, write_csv, write_json
from torchbc.maze import DOMAINS, get_domain
from torchbc.experiment.settings import LEARNER_NAMES, TrainConfig
from torchbc.experiment.tasks import TRAIN

CONFIG = "config.toml"
CHECKPOINT = "checkpoint.npz"
SUMMARY = "summary.json"
RUNS_HEADER = ("task_seed", "solved", "evaluations", "best_fitness")
CHECKPOINT_FORMAT = "torchbc.experiment.train-checkpoint"
SUMMARY_FORMAT = "torchbc.experiment.train"


def build_parser() -> Parser:
    p = Parser(
        prog="train.py",
        description=__doc__.split("\n\n")[0],
        epilog="Outputs in --out: dataset.npz (I and S), bcs/<learner>.safetensors, runs.csv, summary.json, "
        "figure4.png, figure5.png, tb/ (TensorBoard), config.toml (the settings used). "
        "Domains: " + ", ".join(DOMAINS) + ".",
    )
    p.add_argument("--source", help="source domain (default: the config's, else complex)")
    p.add_argument("--runs", type=int, help="number of source runs (default 200; the paper used about 10,400 on complex)")
    p.add_argument("--out", default="runs/train", help="output folder; must be new or empty unless --resume (default runs/train)")
    p.add_argument("--config", help="a TOML settings file (e.g. configs/paper.toml); flags override it")
    p.add_argument("--device", default="cpu", help="torch device for search and autoencoder training: cpu, cuda, cuda:N")
    p.add_argument("--seed", type=int, help="experiment seed: each run's random stream comes from (seed, task seed); default 0")
    p.add_argument("--first-task", type=int, help="offset of the first source task in the training seed range (default 0)")
    p.add_argument("--learners", help=f"comma-separated learners to fit (default all: {','.join(LEARNER_NAMES)})")
    p.add_argument("--batch-runs", type=int, help="source runs searched together; a checkpoint follows each batch (default 64)")
    p.add_argument("--resume", action="store_true", help="continue the interrupted training in --out with its saved settings")
    add_ray_flag(p)
    add_threads_flag(p)
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    return p


def _overrides(args: Any) -> dict:
    names = None
    if args.learners is not None:
        names = [n.strip() for n in args.learners.split(",") if n.strip()]
    return {
        "source": args.source,
        "runs": args.runs,
        "seed": args.seed,
        "first_task": args.first_task,
        "batch_runs": args.batch_runs,
        "learners.names": names,
        "ray.address": args.ray,
    }


# Settings a resume may change. batch_runs only schedules the work (runs are
# batch-independent). runs may grow or shrink: source run i always uses training
# task first_task + i, so the finished runs are a prefix of any longer training.
# ray: where batches run never changes a result.
NOT_RESULTS = ("batch_runs", "runs", "ray")


def result_hash(cfg: TrainConfig) -> str:
    """Hash of the settings that determine the results (what a checkpoint must match)."""
    return _result_hash(cfg, NOT_RESULTS)


def resolve_config(args: Any) -> TrainConfig:
    return resolve_settings(TrainConfig, args, _overrides(args), NOT_RESULTS, CONFIG)


# ----------------------------------------------------------------------------- checkpoint


class Progress:
    """The source runs finished so far, with their behaviours; saved atomically after each batch."""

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

    def behaviours(self) -> BehaviourSet:
        return BehaviourSet.concat(self.cfg.source, self.parts)

    def save(self, path: str) -> None:
        data = self.behaviours()
        header = {"format": CHECKPOINT_FORMAT, "version": 1, "config_hash": result_hash(self.cfg),
                  "runs_done": self.done, "elapsed_s": self.elapsed}
        rows = np.array(self.rows, dtype=np.float64).reshape(-1, 4)
        save_npz(path, {"header": np.array(json.dumps(header)), "runs": rows, "states": data.states,
                        "actions": data.actions, "success": data.success, "task_seed": data.task_seed})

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
        if self.done > runs:
            keep = {r[0] for r in self.rows[:runs]}
            self.rows = self.rows[:runs]
            d = self.behaviours()
            m = np.isin(d.task_seed, list(keep))
            self.parts = [BehaviourSet(self.cfg.source, d.states[m], d.actions[m], d.success[m], d.task_seed[m])]
        return self

    @classmethod
    def load(cls, path: str, cfg: TrainConfig) -> "Progress":
        z = load_npz(path, "checkpoint")
        try:
            header = json.loads(meta_string(z, "header", path, "checkpoint"))
            if header.get("format") == CHECKPOINT_FORMAT and header.get("version") != 1:
                raise UsageError(f"checkpoint {path!r} has format version {header.get('version')!r}; this torchbc reads 1")
            if header.get("format") != CHECKPOINT_FORMAT or header.get("config_hash") != result_hash(cfg):
                raise UsageError(f"checkpoint {path!r} belongs to other settings; start again in another --out")
            prog = cls(cfg)
            rows = z["runs"]
            prog.rows = [(int(r[0]), bool(r[1]), int(r[2]), float(r[3])) for r in rows]
            prog.elapsed = float(header.get("elapsed_s", 0.0))
            prog.parts = [BehaviourSet(cfg.source, z["states"].astype(np.int32), z["actions"].astype(np.int8),
                                       z["success"].astype(bool), z["task_seed"].astype(np.int64))]
        except UsageError:
            raise
        except (KeyError, ValueError, TypeError) as e:
            raise UsageError(f"checkpoint {path!r} is damaged ({type(e).__name__}); start again in another --out") from None
        if prog.done != header.get("runs_done") or prog.behaviours().n_success != prog.successes:
            raise UsageError(f"checkpoint {path!r} is inconsistent; start again in another --out")
        return prog.truncated(cfg.runs)


# ----------------------------------------------------------------------------- stages


def collect(cfg: TrainConfig, out: str, executor: Any, quiet: bool, prog: Progress) -> Progress:
    """Run the remaining source runs shard by shard, checkpointing and logging each finished prefix of them.

    Shards may finish out of order (on Ray); they are taken into the results, the
    checkpoint and TensorBoard in task order, so the files never depend on it.
    """
    from torch.utils.tensorboard import SummaryWriter
    from tqdm.auto import tqdm

    from torchbc.experiment.distributed import Shard

    seeds = TRAIN.seeds(cfg.first_task, cfg.runs)
    search = cfg.search.config("novelty")
    shards = [Shard(i, cfg.source, tuple(seeds[lo : lo + cfg.batch_runs]), "novelty", "spirit", search, cfg.seed)
              for i, lo in enumerate(range(prog.done, cfg.runs, cfg.batch_runs))]
    # purge_step: on resume, TensorBoard drops any point logged after the checkpoint
    writer = SummaryWriter(os.path.join(out, "tb", "collect"), purge_step=prog.done + 1)
    bar = tqdm(total=cfg.runs, initial=prog.done, unit="run", desc=f"source runs ({cfg.source})", disable=quiet)
    bar.set_postfix(successes=prog.successes)
    finished: dict[int, list] = {}
    taken = 0  # shards taken into prog, in order
    t_last = time.perf_counter()
    try:
        for shard, results in executor.map(shards):
            finished[shard.index] = results
            bar.update(len(results))
            while taken in finished:
                results = finished.pop(taken)
                taken += 1
                before = prog.done
                prog.rows += [(r.task_seed, r.solved, r.evaluations, r.best_fitness) for r in results]
                prog.parts.append(BehaviourSet.from_runs(cfg.source, results))
                now = time.perf_counter()
                prog.elapsed += now - t_last
                t_last = now
                # TensorBoard first, then the checkpoint: a kill between the two leaves logged steps
                # past the checkpoint, which the resume's purge_step drops; never a checkpointed run unlogged
                succ = sum(r[1] for r in prog.rows[:before])
                for i, r in enumerate(results):
                    succ += r.solved
                    step = before + i + 1
                    writer.add_scalar("collect/successes", succ, step)
                    writer.add_scalar("collect/behaviours", 2 * succ, step)
                    writer.add_scalar("collect/success_rate", succ / step, step)
                writer.flush()
                prog.save(os.path.join(out, CHECKPOINT))
                bar.set_postfix(successes=prog.successes)
    finally:
        bar.close()
        writer.close()
    return prog


def fit_learners(cfg: TrainConfig, data: BehaviourSet, x: Any, y: np.ndarray, out: str, device: Any, quiet: bool) -> dict:
    """Fit every configured learner on (I, S) (SPIRIT rows `x`, `y == 1` for S) and save it under bcs/."""
    from torchbc.learners import make_learner, save_learner

    os.makedirs(os.path.join(out, "bcs"), exist_ok=True)
    facts = {}
    extra = {"source": cfg.source, "n_states": data.n_states, "n_initial": data.n_initial, "n_success": data.n_success}
    for name in cfg.learners.names:
        params = cfg.learners.params(name)
        t0 = time.perf_counter()
        if name == "autoencoder":
            tb = os.path.join(out, "tb", "autoencoder")
            shutil.rmtree(tb, ignore_errors=True)  # a refit after an interruption logs its loss afresh
            est = make_learner(name, **params, device=str(device), log_dir=tb,
                               progress=not quiet)
        else:
            est = make_learner(name, **params)
        est.fit(x, y)
        save_learner(est, os.path.join(out, "bcs", f"{name}.safetensors"), extra=extra)
        f: dict = {"settings": params, "file": f"bcs/{name}.safetensors", "fit_s": round(time.perf_counter() - t0, 3)}
        if name == "autoencoder":
            f.update(vocabulary=int(est.vocab_.size), final_loss=est.loss_curve_[-1], first_loss=est.loss_curve_[0])
        else:
            f.update(nonzero_weights=int((est.weights_ > 0).sum()))
        facts[name] = f
    return facts


def make_figures(cfg: TrainConfig, x: Any, y: np.ndarray, out: str) -> dict:
    """figure4.png (weight concentration, λ ∈ {1, 8}) and figure5.png (strongest/weakest I2S features, λ = 1)."""
    from torchbc.analysis.figures import against_greedy_stats, cumulative_weight, figure4, figure5
    from torchbc.learners import I2S, XS
    from torchbc.maze.render import save_figure

    n_sensors = get_domain(cfg.source).n_sensors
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
            stats[label] = {"top_50": float(cum[min(49, len(cum) - 1)]), "top_200": float(cum[min(199, len(cum) - 1)]),
                            "top_500": float(cum[-1]), "nonzero": int((w > 0).sum())}
    if "i2s λ=1" not in curves:
        raise UsageError("every I2S weight is zero (initial and successful behaviours are identical); nothing to learn")
    fig = figure4(curves, top=500)
    write_atomic(os.path.join(out, "figure4.png"), lambda f: save_figure(fig, f, "png"), binary=True)
    fig = figure5(curves["i2s λ=1"], n_sensors, n=10, title=f"I2S (λ = 1) features learned on {cfg.source}")
    write_atomic(os.path.join(out, "figure5.png"), lambda f: save_figure(fig, f, "png"), binary=True)
    greedy = {k: against_greedy_stats(curves[k], n_sensors) for k in ("i2s λ=1", "i2s λ=8") if k in curves}
    return {"figure4": stats, "figure5_against_greedy": greedy}


def _mean_se(values: list[float]) -> tuple[float | None, float | None]:
    if not values:
        return None, None
    m = float(np.mean(values))
    se = float(np.std(values, ddof=1) / math.sqrt(len(values))) if len(values) > 1 else None
    return m, se


def write_results(cfg: TrainConfig, prog: Progress, out: str, device: Any, quiet: bool,
                  ran_on: str = "this process") -> dict:
    data = prog.behaviours()
    if data.n_success == 0:
        raise UsageError(
            f"none of the {prog.done} source runs on {cfg.source!r} succeeded, so there is nothing to learn from; "
            f"use more --runs or an easier source"
        )
    t0 = time.perf_counter()
    x, y = data.spirit(), data.success.astype(np.int64)
    learners = fit_learners(cfg, data, x, y, out, device, quiet)
    figs = make_figures(cfg, x, y, out)
    learn_s = time.perf_counter() - t0
    data.save(os.path.join(out, "dataset.npz"))
    write_csv(os.path.join(out, "runs.csv"), RUNS_HEADER,
              [(t, int(s), e, repr(float(b))) for t, s, e, b in prog.rows])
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
        "files": ["dataset.npz", *[learners[n]["file"] for n in learners], "runs.csv", "figure4.png", "figure5.png",
                  "tb/", CONFIG, SUMMARY],
    }
    write_json(os.path.join(out, SUMMARY), summary)  # last: its presence marks a finished training
    try:
        os.unlink(os.path.join(out, CHECKPOINT))
    except OSError:
        pass
    return summary


def _main(argv: "list[str] | None") -> int:
    args = build_parser().parse_args(argv)
    cfg = resolve_config(args)
    apply_threads(args.threads)
    need = estimate([cfg.source], cfg.search, cfg.batch_runs, cfg.runs)
    executor = make_executor(cfg.ray, args.device, need)  # before any output: bad device, cluster or memory fail here
    try:
        return _train(args, cfg, executor)
    finally:
        executor.close()


def _train(args: Any, cfg: TrainConfig, executor: Any) -> int:
    device = executor.local_device
    prepare_out(args.out, args.resume, CONFIG)
    ckpt = os.path.join(args.out, CHECKPOINT)
    if args.resume and os.path.isfile(ckpt):
        prog = Progress.load(ckpt, cfg)
        write_atomic(os.path.join(args.out, CONFIG), lambda f: f.write(dump_toml(cfg)))  # runs may have changed
    elif args.resume and os.path.isfile(os.path.join(args.out, SUMMARY)):
        try:
            with open(os.path.join(args.out, SUMMARY), encoding="utf-8") as f:
                finished = json.load(f).get("runs")
        except (OSError, UnicodeDecodeError, ValueError, AttributeError):
            raise UsageError(f"--resume: {args.out!r} has an unreadable summary.json; start again in another --out") from None
        if finished == cfg.runs:
            print(f"{args.out}: training already finished (summary.json exists); nothing to do")
            return 0
        prog = Progress.from_outputs(cfg, args.out)
        write_atomic(os.path.join(args.out, CONFIG), lambda f: f.write(dump_toml(cfg)))
    else:
        write_atomic(os.path.join(args.out, CONFIG), lambda f: f.write(dump_toml(cfg)))
        prog = Progress(cfg)
    if not args.quiet:
        print(f"train: {cfg.runs} source runs on {cfg.source!r} (tasks {TRAIN.name}[{cfg.first_task}:"
              f"{cfg.first_task + cfg.runs}]), {prog.done} already done; learners {', '.join(cfg.learners.names)}",
              file=sys.stderr)
    log(executor, args.quiet)
    prog = collect(cfg, args.out, executor, args.quiet, prog)
    s = write_results(cfg, prog, args.out, device, args.quiet, executor.description)
    print(f"{s['successful_runs']}/{s['runs']} source runs succeeded: |I| = {s['size_I']}, |S| = {s['size_S']}; "
          f"learned {', '.join(s['learners'])} in {s['wall_time_s']:.0f} s -> {args.out}")
    return 0


def main(argv: "list[str] | None" = None) -> int:
    return run_main(lambda: _main(argv))


if __name__ == "__main__":
    sys.exit(main())
