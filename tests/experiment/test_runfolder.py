"""The run-folder protocol every pipeline writes its --out by (torchbc.experiment.runfolder): a new,
empty or resumable folder, or with --overwrite a torchbc run folder started again (anything else is
left alone, with a one-line error); and no `.lock` left in a finished folder."""

from __future__ import annotations

from pathlib import Path

import pytest
from cli_helpers import SEARCH, one_line_error, stream

from torchbc.errors import UsageError
from torchbc.experiment.runfolder import LOCK, _held, finish, prepare_out, request_overwrite


def test_overwrite_starts_a_run_folder_again_and_leaves_any_other_folder_alone(tmp_path: Path) -> None:
    run = tmp_path / "run"
    (run / "tb").mkdir(parents=True)
    for name in ("config.toml", "summary.json", "per_task.csv", "tb/events"):
        (run / name).write_text("old")
    with pytest.raises(UsageError, match="is not empty; use --resume .* --overwrite"):
        prepare_out(str(run), resume=False, marker="config.toml")
    prepare_out(str(run), resume=False, marker="config.toml", overwrite=True)
    assert sorted(p.name for p in run.iterdir()) == [LOCK]  # everything else deleted, under the lock
    finish(str(run))
    assert not any(run.iterdir())  # finished: no lock file left

    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "thesis.tex").write_text("keep me")
    for call in (lambda: request_overwrite(str(mine)), lambda: prepare_out(str(mine), False, "config.toml", True)):
        with pytest.raises(UsageError, match="does not look like a torchbc run folder .* nothing in it is deleted"):
            call()
    assert (mine / "thesis.tex").read_text() == "keep me"
    with pytest.raises(UsageError, match="--resume .* or --overwrite .* not both"):
        request_overwrite(str(run), resume=True)
    prepare_out(str(tmp_path / "new"), resume=False, marker="config.toml", overwrite=True)  # nothing there: fine
    finish(str(tmp_path / "new"))
    assert not _held.get(str((tmp_path / "new").resolve()))


def test_a_finished_stream_keeps_no_lock_and_overwrite_runs_it_again(tmp_path: Path) -> None:
    (tmp_path / "s.toml").write_text(SEARCH)
    args = ("--domain", "simple_open", "--tasks", "4", "--wave", "4", "--threads", "1", "--quiet", "--config", "s.toml")
    assert stream(*args, "--out", "s", cwd=tmp_path).returncode == 0
    out = tmp_path / "s"
    assert (out / "summary.json").is_file() and not (out / LOCK).exists()
    before = (out / "per_task.csv").read_text()
    (out / "stale.txt").write_text("from before")
    one_line_error(stream(*args, "--out", "s", cwd=tmp_path), "is not empty", "--overwrite")
    r = stream(*args, "--out", "s", "--overwrite", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert not (out / "stale.txt").exists() and not (out / LOCK).exists()
    assert (out / "per_task.csv").read_text() == before  # started again: the same results
    other = tmp_path / "other"
    other.mkdir()
    (other / "notes.txt").write_text("mine")
    one_line_error(stream(*args, "--out", "other", "--overwrite", cwd=tmp_path), "does not look like a torchbc run")
    assert (other / "notes.txt").read_text() == "mine"
