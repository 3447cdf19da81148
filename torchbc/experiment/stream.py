"""The task stream (issue 15 §1, design §7.5): novelty search whose learned BC keeps learning, task after task.

Test tasks (the test seed range, in order, disjoint from training) are solved in
waves of `wave` consecutive tasks. On every wave three methods run on the same
tasks, with the same experiment seed, so they pair task by task:

- `stream`: novelty search with the BC learned so far. Without `bcs` it starts
  from scratch: plain SPIRIT until the learner has a BC. With `bcs` (a train.py
  folder) it starts from that folder's learner of the same name, rebuilt as a
  stream: a new learner with the same settings is `partial_fit` on the folder's
  `dataset.npz` (which equals the batch fit: design §7.5), so the waves add to the
  training data instead of replacing it (`partial_fit` on a batch-fitted learner
  would warn and start afresh).
- `spirit`: plain SPIRIT, never learns (the same runs as evaluate.py's `ns_spirit`).
- `frozen`: the `bcs` learner as it is, never updated (only with `bcs`).

After every `update_every` tasks (0: every wave) the stream learner is updated
with `partial_fit` on the I and S of that stretch's `stream` runs, built as
train.py builds its dataset (`BehaviourSet.from_runs`: for every run that
solved its task, the first evaluated behaviour joins I and the successful one
joins S; unsolved runs add nothing). A stretch without a solved run adds
nothing. The learner written at the end has seen every wave (a last, shorter
stretch included); the checkpoint keeps the learner as of the last scheduled
update, so a finished stream can be extended (`--resume --tasks` more) exactly
as if it had run longer from the start.

`run_stream(cfg, out, executor, folder)` does it all; a checkpoint (the one
implementation, `torchbc.experiment.checkpoint`) follows every wave.
"""

from __future__ import annotations

import hashlib
import os
import sys
import tempfile
import time
from dataclasses import dataclass, field, replace
from functools import partial
from typing import Any

import numpy as np

from torchbc.errors import UsageError, check_choice, check_int_range
from torchbc.experiment.checkpoint import CHECKPOINT, Checkpoint
from torchbc.experiment.checkpoint import result_hash as _result_hash
from torchbc.experiment.settings import LearnerSettings, RunSettings
from torchbc.experiment.tasks import TEST
from torchbc.learners import LEARNERS
from torchbc.maze import DOMAINS, get_domain

CONFIG = "config.toml"
SUMMARY = "summary.json"
SUMMARY_FORMAT = "torchbc.stream"
DATASET = "stream_dataset.npz"
PER_TASK_HEADER = ("method", "task_index", "task_seed", "wave", "solved", "evaluations")
STREAM_HEADER = (
    "wave",
    "first_task",
    "tasks_done",
    "wave_tasks",
    "solved_stream",
    "solved_spirit",
    "solved_frozen",
    "stream_bc",
    "seen_I",
    "seen_S",
    "updated_after",
)
CURVES_HEADER = ("curve", "method", "segment", "x", "solved_fraction", "stderr", "n")
STREAM_ONLY = ("replay_size", "partial_epochs")
"""Learner settings that `fit` never reads (design §7.5): a stream may set them apart from the --bcs learner."""

# Settings a resume may change: scheduling (batch_runs, ray), the task count (a longer stream extends
# a shorter one: task i is always test task first_test + i, and wave w always tasks w·wave ...) and
# what is only reported (window, segments, curve_points).
NOT_RESULTS = ("batch_runs", "tasks", "ray", "window", "segments", "curve_points")

result_hash = partial(_result_hash, not_results=NOT_RESULTS)
"""result_hash(cfg): the hash of the settings that determine the results (what a checkpoint must match)."""


