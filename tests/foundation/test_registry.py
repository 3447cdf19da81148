"""The registries are the only place a new concept is added: a learner defined here, in the
test file, is registered and then trained, saved, loaded and evaluated through train.py and
evaluate.py without touching the package; every registry lists its known names on a typo."""

from __future__ import annotations

import csv
import json
from numbers import Real
from pathlib import Path

import numpy as np
import pytest
import torch
from sklearn.base import BaseEstimator, TransformerMixin
from sklearn.utils._param_validation import Interval
from sklearn.utils.validation import check_is_fitted, validate_data

from torchbc.core.bcs import BCS, WeightedBC, get_bc
from torchbc.core.scorers import SCORERS, get_scorer
from torchbc.errors import UsageError
from torchbc.experiment.methods import get_method, method_names
from torchbc.learners import LEARNERS, load_learner, make_learner, register_learner
from torchbc.maze import DOMAINS, get_domain


class SuccessVisits(TransformerMixin, BaseEstimator):
    """A toy learner: weight 1 + bonus on every SPIRIT feature some successful behaviour touched, 1 elsewhere."""

    _parameter_constraints: dict = {"bonus": [Interval(Real, 0, 100, closed="both")]}

    def __init__(self, bonus: float = 3.0) -> None:
        self.bonus = bonus

    def fit(self, X, y):
        X = validate_data(self, X, accept_sparse="csr", dtype=np.float64)
        touched = np.asarray((abs(X[np.asarray(y) == 1]) > 0).sum(0)).reshape(-1) > 0
        self.weights_ = 1.0 + self.bonus * touched
        return self

    def transform(self, X):
        check_is_fitted(self)
        return X.multiply(self.weights_[None, :]).tocsr() if hasattr(X, "multiply") else X * self.weights_

    def to_bc(self):
        return WeightedBC("spirit", w=torch.from_numpy(self.weights_ / self.weights_.max()).float())

    def state_tensors(self):
        return {"weights": torch.from_numpy(self.weights_)}, {"touched": int((self.weights_ > 1).sum())}

    def load_state(self, tensors, fitted):
        w = tensors["weights"].numpy()
        if w.shape != (self.n_features_in_,) or int((w > 1).sum()) != fitted["touched"]:
            raise ValueError("weights do not fit")
        self.weights_ = w

    def fit_summary(self):
        return {"touched": int((self.weights_ > 1).sum())}


@pytest.fixture
def visits():
    entry = register_learner(SuccessVisits, name="visits", method="ns_visits")
    try:
        yield entry
    finally:
        LEARNERS.pop("visits")


def test_a_learner_defined_outside_the_package_trains_and_evaluates(tmp_path: Path, visits, capsys) -> None:
    from torchbc.cli.common import _held
    from torchbc.cli.evaluate import main as evaluate_main
    from torchbc.cli.train import main as train_main

    (tmp_path / "cfg.toml").write_text("[learners.visits]\nbonus = 5.0\n")
    held = len(_held)
    try:
        assert (
            train_main(
                [
                    "--source",
                    "simple",
                    "--runs",
                    "3",
                    "--learners",
                    "visits",
                    "--config",
                    str(tmp_path / "cfg.toml"),
                    "--out",
                    str(tmp_path / "t"),
                    "--quiet",
                    "--threads",
                    "1",
                ]
            )
            == 0
        )
        summary = json.loads((tmp_path / "t" / "summary.json").read_text())
        assert summary["learners"]["visits"]["settings"] == {"bonus": 5.0}
        assert summary["learners"]["visits"]["touched"] > 0
        est = load_learner(tmp_path / "t" / "bcs" / "visits.safetensors")
        assert isinstance(est, SuccessVisits) and est.bonus == 5.0 and est.weights_.max() == 6.0
        assert "ns_visits" in method_names() and get_method("ns_visits").learner == "visits"
        assert (
            evaluate_main(
                [
                    "--target",
                    "simple",
                    "--bcs",
                    str(tmp_path / "t"),
                    "--methods",
                    "ns_visits",
                    "fitness",
                    "--tasks",
                    "2",
                    "--max-evals",
                    "300",
                    "--out",
                    str(tmp_path / "e"),
                    "--quiet",
                    "--threads",
                    "1",
                ]
            )
            == 0
        )
    finally:
        while len(_held) > held:
            _held.popitem()[1].close()
    with open(tmp_path / "e" / "per_task.csv") as f:
        rows = list(csv.DictReader(f))
    assert sorted({r["method"] for r in rows}) == ["fitness", "ns_visits"] and len(rows) == 4
    # a bad value of the new learner's own setting is a one-line error naming it
    (tmp_path / "bad.toml").write_text("[learners.visits]\nbonus = -1.0\n")
    assert (
        train_main(["--learners", "visits", "--config", str(tmp_path / "bad.toml"), "--out", str(tmp_path / "t2")]) == 2
    )
    err = capsys.readouterr().err.strip().splitlines()[-1]
    assert "visits" in err and "bonus" in err and not (tmp_path / "t2").exists()


