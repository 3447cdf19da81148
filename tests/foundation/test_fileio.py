"""Atomic writes under the faults users meet: a process killed in the middle of writing a
result or checkpoint leaves the previous file intact and no file a later run trusts."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from torchbc.cli.common import _held, prepare_out
from torchbc.errors import UsageError
from torchbc.fileio import read_csv, write_atomic, write_csv

# writes half of the new content, then waits to be killed
SLOW_WRITER = """
import sys, time
from torchbc.fileio import write_atomic

def write(f):
    f.write("task_seed,solved\\n" + "1,0\\n" * 50_000)
    f.flush()
    time.sleep(60)
    f.write("never\\n")

write_atomic(sys.argv[1], write)
"""


def test_a_kill_in_the_middle_of_a_write_leaves_the_old_file(tmp_path: Path) -> None:
    target = tmp_path / "per_task.csv"
    write_csv(target, ("task_seed", "solved"), [(7, 1)])
    before = target.read_bytes()
    proc = subprocess.Popen([sys.executable, "-c", SLOW_WRITER, str(target)])
    deadline = time.time() + 60
    tmps: list[Path] = []
    while time.time() < deadline and proc.poll() is None:
        tmps = [p for p in tmp_path.glob(".per_task.csv.*.tmp") if p.stat().st_size > 100_000]
        if tmps:
            break
        time.sleep(0.01)
    assert tmps, "the writer never got half-way"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert target.read_bytes() == before  # the kill cost the new content, never the old
    assert [r["task_seed"] for r in read_csv(target, ("task_seed", "solved"), "per_task")] == ["7"]
    # the half-written temporary is clutter a resume removes (it is never read)
    (tmp_path / "config.toml").write_text("")
    prepare_out(str(tmp_path), resume=True, marker="config.toml")
    _held.popitem()[1].close()
    assert not list(tmp_path.glob("*.tmp"))


def test_an_unwritable_folder_is_a_one_line_error(tmp_path: Path) -> None:
    with pytest.raises(UsageError, match="cannot write --out .*missing"):
        write_atomic(tmp_path / "missing" / "x.json", lambda f: f.write("{}"))


# ----------------------------------------------------------------------------- memory


def test_memory_estimate_names_the_batch_size_that_would_fit() -> None:
    from torchbc.core.search import SearchConfig as SearchSettings
    from torchbc.experiment.resources import check_fits, estimate

    est = estimate(["complex_open_forest"], SearchSettings(), batch_runs=1000, total_runs=5000)
    assert est.runs == 1000 and est.total_mb > 20_000
    with pytest.raises(
        UsageError,
        match=r"--batch-runs 1000 on 'complex_open_forest' needs about .* GB .* 8.0 GB "
        r"available; --batch-runs \d+ or less would fit",
    ):
        check_fits(est, 8 * 1024)
    check_fits(est, est.total_mb + 1)  # fits: no error
    check_fits(est, None)  # unknown: no check
    # a batch never holds more runs than there are; bigger searches need more per run
    assert estimate(["complex"], SearchSettings(), 64, 10).runs == 10
    big = SearchSettings(pop_size=400, n_parents=100, archive_max=4000, max_evals=400_000)
    assert estimate(["complex"], big, 64, 64).run_mb > estimate(["complex"], SearchSettings(), 64, 64).run_mb


def test_available_memory_is_read_from_this_machine() -> None:
    from torchbc.experiment.resources import available_mb

    mb = available_mb()
    assert mb is None or 16 < mb < 2**30