@dataclass(frozen=True)
class StreamConfig(RunSettings):
    """`python -m torchbc.stream`: a stream of test tasks whose learned BC is updated as it goes (and RunSettings).

    target: the domain of the test tasks (`--domain`). tasks / first_test: test tasks
    `first_test` .. `first_test + tasks − 1` of the test seed range, in order.
    learner: the registered learner the stream learns (its settings in
    `[learners.<name>]`; `learners.names` is set to `[learner]`). bcs: a train.py
    output folder to start from ('' = start from scratch). wave: tasks searched
    together, on which every method runs before the learner is updated.
    update_every: update the learner after this many tasks, a multiple of wave
    (0: after every wave). window: tasks in the moving window of the
    solved-vs-task curve. segments: parts of the stream (e.g. quarters) reported
    separately. curve_points: points of the solved-vs-evaluations curves.
    """

    target: str = "complex_open"
    tasks: int = 2000
    first_test: int = 0
    learner: str = "i2s"
    bcs: str = ""
    wave: int = 64
    update_every: int = 0
    learners: LearnerSettings = field(default_factory=lambda: LearnerSettings(names=("i2s",)))
    window: int = 200
    segments: int = 4
    curve_points: int = 101

    def __post_init__(self) -> None:
        super().__post_init__()
        check_choice("domain", self.target, tuple(DOMAINS))
        check_choice("learner", self.learner, tuple(LEARNERS))
        if self.learners.names != (self.learner,):  # the stream learns exactly one BC: `learner`
            object.__setattr__(self, "learners", replace(self.learners, names=(self.learner,)))
        check_int_range("tasks", self.tasks, 1, len(TEST))
        check_int_range("first_test", self.first_test, 0, len(TEST) - 1)
        TEST.seeds(self.first_test, self.tasks)
        check_int_range("wave", self.wave, 1, 100_000)
        if isinstance(self.update_every, bool) or not isinstance(self.update_every, int):
            raise UsageError(f"update_every must be an integer, got {self.update_every!r}")
        if self.update_every < 0 or self.update_every % self.wave:
            raise UsageError(
                f"update_every={self.update_every} is not a multiple of wave={self.wave}; allowed: 0 (after every "
                f"wave) or a multiple of the wave ({self.wave}, {2 * self.wave}, {3 * self.wave}, ...)"
            )
        check_int_range("window", self.window, 1, len(TEST))
        check_int_range("segments", self.segments, 1, 1000)
        check_int_range("curve_points", self.curve_points, 2, 100_001)

    @property
    def every(self) -> int:
        """Tasks between two updates of the learner."""
        return self.update_every or self.wave

    def methods(self) -> tuple[str, ...]:
        return ("stream", "spirit", "frozen") if self.bcs else ("stream", "spirit")

    def seed_of(self, index: int) -> int:
        """The test task seed of stream position `index`."""
        return TEST.start + self.first_test + index


def default_out(cfg: StreamConfig) -> str:
    """Where the stream writes without --out: runs/stream_<domain>_<learner>."""
    return os.path.join("runs", f"stream_{cfg.target}_{cfg.learner}")


def checkpoint(cfg: StreamConfig, out: str) -> Checkpoint:
    return Checkpoint(os.path.join(out, CHECKPOINT), "stream", result_hash(cfg))


def sha256_file(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


# ----------------------------------------------------------------------------- the start (--bcs)


@dataclass
class Start:
    """What a stream with --bcs starts from: the train.py folder (its learner is also the frozen BC) and data."""

    folder: Any  # torchbc.experiment.evaluate.BCFolder
    learner_name: str
    learner_file: str
    dataset_file: str
    hashes: dict[str, str]  # sha256 of the learner file and dataset.npz: a resume checks they are unchanged

    @property
    def learner(self) -> Any:
        return self.folder.learners[self.learner_name]


def load_start(cfg: StreamConfig) -> "Start | None":
    """The --bcs folder checked against the stream (sensors, goal frame, learner, dataset); None without --bcs."""
    if not cfg.bcs:
        return None
    from torchbc.experiment.evaluate import load_bc_folder

    folder = load_bc_folder(cfg.bcs)
    dom = get_domain(cfg.target)
    if folder.n_states != dom.n_states:
        raise UsageError(
            f"--bcs {cfg.bcs!r} was learned on {folder.source!r} ({get_domain(folder.source).n_sensors} sensors, "
            f"{folder.n_states} sensor states), but {cfg.target!r} has {dom.n_sensors} sensors ({dom.n_states}); "
            f"allowed: BC folders learned on a domain with {dom.n_sensors} sensors"
        )
    if folder.goal_frame != cfg.goal_frame:
        raise UsageError(
            f"--bcs {cfg.bcs!r} was learned with goal_frame {folder.goal_frame!r}, but this stream uses "
            f"{cfg.goal_frame!r}; allowed: BC folders trained with --goal-frame {cfg.goal_frame}"
        )
    if cfg.learner not in folder.learners:
        raise UsageError(
            f"--bcs {cfg.bcs!r} has no learned {cfg.learner!r} BC; allowed --learner: {', '.join(folder.learners)}"
        )
    learner_file = os.path.join(cfg.bcs, "bcs", f"{cfg.learner}.safetensors")
    dataset_file = os.path.join(cfg.bcs, "dataset.npz")
    if not os.path.isfile(dataset_file):
        raise UsageError(f"--bcs {cfg.bcs!r} has no dataset.npz, which the stream starts its statistics from")
    est = folder.learners[cfg.learner]
    want = cfg.learners.params_of(cfg.learner)
    for k, v in want.items():
        have = getattr(est, k, None)
        if k not in STREAM_ONLY and have != v:
            raise UsageError(
                f"--bcs learner {learner_file!r} has {k} = {have!r}, but the stream's settings say "
                f"learners.{cfg.learner}.{k} = {v!r}; allowed: the --bcs learner's settings (set "
                f"[learners.{cfg.learner}] {k} = {have!r} in --config)"
            )
    hashes = {"learner": sha256_file(learner_file), "dataset": sha256_file(dataset_file)}
    return Start(folder, cfg.learner, learner_file, dataset_file, hashes)


# ----------------------------------------------------------------------------- learners


def make_stream_learner(cfg: StreamConfig, device: Any) -> Any:
    """A new, unfitted stream learner with the stream's settings (and where it runs)."""
    from torchbc.learners import get_learner

    entry = get_learner(cfg.learner)
    runtime = {"device": str(device), "progress": False}
    accepted = entry.cls().get_params()
    return entry.make(**cfg.learners.params_of(cfg.learner), **{k: v for k, v in runtime.items() if k in accepted})


def learned_bc(est: Any) -> Any:
    """The learner's BC, or None while it has none: unfitted, or weights that are all zero (no distance at all)."""
    from sklearn.exceptions import NotFittedError

    if est is None:
        return None
    w = getattr(est, "weights_", None)
    if w is not None and not bool(np.any(w > 0)):  # e.g. the first individual solved: S equals I
        return None
    try:
        return est.to_bc()
    except NotFittedError:
        return None


def learner_bytes(est: Any, extra: dict) -> np.ndarray:
    """uint8: the learner's safetensors file (`save_learner`: tensors and JSON, never pickle)."""
    from torchbc.learners import save_learner

    if est is None:
        return np.zeros(0, dtype=np.uint8)
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "learner.safetensors")
        save_learner(est, p, extra=extra)
        with open(p, "rb") as f:
            return np.frombuffer(f.read(), dtype=np.uint8).copy()


