"""`torchbc diagnose --stream`: a stream with no update to measure says why it reports "0 updates"."""

from __future__ import annotations

import csv
import json
from pathlib import Path

from cli_helpers import SEARCH, cli

from torchbc.cli.diagnose import main as diagnose_main
from torchbc.cli.diagnose import no_update_reason
from torchbc.cli.stream import main as stream_main

STREAM_CSV = "wave,first_task,tasks_done,wave_tasks,solved_stream,solved_spirit,solved_frozen,stream_bc,seen_I,seen_S,"
STREAM_CSV += "updated_after\n"


def fake_stream(folder: Path, waves: list[str], solved: bool, config: str = "wave = 4\n") -> Path:
    folder.mkdir()
    (folder / "config.toml").write_text(config)
    (folder / "stream.csv").write_text(STREAM_CSV + "".join(w + "\n" for w in waves))
    per_task = ["method,task_index,task_seed,wave,solved,evaluations", f"stream,0,1000000,0,{int(solved)},100"]
    (folder / "per_task.csv").write_text("\n".join(per_task) + "\n")
    return folder


def test_the_reason_is_read_from_the_stream_s_files(tmp_path: Path) -> None:
    assert no_update_reason(str(tmp_path)) == "the stream has finished no wave yet (no stream.csv)"
    not_yet = fake_stream(tmp_path / "a", ["0,0,4,4,0.25,0.25,,spirit,1,1,0"], True, "wave = 4\nupdate_every = 8\n")
    assert no_update_reason(str(not_yet)) == "its learner updates every 8 tasks and the stream has done 4"
    unsolved = fake_stream(tmp_path / "b", ["0,0,4,4,0.0,0.0,,spirit,0,0,0"], False)
    assert no_update_reason(str(unsolved)).startswith("no 'stream' run solved its task in the 4 tasks done")
    fed = fake_stream(tmp_path / "c", ["0,0,4,4,0.25,0.0,,spirit,1,1,1"], True)
    assert no_update_reason(str(fed)) is None


def test_a_stream_that_never_fed_its_learner_says_why(tmp_path: Path) -> None:
    (tmp_path / "stream.toml").write_text(SEARCH)
    args = ("--domain", "complex", "--tasks", "2", "--wave", "2", "--max-evals", "100", "--threads", "1")
    r = cli(stream_main, *args, "--config", "stream.toml", "--out", "st", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    with open(tmp_path / "st" / "per_task.csv") as f:
        assert not [r for r in csv.DictReader(f) if r["method"] == "stream" and r["solved"] == "1"]
    r = cli(diagnose_main, "--stream", "st", "--out", "drift", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "0 updates over 2 tasks (no 'stream' run solved its task in the 2 tasks done" in r.stdout, r.stdout
    s = json.loads((tmp_path / "drift" / "summary.json").read_text())
    assert s["updates"] == 0 and s["no_updates_because"].startswith("no 'stream' run solved")
