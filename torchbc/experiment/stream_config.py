"""The task stream's settings (`StreamConfig`), file names and checkpoint (torchbc.experiment.stream)."""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass, replace
from functools import partial

from torchbc.errors import UsageError, check_choice, check_int_range
from torchbc.experiment.checkpoint import CHECKPOINT, Checkpoint
from torchbc.experiment.checkpoint import result_hash as _result_hash
from torchbc.experiment.runfolder import CONFIG, SUMMARY  # noqa: F401  (the run-folder protocol's names)
from torchbc.experiment.settings import LearnerSettings, RunSettings
from torchbc.experiment.tasks import TEST
from torchbc.learners import LEARNERS
from torchbc.maze import DOMAINS
from torchbc.setting import not_results, setting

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


@dataclass(frozen=True)
class StreamConfig(RunSettings):
    """`torchbc stream`: a stream of test tasks whose learned BC is updated as it goes (and RunSettings).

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

    target: str = setting("complex_open", help="domain of the test tasks")
    tasks: int = setting(
        2000,
        results=False,  # a longer stream extends a shorter one: task i is always test task first_test + i
        help="test tasks in the stream",
    )
    first_test: int = setting(0, help="offset of the first task in the test seed range")
    learner: str = setting("i2s", help="the learner the stream learns (its settings in [learners.<name>])")
    bcs: str = setting(
        "",
        help="a train.py output folder: the stream starts from its learner (statistics from its dataset.npz) "
        "and the 'frozen' method runs it unchanged ('': start from scratch)",
    )
    wave: int = setting(64, help="tasks per wave: every method runs on a wave before the learner is updated")
    update_every: int = setting(
        0, help="update the learner after every N tasks, a multiple of the wave (0: after every wave)"
    )
    learners: LearnerSettings = setting(
        default_factory=lambda: LearnerSettings(names=("i2s",)), help="the learner's settings ([learners.<name>])"
    )
    window: int = setting(200, results=False, help="tasks in the moving window of the solved-vs-task curve")
    segments: int = setting(4, results=False, help="parts of the stream reported separately (4: quarters)")
    curve_points: int = setting(101, results=False, help="points of the solved-vs-evaluations curves")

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


NOT_RESULTS = not_results(StreamConfig)
"""Settings a resume may change (their fields say `results=False`): scheduling (batch_runs, ray), the task
count and what is only reported (window, segments, curve_points)."""

result_hash = partial(_result_hash, not_results=NOT_RESULTS)
"""result_hash(cfg): the hash of the settings that determine the results (what a checkpoint must match)."""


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