def learner_from_bytes(blob: np.ndarray, device: Any, what: str) -> Any:
    """The inverse of `learner_bytes` (`load_learner`: every shape checked, no code run); None for no bytes."""
    from torchbc.learners import load_learner

    if blob.size == 0:
        return None
    with tempfile.TemporaryDirectory() as d:
        p = os.path.join(d, "learner.safetensors")
        with open(p, "wb") as f:
            f.write(blob.tobytes())
        est = load_learner(p, what=what)
    est.source_file_ = what
    if "device" in est.get_params():
        est.set_params(device=str(device))
    return est


def feed(est: Any, data: Any, epochs: "int | None" = None) -> Any:
    """`partial_fit` the learner on a BehaviourSet's SPIRIT rows (y = 1 for S); `epochs` for this call only."""
    x, y = data.spirit(), data.success.astype(np.int64)
    if epochs is None:
        return est.partial_fit(x, y)
    keep = est.partial_epochs
    est.set_params(partial_epochs=epochs)
    try:
        return est.partial_fit(x, y)
    finally:
        est.set_params(partial_epochs=keep)


def start_learner(cfg: StreamConfig, start: Start, device: Any) -> tuple[Any, dict]:
    """The stream learner started from --bcs: a new learner `partial_fit` on the folder's dataset.npz.

    For I2S and XS this equals the batch fit (design §7.5; a weight off by more
    than rounding means the dataset is not the one the learner was fitted on: an
    error). The autoencoder's first call trains `epochs` epochs (not
    `partial_epochs`), which equals the batch fit exactly when the dataset fits
    the replay buffer; otherwise it is the same data through a reservoir sample.
    Returns the learner and facts about the start (sizes, how close to --bcs).
    """
    from torchbc.learners.dataset import BehaviourSet

    data = BehaviourSet.load(start.dataset_file, what="--bcs dataset")
    if data.n_states != get_domain(cfg.target).n_states:
        raise UsageError(f"--bcs dataset {start.dataset_file!r} is from {data.domain!r}, which has other sensors")
    if data.n_success == 0:
        raise UsageError(f"--bcs dataset {start.dataset_file!r} has no successful behaviour to start from")
    est = make_stream_learner(cfg, device)
    ref = start.learner
    if hasattr(est, "partial_epochs"):
        feed(est, data, epochs=int(est.epochs))
        a = np.concatenate([t.detach().numpy().ravel() for t in est.encoder_.state_dict().values()])
        b = np.concatenate([t.detach().numpy().ravel() for t in ref.encoder_.state_dict().values()])
        diff = float(np.max(np.abs(a - b))) if a.shape == b.shape else None  # another vocabulary
        equal = a.shape == b.shape and bool(np.array_equal(a, b))
    else:
        feed(est, data)
        top = float(np.max(ref.weights_)) if ref.weights_.size else 0.0
        diff = float(np.max(np.abs(est.weights_ - ref.weights_)) / top) if top > 0 else 0.0
        equal = bool(np.array_equal(est.weights_, ref.weights_))
        if diff > 1e-9:
            raise UsageError(
                f"--bcs learner {start.learner_file!r} is not the fit of its folder's dataset.npz (weights differ by "
                f"{diff:.3g} of the largest); allowed: an unedited train.py output folder"
            )
    facts = {
        "path": cfg.bcs,
        "source": start.folder.source,
        "learner_file": start.learner_file,
        "sha256": start.hashes,
        "size_I": data.n_initial,
        "size_S": data.n_success,
        "start_equals_bcs_learner": equal,
        "start_max_difference": diff,
    }
    return est, facts


