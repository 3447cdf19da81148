"""The task stream so far (`StreamState`): per-task results, the stream runs' I and S, the learner and its
update history, saved in and loaded from the checkpoint; and the progress files written after every wave
(torchbc.experiment.stream)."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from torchbc.errors import UsageError
from torchbc.experiment.checkpoint import Checkpoint
from torchbc.experiment.stream_config import PER_TASK_HEADER, STREAM_HEADER, StreamConfig
from torchbc.experiment.stream_learner import feed, learned_bc, learner_bytes, learner_from_bytes, make_stream_learner
from torchbc.experiment.tasks import TEST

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
