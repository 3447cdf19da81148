"""Settings declared once: each setting's help and whether it affects results live in its field
(`torchbc.setting`); the flags' help, the resume checks (NOT_RESULTS) and the checkpoint hash's
later-added keys are generated from there."""

from __future__ import annotations

import argparse
import dataclasses
import importlib

import pytest

from torchbc.setting import added_later, flag_help, not_results, setting, setting_help


def flags_of_every_command() -> list[tuple[type, str, str]]:
    """(settings class, key, flag) of every add_setting flag of the commands that run searches."""
    import torchbc.cli.common as common

    seen = []
    original = common.add_setting

    def spy(p, flag, cls, key, help=None, **kw):
        seen.append((cls, key, flag))
        return original(p, flag, cls, key, help, **kw)

    mp = pytest.MonkeyPatch()
    try:
        mp.setattr(common, "add_setting", spy)
        for name in ("train", "evaluate", "stream", "diagnose"):
            importlib.import_module(f"torchbc.cli.{name}").build_parser()
    finally:
        mp.undo()
    return seen


def test_every_flag_of_a_setting_has_its_help_declared_with_the_setting() -> None:
    flags = flags_of_every_command()
    assert len(flags) > 30
    for cls, key, flag in flags:
        assert setting_help(cls, key), f"{flag}: {cls.__name__}.{key} declares no help"
        assert flag_help(cls, key)


def test_a_flag_without_help_takes_the_declared_one_with_its_default() -> None:
    from torchbc.cli.common import Parser, add_setting
    from torchbc.experiment.diagnose import DiagnoseConfig
    from torchbc.experiment.settings import TrainConfig

    p = Parser(prog="x")
    add_setting(p, "--runs", TrainConfig, "runs")
    add_setting(p, "--max-evals", DiagnoseConfig, "search.max_evals")
    add_setting(p, "--hidden-bias", TrainConfig, "dnn.hidden_bias", action=argparse.BooleanOptionalAction)
    text = p.format_help()
    assert "number of source runs (default 200)" in text
    assert "evaluation budget per run (default 2,000)" in text  # the subclass's default, not SearchConfig's
    assert p.parse_args(["--runs", "7", "--no-hidden-bias"]).runs == 7


def test_what_a_resume_may_change_is_generated_from_the_fields() -> None:
    """The same keys as the hand-written tuples they replace, so every result hash stays what it was."""
    from torchbc.experiment import checkpoint, diagnose, evaluate, stream, train

    assert set(train.NOT_RESULTS) == {
        "batch_runs",
        "runs",
        "ray",
        "learners.autoencoder.replay_size",
        "learners.autoencoder.partial_epochs",
    }
    assert set(evaluate.NOT_RESULTS) == {"batch_runs", "tasks", "ray"}
    assert set(stream.NOT_RESULTS) == {"batch_runs", "tasks", "ray", "window", "segments", "curve_points"}
    assert set(diagnose.NOT_RESULTS) == {"batch_runs", "ray"}
    assert checkpoint.ADDED_LATER == {"dnn.hidden_bias": False}


@dataclasses.dataclass(frozen=True)
class Inner:
    a: int = setting(1, help="a")
    b: bool = setting(True, help="b", before=False)


@dataclasses.dataclass(frozen=True)
class Outer:
    inner: Inner = setting(default_factory=Inner, help="inner")
    n: int = setting(3, help="n", results=False)
    table: dict = setting(default_factory=dict, help="t", not_results=lambda: ("x.y",))


@dataclasses.dataclass(frozen=True)
class Sub(Outer):
    n: int = setting(4, help="n, here a result")


def test_the_declarations_walk_nested_settings_and_subclasses() -> None:
    assert not_results(Outer) == ("n", "table.x.y") and not_results(Sub) == ("table.x.y",)
    assert added_later(Outer) == {"inner.b": False}
    assert flag_help(Sub, "n") == "n, here a result (default 4)" and flag_help(Outer, "inner.a") == "a (default 1)"