# ----------------------------------------------------------------------------- state and checkpoint


class StreamState:
    """The stream so far: per-task results, the stream runs' I and S, the learner and its update history.

    rows: (method, task index) -> (solved, evaluations); done tasks are always a prefix.
    parts: BehaviourSets of the stream runs' I and S, in task order.
    learner: the stream learner after the update at `fed` tasks (None before it has any data).
    history: one entry per update point (tasks fed, sizes seen, whether partial_fit ran, BC kind).
    """

    def __init__(self, cfg: StreamConfig) -> None:
        self.cfg = cfg
        self.rows: dict[tuple[str, int], tuple[bool, int]] = {}
        self.parts: list[Any] = []
        self.learner: Any = None
        self.fed = 0
        self.history: list[dict] = []
        self.start: "dict | None" = None
        self.elapsed = 0.0

    @property
    def done(self) -> int:
        return sum(1 for m, _ in self.rows if m == "stream")

    def behaviours(self) -> Any:
        from torchbc.learners.dataset import BehaviourSet

        return BehaviourSet.concat(self.cfg.target, self.parts)

    def task_index(self, data: Any) -> np.ndarray:
        return data.task_seed - (TEST.start + self.cfg.first_test)

    def between(self, lo: int, hi: int) -> Any:
        """The stream runs' I and S of tasks lo .. hi − 1."""
        from torchbc.learners.dataset import BehaviourSet

        d = self.behaviours()
        idx = self.task_index(d)
        m = (idx >= lo) & (idx < hi)
        return BehaviourSet(d.domain, d.states[m], d.actions[m], d.success[m], d.task_seed[m])

    def point(self, tasks: int, updated: bool) -> dict:
        last = self.history[-1] if self.history else {"seen_I": 0, "seen_S": 0}
        return {
            "tasks": tasks,
            "seen_I": last["seen_I"],
            "seen_S": last["seen_S"],
            "updated": updated,
            "bc": "learned" if learned_bc(self.learner) is not None else "spirit",
        }

    def entry_at(self, tasks: int) -> dict:
        """The history entry in force for a wave that starts at `tasks`."""
        return [h for h in self.history if h["tasks"] <= tasks][-1]

    def update(self, hi: int, extra_of: Any, device: Any) -> bool:
        """partial_fit the learner on the stream runs of tasks fed .. hi − 1; record the update point."""
        chunk = self.between(self.fed, hi)
        ran = len(chunk) > 0
        entry = self.history[-1]
        if ran:
            if self.learner is None:
                self.learner = make_stream_learner(self.cfg, device)
            feed(self.learner, chunk)
        self.fed = hi
        self.history.append(
            {
                **self.point(hi, ran),
                "seen_I": entry["seen_I"] + chunk.n_initial,
                "seen_S": entry["seen_S"] + chunk.n_success,
            }
        )
        return ran

    def save(self, ckpt: Checkpoint, extra: dict) -> None:
        keys = sorted(self.rows, key=lambda k: (self.cfg.methods().index(k[0]), k[1]))
        d = self.behaviours()
        self.parts = [d]  # one part from here on (the same rows)
        ckpt.save(
            {
                "done": self.done,
                "fed": self.fed,
                "history": self.history,
                "start": self.start,
                "elapsed_s": self.elapsed,
            },
            {
                "method": np.array([k[0] for k in keys], dtype=str),
                "task_index": np.array([k[1] for k in keys], dtype=np.int64),
                "solved": np.array([self.rows[k][0] for k in keys], dtype=bool),
                "evaluations": np.array([self.rows[k][1] for k in keys], dtype=np.int64),
                "states": d.states,
                "actions": d.actions,
                "success": d.success,
                "task_seed": d.task_seed,
                "learner": learner_bytes(self.learner, extra),
            },
        )

    @classmethod
    def load(cls, ckpt: Checkpoint, cfg: StreamConfig, device: Any) -> "StreamState":
        from torchbc.learners.dataset import BehaviourSet

        kinds = {
            "method": "U",
            "task_index": "i",
            "solved": "b",
            "evaluations": "i",
            "states": "i",
            "actions": "i",
            "success": "b",
            "task_seed": "i",
            "learner": "u",
        }
        header, z = ckpt.load(kinds)
        st = cls(cfg)
        try:
            cols = [z[k].tolist() for k in ("method", "task_index", "solved", "evaluations")]
            if len({len(c) for c in cols}) != 1:
                raise ValueError("columns of different lengths")
            for m, i, s, e in zip(*cols):
                st.rows[(str(m), int(i))] = (bool(s), int(e))
            st.parts = [BehaviourSet.from_arrays(cfg.target, z)]
            st.fed = int(header["fed"])
            st.history = [dict(h) for h in header["history"]]
            st.start = header.get("start")
            st.elapsed = float(header["elapsed_s"])
        except (KeyError, ValueError, TypeError, UsageError) as e:
            raise ckpt.damaged(type(e).__name__) from None
        st.learner = learner_from_bytes(z["learner"], device, f"checkpoint {ckpt.path!r} learner")
        done = st.done
        full = {(m, i) for m in cfg.methods() for i in range(done)}
        solved = sum(st.rows[("stream", i)][0] for i in range(done)) if set(st.rows) == full else -1
        d = st.behaviours()
        if (
            set(st.rows) != full
            or done != header.get("done")
            or len(d) != 2 * solved
            or not 0 <= st.fed <= done
            or not st.history
            or st.history[-1]["tasks"] != st.fed
        ):
            raise UsageError(f"checkpoint {ckpt.path!r} is inconsistent; start again in another --out")
        return st


