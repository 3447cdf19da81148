"""BC learners behind one interface (design §7), looked up in one registry.

Every learner is a scikit-learn transformer fitted on behaviours (rows of SPIRIT
vectors, `y == 1` for the success set S, anything else for the initial set I):
`fit(X, y)` returns the learner, `transform(X)` maps behaviours into the learned
space, and `to_bc()` gives a `torchbc.core.bcs.BC` that `run_search` uses exactly
like a hand-made one. `save_learner` / `load_learner` store them as safetensors
(no code can run when a file is loaded). `LEARNERS` (torchbc.learners.registry)
names them for train.py, evaluate.py and configs.

    from torchbc.learners import make_learner
    i2s = make_learner("i2s", lam=8).fit(X, y)
    results = run_search("complex", seeds, bc=i2s.to_bc())
"""

from __future__ import annotations

import importlib
from typing import Any

from torchbc.learners.registry import LEARNERS, LearnerEntry, get_learner, learner_name, make_learner, register_learner
from torchbc.learners.store import load_learner, save_learner

# By reference: the classes (and scikit-learn) are imported when first used, not by every CLI that
# only needs the learners' names (evaluate.py without --bcs never does).
register_learner("torchbc.learners.weights:I2S", name="i2s", method="ns_spirit_i2s", settings=("lam",), default=True)
register_learner("torchbc.learners.weights:XS", name="xs", method="ns_spirit_xs", settings=("lam",), default=True)
register_learner(
    "torchbc.learners.autoencoder:SpiritAutoencoder",
    name="autoencoder",
    method="ns_autoencoder",
    default=True,
    fit_unused=("replay_size", "partial_epochs"),  # a stream's partial_fit reads them, fit never (design 7.5)
)
# A control, not fitted unless named (`--learners ... seen_goals`): SPIRIT with zero weight on the goal slices
# the source never showed (torchbc.learners.goal_mask; the settling experiment's artefact control).
register_learner(
    "torchbc.learners.goal_mask:SeenGoalSlices", name="seen_goals", method="ns_spirit_seen_goals", settings=()
)
# BCs that change during a run (docs/beyond.md): I2S then XS, and stages learned from successful lineages
# (the stepping learner needs a training that recorded lineages: train.py does when it is among the learners).
register_learner(
    "torchbc.learners.staged:ScheduleLearner",
    name="schedule",
    method="ns_spirit_schedule",
    settings=("lam", "switch_evals", "n_stages"),
)
register_learner(
    "torchbc.learners.stepping:SteppingStones",
    name="stepping",
    method="ns_spirit_stepping",
    settings=("lam", "n_stages", "toward"),
)

_LAZY = {
    "SeenGoalSlices": "torchbc.learners.goal_mask",
    "I2S": "torchbc.learners.weights",
    "XS": "torchbc.learners.weights",
    "SpiritAutoencoder": "torchbc.learners.autoencoder",
    "EncoderBC": "torchbc.learners.autoencoder",
    "ScheduleLearner": "torchbc.learners.staged",
    "SteppingStones": "torchbc.learners.stepping",
}


def __getattr__(name: str) -> Any:
    """The learner classes, imported on first access (PEP 562)."""
    if name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "EncoderBC",
    "I2S",
    "LEARNERS",
    "LearnerEntry",
    "ScheduleLearner",
    "SeenGoalSlices",
    "SpiritAutoencoder",
    "SteppingStones",
    "XS",
    "get_learner",
    "learner_name",
    "load_learner",
    "make_learner",
    "register_learner",
    "save_learner",
]
