"""The progress bar of `train.py` and `evaluate.py`: evaluations done out of the budget still to do.

Each run still to do counts its whole budget (`max_evals`) at the start; when a
run stops early because it solved its task, the budget it left unspent leaves
the total. So the bar moves with every generation, its ETA is an upper bound
that tightens as runs solve, and it reaches 100 % exactly when the last run
ends (`total == done`). Beside it: runs finished and solved, evaluations per
second and the time left (tqdm's rate and ETA).

The bar is drawn only on a terminal (tqdm's `disable=None`) and never with
`--quiet`; the counts are kept either way (from each finished shard's results
when the bar, and so per-generation progress, is off), and `summary()` is one
line about the whole search.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from typing import Any

from torchbc.core.run import Step


class SearchProgress:
    """Counts and (on a terminal) a tqdm bar over the evaluations of `runs` runs of `max_evals` each.

    runs_before / solved_before: runs already finished earlier (a resume), shown in
    the run count but not in the bar. `file`, `disable`: tqdm's (a test may force
    the bar on with disable=False and a file of its own).
    """

    def __init__(
        self,
        runs: int,
        max_evals: int,
        desc: str,
        quiet: bool = False,
        runs_before: int = 0,
        solved_before: int = 0,
        file: Any = None,
        disable: "bool | None" = None,
    ) -> None:
        from tqdm.auto import tqdm

        self.runs = runs
        self.total = runs * max_evals  # evaluations still to do, at most
        self.done = Step()
        self.runs_before, self.solved_before = runs_before, solved_before
        self.t0 = time.perf_counter()
        self.desc = desc
        self.bar = tqdm(
            total=self.total,
            unit=" evals",
            unit_scale=True,
            desc=desc,
            disable=True if quiet else disable,
            file=file,
            dynamic_ncols=True,
            postfix=self._runs_text(),
        )

    @property
    def enabled(self) -> bool:
        """Whether the bar is drawn (then it wants a step per generation)."""
        return not self.bar.disable

    def _runs_text(self) -> str:
        ended = self.runs_before + self.done.ended
        solved = self.solved_before + self.done.solved
        return f"runs {ended}/{self.runs_before + self.runs}, {solved} solved"

    def step(self, shard: Any, step: Step) -> None:
        """Some generations of a shard (the executor's progress callback)."""
        self.done += step
        self.total -= step.unused
        if self.enabled:
            self.bar.total = self.total
            self.bar.set_postfix_str(self._runs_text(), refresh=False)
            self.bar.update(step.evaluations)

    @property
    def callback(self) -> Any:
        """What to give the executor's map: `step` when the bar is drawn, else None (no per-generation work)."""
        return self.step if self.enabled else None

    def shard_done(self, shard: Any, results: Sequence[tuple[Any, Any]]) -> None:
        """A shard's results: counted here when no per-generation steps came for it (bar off)."""
        if not self.enabled:
            from torchbc.experiment.shards import shard_step

            self.step(shard, shard_step(shard, results))

    def close(self) -> None:
        self.bar.close()

    def summary(self) -> str:
        """One line: runs searched and solved, evaluations, time and rate."""
        s = time.perf_counter() - self.t0
        rate = f" ({self.done.evaluations / s:,.0f} evals/s)" if s > 0 and self.done.evaluations else ""
        return (
            f"{self.desc}: {self.done.ended} runs searched, {self.done.solved} solved, "
            f"{self.done.evaluations:,} evaluations in {s:.0f} s{rate}"
        )
