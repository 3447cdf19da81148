"""Fitting a training's learners on its (I, S) data (design §7): each learner saved under bcs/, and the
slow ones on idle worker processes while this process fits the others. Where a learner is fitted
changes nothing it writes (tests/test_workers.py compares the files for 1, 2 and N workers)."""

from __future__ import annotations

import os
import shutil
import sys
import time
from typing import Any

import numpy as np

from torchbc.experiment.settings import TrainConfig
from torchbc.learners.dataset import BehaviourSet


def fit_learner(
    name: str,
    params: dict,
    pop_size: int,
    data: BehaviourSet,
    x: Any,
    y: np.ndarray,
    out: str,
    device: Any,
    quiet: bool,
) -> dict:
    """Fit learner `name` with `params` on (I, S) (SPIRIT rows `x`, `y == 1` for S; lineages of populations
    of `pop_size` for a learner that fits on them), save it under bcs/ and return its facts.

    A module-level function whose arguments pickle, so an idle worker process can fit one learner while
    this process fits the others (`fit_learners`); where it runs changes nothing it writes.
    """
    from torchbc.learners import get_learner, save_learner

    os.makedirs(os.path.join(out, "bcs"), exist_ok=True)
    extra = {"source": data.domain, "n_states": data.n_states, "n_initial": data.n_initial, "n_success": data.n_success}
    entry = get_learner(name)
    t0 = time.perf_counter()
    tb = os.path.join(out, "tb", name)
    # where and how it runs, for the learners that take it (never what it learns)
    # (a progress bar only on a terminal, like the search's: tqdm's disable=None)
    runtime = {"device": str(device), "log_dir": tb, "progress": not quiet and sys.stderr.isatty()}
    accepted = entry.cls().get_params()
    runtime = {k: v for k, v in runtime.items() if k in accepted}
    if "log_dir" in runtime:
        shutil.rmtree(tb, ignore_errors=True)  # a refit after an interruption logs its loss afresh
    est = entry.make(**params, **runtime)
    if getattr(entry.cls, "fits_lineages", False):  # fitted on the lineages (docs/beyond.md), not on (I, S)
        est.fit(*entry.cls.training_data(data, pop_size))
    else:
        est.fit(x, y)
    save_learner(est, os.path.join(out, "bcs", f"{name}.safetensors"), extra=extra)
    if hasattr(est, "stages"):  # a BC that changes during a run: what each stage emphasises
        from torchbc.experiment.beyond import draw_stages

        draw_stages(est, name, data.domain, out)
    f: dict = {"settings": params, "file": f"bcs/{name}.safetensors", "fit_s": round(time.perf_counter() - t0, 3)}
    if hasattr(est, "fit_summary"):
        f.update(est.fit_summary())
    return f


def fit_learners(
    cfg: TrainConfig, data: BehaviourSet, x: Any, y: np.ndarray, out: str, device: Any, quiet: bool, executor=None
) -> dict:
    """Fit every configured learner and save it under bcs/: {name: its facts}, in the configured order.

    With an executor that has idle workers, the learners whose fit is slow (`slow_fit`, an MLP's
    epochs) go to them first and this process fits the others meanwhile.
    """
    from torchbc.experiment.shards import Later, aside
    from torchbc.learners import get_learner

    names = list(cfg.learners.names)
    slow = [n for n in names if getattr(get_learner(n).cls, "slow_fit", False)]
    params = {n: dict(cfg.learners.params_of(n)) for n in names}
    args = (cfg.search.pop_size, data, x, y, out, device, quiet)
    pending = {n: aside(executor, fit_learner, n, params[n], *args) for n in slow} if executor is not None else {}
    done = {n: fit_learner(n, params[n], *args) for n in names if n not in pending or isinstance(pending[n], Later)}
    done.update({n: p.result() for n, p in pending.items() if n not in done})
    return {n: done[n] for n in names}
