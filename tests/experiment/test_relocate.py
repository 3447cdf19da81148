"""torchbc.experiment.relocate: a moved experiment's recorded paths follow it (end to end in
test_configs.py, where a moved paper experiment extends); here the rules on hand-made folders."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from torchbc.errors import UsageError
from torchbc.experiment.relocate import _rewrite, relocate


def test_only_whole_path_components_move() -> None:
    obj = {"/old/a/bcs/i2s.safetensors": "x", "bcs": ["/old/a", "/old/ab", "/older/a"], "n": 3, "s": "/old"}
    got = _rewrite(obj, "/old", "new")
    assert got == {"new/a/bcs/i2s.safetensors": "x", "bcs": ["new/a", "new/ab", "/older/a"], "n": 3, "s": "new"}


def test_a_folder_with_an_unfinished_step_is_refused_and_nothing_changes(tmp_path: Path) -> None:
    (tmp_path / "t").mkdir()
    (tmp_path / "t" / "config.toml").write_text('bcs = ["/old/train_complex"]\n')
    (tmp_path / "t" / "checkpoint.npz").write_bytes(b"")
    with pytest.raises(UsageError, match="an unfinished step"):
        relocate(str(tmp_path), "/old", str(tmp_path))
    assert (tmp_path / "t" / "config.toml").read_text() == 'bcs = ["/old/train_complex"]\n'
    with pytest.raises(UsageError, match="is not a folder"):
        relocate(str(tmp_path / "nope"), "/old", "x")


def test_tensorboard_folders_and_files_without_the_path_are_left_alone(tmp_path: Path) -> None:
    (tmp_path / "tb").mkdir()
    (tmp_path / "tb" / "summary.json").write_text('{"a": "/old/x"}\n')
    (tmp_path / "summary.json").write_text(json.dumps({"folders": ["/old/x"]}) + "\n")
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "summary.json").write_text('{"a": "/elsewhere"}\n')
    assert relocate(str(tmp_path), "/old", "/new") == [str(tmp_path / "summary.json")]
    assert json.loads((tmp_path / "summary.json").read_text()) == {"folders": ["/new/x"]}
    assert (tmp_path / "tb" / "summary.json").read_text() == '{"a": "/old/x"}\n'
