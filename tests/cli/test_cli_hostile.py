"""Hostile command lines and config files (hypothesis): every bad input to train.py and
evaluate.py ends in one line `error: ...`, exit status 2, no traceback, and no output folder."""

from __future__ import annotations

import os
from pathlib import Path

from cli_helpers import one_line_error, run_here
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchbc.experiment.methods import method_names
from torchbc.maze import DOMAINS

METHODS = method_names()

text = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00"), min_size=0, max_size=12)
bad_int = st.one_of(st.integers(max_value=0).map(str), text.filter(lambda t: not t.strip().lstrip("-").isdigit()))
bad_name = text.filter(lambda t: t not in DOMAINS)
bad_ray = text.filter(lambda t: t not in ("", "none", "auto", "local") and ":" not in t)

# (flag, strategy of bad values) for each script; one bad flag per example, plus good ones around it
TRAIN_BAD = [
    ("--source", bad_name),
    ("--runs", bad_int),
    ("--batch-runs", bad_int),
    ("--threads", bad_int),
    ("--workers", bad_int),
    ("--learners", text.filter(lambda t: t.strip(", ") and not set(t.split(",")) <= {"i2s", "xs", "autoencoder"})),
    ("--seed", st.integers(max_value=-1).map(str)),
    ("--config", text.map(lambda t: t + "-missing.toml")),
    ("--ray", bad_ray),
]
EVAL_BAD = [
    ("--target", bad_name),
    ("--tasks", bad_int),
    ("--max-evals", bad_int),
    ("--batch-runs", bad_int),
    ("--workers", bad_int),
    (
        "--methods",
        text.filter(lambda t: t.strip(", ") and not set(x.strip() for x in t.split(",") if x.strip()) <= set(METHODS)),
    ),
    (
        "--first-task",
        st.one_of(
            st.integers(max_value=-1).map(str),
            st.integers(min_value=999_901).map(str),  # with the default 100 tasks: past the test range
            text.filter(lambda t: not t.strip().lstrip("-+").isdigit()),
        ),
    ),
    ("--bcs", text.map(lambda t: "no-" + t)),
    ("--device", text.filter(lambda t: t not in ("cpu", "", "cpu:0"))),
    ("--ray", bad_ray),
]


def hostile(script: str, table, tmp: Path, capsys, data) -> None:
    flag, strategy = data.draw(st.sampled_from(table))
    value = data.draw(strategy)
    from importlib import import_module

    main = import_module(f"torchbc.cli.{script}").main
    out = tmp / f"out{abs(hash((flag, value))) % 10**9}"
    r = run_here(main, flag, value, "--out", str(out), "--quiet", cwd=tmp, capsys=capsys)
    one_line_error(r)
    assert not out.exists(), (flag, value)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_train_rejects_hostile_arguments(tmp_path: Path, capsys, data) -> None:
    hostile("train", TRAIN_BAD, tmp_path, capsys, data)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_evaluate_rejects_hostile_arguments(tmp_path: Path, capsys, data) -> None:
    hostile("evaluate", EVAL_BAD, tmp_path, capsys, data)


toml_value = st.one_of(
    st.integers(-5, 5),
    st.text(max_size=5),
    st.booleans(),
    st.floats(allow_nan=False),
    st.lists(st.integers(-2, 2), max_size=3),
)


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    key=st.sampled_from(
        [
            "runs",
            "runz",
            "search.k",
            "search.pop_size",
            "search.popsize",
            "learners.names",
            "learners.i2s.lam",
            "learners.autoencoder.hidden",
            "source",
            "batch_runs",
            "seed",
        ]
    ),
    value=toml_value,
)
def test_train_configs_with_wrong_values_are_refused_by_key(tmp_path: Path, capsys, key: str, value) -> None:
    from torchbc.cli.train import main
    from torchbc.experiment.config import _toml_value

    section, _, name = key.rpartition(".")
    body = (f"[{section}]\n" if section else "") + f"{name} = {_toml_value(value)}\n"
    cfg = tmp_path / "c.toml"
    cfg.write_text(body, encoding="utf-8")
    out = tmp_path / "out"
    good = {  # values that are valid for the key: those runs would start, so skip them
        "runs": lambda v: type(v) is int and v >= 1,
        "search.k": lambda v: type(v) is int and v >= 1,
        "search.pop_size": lambda v: False,
        "learners.i2s.lam": lambda v: type(v) in (int, float) and 0 < v <= 32,
        "seed": lambda v: type(v) is int and v >= 0,
        "batch_runs": lambda v: type(v) is int and v >= 1,
        "source": lambda v: isinstance(v, str) and v in DOMAINS,
        "learners.names": lambda v: False,
        "learners.autoencoder.hidden": lambda v: isinstance(v, list) and all(type(x) is int and x >= 1 for x in v),
    }
    if good.get(key, lambda v: False)(value):
        return
    r = run_here(main, "--config", str(cfg), "--out", str(out), cwd=tmp_path, capsys=capsys)
    one_line_error(r)
    assert not os.path.exists(out)
