"""BC learners behind one interface (SPEC §6).

Every learner is a scikit-learn transformer fitted on behaviours (rows of SPIRIT
vectors, `y == 1` for the success set S, anything else for the initial set I):
`fit(X, y)` returns the learner, `transform(X)` maps behaviours into the learned
space, and `to_bc()` gives a `torchbc.core.bcs.BC` that `run_search` uses exactly like
a hand-made one. `save_learner` / `load_learner` store them as safetensors (no
code can run when a file is loaded).

    from torchbc.learners import make_learner
    i2s = make_learner("i2s", lam=8).fit(X, y)
    results = run_search("complex", seeds, bc=i2s.to_bc())
"""

from __future__ import annotations

from typing import Any

from torchbc.errors import UsageError, check_choice
from torchbc.learners.autoencoder import EncoderBC, SpiritAutoencoder
from torchbc.learners.store import load_learner, save_learner
from torchbc.learners.weights import I2S, XS

LEARNERS: dict[str, type] = {"i2s": I2S, "xs": XS, "autoencoder": SpiritAutoencoder}


def learner_name(est: Any) -> str:
    for name, cls in LEARNERS.items():
        if type(est) is cls:
            return name
    raise UsageError(f"{type(est).__name__} is not a registered learner; known: {', '.join(LEARNERS)}")


def make_learner(name: str, **params: Any):
    """A new, unfitted learner of the registered `name` with `params` (unknown ones are an error)."""
    cls = LEARNERS[check_choice("learner", name, tuple(LEARNERS))]
    est = cls()
    allowed = est.get_params()
    bad = sorted(set(params) - set(allowed))
    if bad:
        raise UsageError(f"unknown setting {bad[0]!r} for learner {name!r}; allowed: {', '.join(sorted(allowed))}")
    return est.set_params(**params)


__all__ = [
    "EncoderBC",
    "I2S",
    "LEARNERS",
    "SpiritAutoencoder",
    "XS",
    "learner_name",
    "load_learner",
    "make_learner",
    "save_learner",
]