# ----------------------------------------------------------------------------- statistics and outputs


def window_curve(solved: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(fraction, stderr, n) at every task index i over tasks max(0, i − window + 1) .. i (a trailing window)."""
    s = np.asarray(solved, dtype=np.float64)
    c = np.concatenate([[0.0], np.cumsum(s)])
    i = np.arange(s.size)
    lo = np.maximum(0, i - window + 1)
    n = i - lo + 1
    p = (c[i + 1] - c[lo]) / n
    return p, np.sqrt(p * (1 - p) / n), n


def segment_edges(tasks: int, segments: int) -> list[tuple[int, int]]:
    """[lo, hi) of each segment: `segments` near-equal consecutive parts (fewer if there are fewer tasks)."""
    k = min(segments, tasks)
    edges = [s * tasks // k for s in range(k + 1)]
    return list(zip(edges[:-1], edges[1:]))


def method_arrays(st: StreamState, tasks: int) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    return {
        m: (
            np.array([st.rows[(m, i)][0] for i in range(tasks)], dtype=bool),
            np.array([st.rows[(m, i)][1] for i in range(tasks)], dtype=np.int64),
        )
        for m in st.cfg.methods()
    }


def wave_rows(st: StreamState, tasks: int, final: "dict | None" = None) -> list[tuple]:
    """stream.csv: one row per wave (final: the last update point, when the learner was fed after the last wave)."""
    cfg = st.cfg
    history = st.history + ([final] if final else [])
    out = []
    for w, lo in enumerate(range(0, tasks, cfg.wave)):
        hi = min(lo + cfg.wave, tasks)
        if any((m, hi - 1) not in st.rows for m in cfg.methods()):
            break
        used = [h for h in history if h["tasks"] <= lo][-1]
        after = [h for h in history if h["tasks"] == hi and h["tasks"] > lo]
        now = after[-1] if after else used
        frac = {m: float(np.mean([st.rows[(m, i)][0] for i in range(lo, hi)])) for m in cfg.methods()}
        out.append(
            (
                w,
                lo,
                hi,
                hi - lo,
                repr(frac["stream"]),
                repr(frac["spirit"]),
                repr(frac["frozen"]) if "frozen" in frac else "",
                used["bc"],
                now["seen_I"],
                now["seen_S"],
                int(bool(after) and after[-1]["updated"]),
            )
        )
    return out


def write_progress_files(st: StreamState, out: str, tasks: int, final: "dict | None" = None) -> None:
    """per_task.csv and stream.csv of the tasks done so far (rewritten after every wave)."""
    from torchbc.fileio import write_csv

    cfg = st.cfg
    done = min(st.done, tasks)
    write_csv(
        os.path.join(out, "per_task.csv"),
        PER_TASK_HEADER,
        [
            (m, i, cfg.seed_of(i), i // cfg.wave, int(st.rows[(m, i)][0]), st.rows[(m, i)][1])
            for m in cfg.methods()
            for i in range(done)
        ],
    )
    write_csv(os.path.join(out, "stream.csv"), STREAM_HEADER, wave_rows(st, done, final))


METHOD_COLOURS = {"stream": "#d62728", "spirit": "#1f77b4", "frozen": "#ff7f0e"}


def stream_figure(cfg: StreamConfig, window: dict, segs: list, seg_curves: dict, dpi: int = 120) -> Any:
    """Top: solved fraction in the moving window against task index; below: solved vs evaluations per segment."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    k = len(segs)
    fig = Figure(figsize=(max(8.0, 3.0 * k), 7.0), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(2, k, (1, k))
    for m, (p, se, _) in window.items():
        x = np.arange(p.size)
        ax.plot(x, 100 * p, lw=1.5, color=METHOD_COLOURS[m], label=m)
        ax.fill_between(x, 100 * (p - se), 100 * (p + se), color=METHOD_COLOURS[m], alpha=0.15, lw=0)
    ax.set_xlim(0, max(1, cfg.tasks - 1))
    ax.set_ylim(0, 100)
    ax.set_xlabel("task index in the stream")
    ax.set_ylabel(f"% solved (last {cfg.window} tasks)")
    ax.set_title(f"{cfg.target}: {cfg.learner} stream, waves of {cfg.wave}", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8, frameon=False)
    for s, (lo, hi) in enumerate(segs):
        a = fig.add_subplot(2, k, k + 1 + s)
        for m, curves in seg_curves.items():
            g, p, se = curves[s]
            a.plot(g, 100 * p, lw=1.3, color=METHOD_COLOURS[m], label=m)
            a.fill_between(g, 100 * (p - se), 100 * (p + se), color=METHOD_COLOURS[m], alpha=0.15, lw=0)
        a.set_ylim(0, 100)
        a.set_xlim(0, cfg.search.max_evals)
        a.set_title(f"tasks {lo}-{hi - 1}", fontsize=9)
        a.set_xlabel("evaluations", fontsize=8)
        if s == 0:
            a.set_ylabel("% solved", fontsize=8)
        a.tick_params(labelsize=7)
        a.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def write_outputs(st: StreamState, out: str, final_learner: Any, final: "dict | None", extra: dict, run: dict) -> dict:
    """Every output of a finished stream; summary.json last (its presence marks a finished stream)."""
    from torchbc.analysis.curves import eval_grid, mcnemar, solved_curve, summary_stats
    from torchbc.experiment.config import to_dict
    from torchbc.fileio import write_atomic, write_csv, write_json
    from torchbc.learners import save_learner
    from torchbc.maze.render import save_figure

    cfg = st.cfg
    tasks = cfg.tasks
    write_progress_files(st, out, tasks, final)
    data = method_arrays(st, tasks)
    segs = segment_edges(tasks, cfg.segments)
    grid = eval_grid(cfg.search.max_evals, cfg.curve_points)
    window = {m: window_curve(s, cfg.window) for m, (s, _) in data.items()}
    seg_curves = {m: [(grid, *solved_curve(s[lo:hi], e[lo:hi], grid)) for lo, hi in segs] for m, (s, e) in data.items()}
    rows = []
    for m, (p, se, n) in window.items():
        rows += [("window", m, "all", i, repr(float(p[i])), repr(float(se[i])), int(n[i])) for i in range(p.size)]
    for m, curves in seg_curves.items():
        for s, (g, p, se) in enumerate(curves):
            n = segs[s][1] - segs[s][0]
            rows += [("evaluations", m, s + 1, int(x), repr(float(a)), repr(float(b)), n) for x, a, b in zip(g, p, se)]
    write_csv(os.path.join(out, "curves.csv"), CURVES_HEADER, rows)
    fig = stream_figure(cfg, window, segs, seg_curves)
    write_atomic(os.path.join(out, "stream.png"), lambda f: save_figure(fig, f, "png"), binary=True)
    os.makedirs(os.path.join(out, "bcs"), exist_ok=True)
    learner_file = f"bcs/{cfg.learner}.safetensors"
    if final_learner is not None:
        save_learner(final_learner, os.path.join(out, learner_file), extra=extra)
    st.behaviours().save(os.path.join(out, DATASET))
    methods = {}
    for m, (s, e) in data.items():
        methods[m] = {
            **summary_stats(s, e),
            "segments": [
                {"segment": i + 1, "first_task": lo, "last_task": hi - 1, **summary_stats(s[lo:hi], e[lo:hi])}
                for i, (lo, hi) in enumerate(segs)
            ],
        }
    lo, hi = segs[-1]
    paired = [
        {
            "a": "stream",
            "b": b,
            "overall": mcnemar(data["stream"][0], data[b][0]),
            "last_segment": {
                "first_task": lo,
                "last_task": hi - 1,
                **mcnemar(data["stream"][0][lo:hi], data[b][0][lo:hi]),
            },
        }
        for b in cfg.methods()[1:]
    ]
    last = final or st.history[-1]
    d = st.behaviours()
    seeds = TEST.seeds(cfg.first_test, tasks)
    summary = {
        "format": SUMMARY_FORMAT,
        "version": 1,
        "domain": cfg.target,
        "learner": cfg.learner,
        "tasks": tasks,
        "wave": cfg.wave,
        "waves": len(range(0, tasks, cfg.wave)),
        "update_every": cfg.every,
        "test_seeds": {"range": TEST.name, "first": seeds.start, "last": seeds.stop - 1},
        "window": cfg.window,
        "segments": [{"segment": i + 1, "first_task": a, "last_task": b - 1} for i, (a, b) in enumerate(segs)],
        "methods": methods,
        "paired_tests": paired,
        "stream_learner": {
            "file": learner_file if final_learner is not None else None,
            "updates": sum(1 for h in st.history[1:] + ([final] if final else []) if h["updated"]),
            "seen_I": last["seen_I"],
            "seen_S": last["seen_S"],
            "from_stream_I": d.n_initial,
            "from_stream_S": d.n_success,
            "bc": "learned" if learned_bc(final_learner) is not None else "spirit",
        },
        "start": st.start,
        "settings": to_dict(cfg),
        "result_hash": result_hash(cfg),
        "files": [
            "per_task.csv",
            "stream.csv",
            "curves.csv",
            "stream.png",
            *([learner_file] if final_learner is not None else []),
            DATASET,
            "tb/",
            CONFIG,
            CHECKPOINT,
            SUMMARY,
        ],
        "run": run,
    }
    write_json(os.path.join(out, SUMMARY), summary)
    return summary


# ----------------------------------------------------------------------------- running


def run_stream(
    cfg: StreamConfig, out: str, executor: Any, start: "Start | None" = None, resume: bool = False, quiet: bool = False
) -> int:
    """The whole stream once its settings are resolved and its --bcs folder checked (`load_start`)."""
    from torch.utils.tensorboard import SummaryWriter

    from torchbc.experiment.config import dump_toml
    from torchbc.experiment.progress import SearchProgress
    from torchbc.experiment.runfolder import peak_rss_mb, prepare_out, versions
    from torchbc.experiment.shards import Shard, blocks, log
    from torchbc.fileio import write_atomic
    from torchbc.learners.dataset import BehaviourSet

    device = executor.local_device
    prepare_out(out, resume, CONFIG)
    ckpt = checkpoint(cfg, out)
    hashes = start.hashes if start else None
    if resume and ckpt.exists():
        st = StreamState.load(ckpt, cfg, device)
        if st.done > cfg.tasks:
            raise UsageError(
                f"--resume --tasks {cfg.tasks}: {out!r} has already done {st.done} tasks, and its learner has "
                f"seen them; allowed: --tasks {st.done} or more"
            )
        if hashes is not None and (st.start or {}).get("sha256") != hashes:
            raise UsageError(
                f"--bcs {cfg.bcs!r} has changed since this stream started in {out!r}; start again in another --out"
            )
        if st.done == cfg.tasks and os.path.isfile(os.path.join(out, SUMMARY)):
            print(f"{out}: stream already finished (summary.json exists); nothing to do")
            return 0
    else:
        st = StreamState(cfg)
        if start is not None:
            st.learner, st.start = start_learner(cfg, start, device)
            st.history = [
                {
                    "tasks": 0,
                    "seen_I": st.start["size_I"],
                    "seen_S": st.start["size_S"],
                    "updated": True,
                    "bc": "learned" if learned_bc(st.learner) is not None else "spirit",
                }
            ]
        else:
            st.history = [{"tasks": 0, "seen_I": 0, "seen_S": 0, "updated": False, "bc": "spirit"}]
    write_atomic(os.path.join(out, CONFIG), lambda f: f.write(dump_toml(cfg)))  # tasks may have changed
    try:
        os.unlink(os.path.join(out, SUMMARY))  # a longer stream: not finished again until its summary is written
    except OSError:
        pass
    frozen = start.learner.to_bc() if start is not None else None
    extra = {"source": cfg.target, "stream": True, "bcs": cfg.bcs or None}
    methods = cfg.methods()
    domain = cfg.domain(cfg.target)
    # the first wave not complete: a partial last wave of a shorter stream is completed (its update comes after)
    first_open = st.done if st.done == cfg.tasks else (st.done // cfg.wave) * cfg.wave
    if not quiet:
        print(
            f"stream: {cfg.tasks} {cfg.target!r} test tasks ({TEST.name}[{cfg.first_test}:"
            f"{cfg.first_test + cfg.tasks}]) in waves of {cfg.wave}, learner {cfg.learner} "
            f"({'from ' + cfg.bcs if cfg.bcs else 'from scratch'}), updated every {cfg.every} tasks; "
            f"methods {', '.join(methods)}; {st.done} tasks already done",
            file=sys.stderr,
        )
    log(executor, quiet)
    remaining = (cfg.tasks - st.done) * len(methods)
    bar = SearchProgress(
        remaining,
        cfg.search.max_evals,
        f"stream {cfg.target}",
        quiet,
        runs_before=len(st.rows),
        solved_before=sum(s for s, _ in st.rows.values()),
    )
    writer = SummaryWriter(os.path.join(out, "tb"), purge_step=first_open + 1)
    t_last = time.perf_counter()
    try:
        for lo in range(first_open, cfg.tasks, cfg.wave):
            hi = min(lo + cfg.wave, cfg.tasks)
            w = lo // cfg.wave
            todo = [i for i in range(lo, hi) if ("stream", i) not in st.rows]
            if not todo:
                continue
            bc = learned_bc(st.learner)
            specs = [("stream", "novelty", bc if bc is not None else "spirit"), ("spirit", "novelty", "spirit")]
            if frozen is not None:
                specs.append(("frozen", "novelty", frozen))
            # the wave's tasks in blocks, one per worker (or a multiple): the learner updates after the whole wave
            shards = [
                Shard(
                    k,
                    domain,
                    tuple((m, cfg.seed_of(i)) for m in methods for i in todo[r.start : r.stop]),
                    tuple(specs),
                    cfg.search,
                    cfg.seed,
                    cfg.dnn,
                    slots=cfg.batch_runs,
                    tag=w,
                )
                for k, r in enumerate(blocks(len(todo), len(todo), executor.parallel))
            ]
            stream_runs = []
            for sh, runs in executor.map(shards, progress=bar.callback):
                bar.shard_done(sh, runs)
                for label, r in runs:
                    st.rows[(label, r.task_seed - cfg.seed_of(0))] = (bool(r.solved), int(r.evaluations))
                    if label == "stream":
                        stream_runs.append(r)
            stream_runs.sort(key=lambda r: r.task_seed)
            st.parts.append(BehaviourSet.from_runs(cfg.target, stream_runs))
            if hi % cfg.every == 0:
                st.update(hi, extra, device)
            now = time.perf_counter()
            st.elapsed += now - t_last
            t_last = now
            # TensorBoard first, then the checkpoint: a kill between the two leaves points past the
            # checkpoint, which the resume's purge_step drops
            for m in methods:
                wave_solved = [st.rows[(m, i)][0] for i in range(lo, hi)]
                writer.add_scalar(f"solved/{m}", float(np.mean(wave_solved)), hi)
                recent = [st.rows[(m, i)][0] for i in range(max(0, hi - cfg.window), hi)]
                writer.add_scalar(f"window/{m}", float(np.mean(recent)), hi)
            writer.add_scalar("learner/seen_I", st.history[-1]["seen_I"], hi)
            writer.add_scalar("learner/seen_S", st.history[-1]["seen_S"], hi)
            writer.flush()
            st.save(ckpt, extra)
            write_progress_files(st, out, cfg.tasks)
            if not quiet:
                msg = f"wave {w + 1}/{len(range(0, cfg.tasks, cfg.wave))} (tasks {lo}-{hi - 1}): " + ", ".join(
                    f"{m} {sum(st.rows[(m, i)][0] for i in range(lo, hi))}/{hi - lo}" for m in methods
                )
                msg += f"; learner has seen |I| = {st.history[-1]['seen_I']}, |S| = {st.history[-1]['seen_S']}"
                if bar.enabled:
                    bar.bar.write(msg, file=sys.stderr)
                else:
                    print(msg, file=sys.stderr)
    finally:
        bar.close()
        writer.close()
    if not quiet:
        print(bar.summary(), file=sys.stderr)
    # the learner written out has seen every wave: the stretch after the last scheduled update too
    final_learner, final = st.learner, None
    if st.fed < cfg.tasks:
        chunk = st.between(st.fed, cfg.tasks)
        final_learner = learner_from_bytes(learner_bytes(st.learner, extra), device, "the stream learner")
        if len(chunk):
            if final_learner is None:
                final_learner = make_stream_learner(cfg, device)
            feed(final_learner, chunk)
        final = {
            "tasks": cfg.tasks,
            "seen_I": st.history[-1]["seen_I"] + chunk.n_initial,
            "seen_S": st.history[-1]["seen_S"] + chunk.n_success,
            "updated": len(chunk) > 0,
            "bc": "learned" if learned_bc(final_learner) is not None else "spirit",
        }
    run = {
        "search_s": round(st.elapsed, 2),
        "device": str(device),
        "ran_on": executor.description,
        "peak_rss_mb": peak_rss_mb(),
        "versions": versions(),
    }
    s = write_outputs(st, out, final_learner, final, extra, run)
    m = s["methods"]
    print(
        f"{cfg.tasks} tasks: "
        + ", ".join(f"{k} {100 * v['solved_fraction']:.1f} ± {100 * v['stderr']:.1f} %" for k, v in m.items())
        + f" solved; learner has seen |I| = {s['stream_learner']['seen_I']}, |S| = {s['stream_learner']['seen_S']}"
        f" -> {out}"
    )
    return 0