def test_every_registry_names_the_known_entries_on_a_typo() -> None:
    cases = [
        (lambda: get_domain("compelx"), DOMAINS),
        (lambda: get_bc("spirt"), BCS),
        (lambda: get_scorer("noveltee"), SCORERS),
        (lambda: make_learner("i2z"), LEARNERS),
        (lambda: get_method("ns_spirt"), method_names()),
    ]
    for call, known in cases:
        with pytest.raises(UsageError) as e:
            call()
        assert all(name in str(e.value) for name in known), str(e.value)


def test_a_learner_registered_by_reference_is_imported_when_first_used() -> None:
    entry = register_learner(f"{__name__}:SuccessVisits", name="visits_ref", method="ns_visits_ref")
    try:
        assert "cls" not in entry.__dict__  # nothing resolved at registration
        assert entry.cls is SuccessVisits and entry.settings == ("bonus",)
        assert make_learner("visits_ref", bonus=2.0).bonus == 2.0
        assert entry.settings_class().bonus == 3.0  # the constructor's default
    finally:
        LEARNERS.pop("visits_ref")
    for bad in ("no_colon", "mod:", ":Cls", "a:b:c"):
        with pytest.raises(UsageError, match="package.module:ClassName"):
            register_learner(bad, name="bad_ref", method="ns_bad_ref")
    assert "bad_ref" not in LEARNERS


def test_a_cli_that_fits_no_learner_imports_neither_scikit_learn_nor_scipy_stats() -> None:
    """evaluate.py without --bcs needs only the learners' names (≈ 1.5 s of start-up otherwise, measured)."""
    import subprocess
    import sys

    code = (
        "import sys, torchbc.cli.evaluate, torchbc.cli.train, torchbc.learners as L\n"
        "from torchbc.cli.common import versions\n"
        "v = versions()\n"
        "print(sorted(m for m in ('sklearn', 'scipy.stats') if m in sys.modules), sorted(L.LEARNERS))\n"
        "print(L.I2S.__module__, v['scikit-learn'] != '')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout.splitlines()
    assert out == [
        "[] ['autoencoder', 'i2s', 'schedule', 'seen_goals', 'stepping', 'xs']",
        "torchbc.learners.weights True",
    ]


def test_one_registry_idiom_duplicates_replace_and_lazy_entries() -> None:
    from torchbc.registry import Registry

    reg: Registry = Registry("thing")
    reg.register("a", 1)
    with pytest.raises(UsageError, match="thing 'a' is already registered"):
        reg.register("a", 2)
    reg.register("a", 2, replace=True)
    reg.register("later", "torchbc.learners.weights:I2S", lazy=True)
    assert reg.names() == ("a", "later") and "later" in reg and len(reg) == 2
    assert reg.get("a") == 2 and reg["a"] == 2
    from torchbc.learners.weights import I2S

    assert reg.get("later") is I2S  # imported when first read
    with pytest.raises(UsageError, match="unknown thing 'b'; known: a, later"):
        reg.get("b")
    with pytest.raises(UsageError, match="module:attribute"):
        reg.register("bad", "no_colon", lazy=True)
    reg.register("gone", "torchbc.nothing_here:X", lazy=True)
    with pytest.raises(UsageError, match="cannot be loaded"):
        reg.get("gone")
    assert reg.pop("gone") == "torchbc.nothing_here:X" and "gone" not in reg


def test_every_registry_refuses_a_taken_name_unless_replaced() -> None:
    from torchbc.core.bcs import XyBC, register_bc
    from torchbc.core.scorers import FitnessScorer, register_scorer
    from torchbc.experiment.methods import BASELINES, register_method
    from torchbc.maze import register_domain

    taken = [
        lambda **k: register_domain(get_domain("complex"), **k),
        lambda **k: register_bc(XyBC, **k),
        lambda **k: register_scorer(FitnessScorer, **k),
        lambda **k: register_learner("torchbc.learners.weights:I2S", name="i2s", method="ns_spirit_i2s", **k),
        lambda **k: register_method(BASELINES["ns_xy"], **k),
    ]
    for again in taken:
        with pytest.raises(UsageError, match="already registered"):
            again()
    for again in taken[:3] + taken[4:]:
        again(replace=True)  # the same entry again: allowed when asked for
    with pytest.raises(UsageError, match="already registered"):  # a learner's method is taken too
        from torchbc.experiment.methods import MethodEntry

        register_method(MethodEntry("ns_spirit_i2s", "novelty", bc="spirit"))
    assert method_names()[:4] == ("fitness", "ns_xy", "ns_action_history", "ns_spirit")
