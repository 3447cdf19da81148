"""`--workers N`: train.py and evaluate.py search on N worker processes (default: every core the process
may run on) and write the same files for any N, in any order of completion, resumed or not; a worker
that dies is an error that names it; Ctrl-C and a killed command leave no worker behind.

Faults are placed, not timed: TORCHBC_POOL_FAULT makes the worker that takes a given shard kill itself,
stall (so the command cannot finish before the test interrupts it) or raise (torchbc.experiment.pool).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from cli_helpers import ROOT, bar_states, one_line_error, run_here, run_on_terminal
from hypothesis import given
from hypothesis import strategies as st

from torchbc.experiment import executors as executors_mod
from torchbc.experiment import shards as shards_mod
from torchbc.experiment.shards import LocalExecutor, blocks

# The pre-0.2 DNN solves some Simple tasks within 1,500 evaluations, so the files hold solved runs too.
DNN = ["--init-weight", "1", "--mutation-order", "structure_first"]
EVAL = ["--target", "simple", "--methods", "fitness,ns_xy", "--tasks", "6", "--max-evals", "1500", "--batch-runs", "2"]
EVAL += [*DNN, "--quiet"]
EVAL_FILES = ("per_task.csv", "curves.csv", "table.md")
# from training task 6: three of the six tiny source runs solve within 1,500 evaluations (tasks 0-5 none)
TRAIN = ["--source", "simple", "--runs", "6", "--first-task", "6", "--batch-runs", "1", *DNN, "--quiet"]
TRAIN_FILES = ("runs.csv", "dataset.npz", "bcs/i2s.safetensors", "bcs/xs.safetensors", "bcs/autoencoder.safetensors")
TRAIN_FILES += ("figure4.png", "figure5.png")  # drawn by an idle worker while the learners fit
AE = "[search]\nmax_evals = 1500\n[learners.autoencoder]\nepochs = 3\nhidden = [8]\ncode_size = 2\n"


def run(script: str, *args: str, cwd: Path, fault: str = "", **kw) -> subprocess.CompletedProcess:
    env = dict(os.environ, **({"TORCHBC_POOL_FAULT": fault} if fault else {}))
    return subprocess.run(
        [sys.executable, str(ROOT / script), *args], cwd=cwd, capture_output=True, text=True, timeout=600, env=env, **kw
    )


def start(script: str, *args: str, cwd: Path, fault: str) -> subprocess.Popen:
    """The command in a session of its own (a terminal's Ctrl-C goes to its whole process group)."""
    env = dict(os.environ, TORCHBC_POOL_FAULT=fault)
    return subprocess.Popen(
        [sys.executable, str(ROOT / script), *args],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,
    )


def same_files(a: Path, b: Path, names) -> None:
    for n in names:
        assert (a / n).read_bytes() == (b / n).read_bytes(), n


def children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d))
    return out


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state not in ("Z", "X")


def all_gone(pids: list[int], within: float = 10.0) -> bool:
    deadline = time.time() + within
    while any(alive(p) for p in pids) and time.time() < deadline:
        time.sleep(0.05)
    return not any(alive(p) for p in pids)


def wait_for(path: Path, proc: subprocess.Popen, within: float = 300.0) -> None:
    deadline = time.time() + within
    while not path.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    assert path.exists(), proc.communicate(timeout=60)


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    w = tmp_path_factory.mktemp("workers")
    (w / "ae.toml").write_text(AE)
    return w


@pytest.fixture(scope="module")
def one_eval(work) -> Path:
    r = run("evaluate.py", *EVAL, "--workers", "1", "--out", "eval_1", cwd=work)
    assert r.returncode == 0, r.stderr
    assert json.loads((work / "eval_1/summary.json").read_text())["ran_on"] == "this process (cpu)"
    return work / "eval_1"


@pytest.fixture(scope="module")
def one_train(work) -> Path:
    r = run("train.py", *TRAIN, "--config", "ae.toml", "--workers", "1", "--out", "train_1", cwd=work)
    assert r.returncode == 0, r.stderr
    return work / "train_1"


# ----------------------------------------------------------------------------- how work is cut


@given(n=st.integers(0, 500), most=st.integers(1, 80), parallel=st.integers(1, 12))
def test_blocks_cover_the_items_in_order_in_equal_shares_for_the_workers(n: int, most: int, parallel: int) -> None:
    b = blocks(n, most, parallel)
    assert [i for r in b for i in r] == list(range(n))
    assert all(1 <= len(r) <= most for r in b)
    if b:
        assert max(map(len, b)) - min(map(len, b)) <= 1
        fewest = -(-n // most)  # blocks of `most` it takes
        assert len(b) == min(n, -(-fewest // parallel) * parallel)  # the next multiple of the workers, if items allow


def test_the_default_is_every_core_this_process_may_run_on() -> None:
    assert shards_mod.cores() == len(os.sched_getaffinity(0))


# ----------------------------------------------------------------------------- the same files


@pytest.mark.parametrize("workers", [2, 3])
def test_evaluate_writes_the_same_files_for_any_number_of_workers(work, one_eval, workers) -> None:
    out = work / f"eval_{workers}"
    r = run("evaluate.py", *EVAL, "--workers", str(workers), "--out", out.name, cwd=work)
    assert r.returncode == 0, r.stderr
    same_files(one_eval, out, EVAL_FILES)
    ran_on = json.loads((out / "summary.json").read_text())["ran_on"]
    assert ran_on.startswith(f"{workers} worker processes of this machine (cpu, one thread each"), ran_on
    rows = (out / "per_task.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 6 and any(r.split(",")[2] == "1" for r in rows[1:])  # some runs solved


@pytest.mark.parametrize("workers", [2, 3])
def test_train_writes_the_same_files_and_tensorboard_for_any_number_of_workers(work, one_train, workers) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = work / f"train_{workers}"
    r = run("train.py", *TRAIN, "--config", "ae.toml", "--workers", str(workers), "--out", out.name, cwd=work)
    assert r.returncode == 0, r.stderr
    same_files(one_train, out, TRAIN_FILES)

    def scalars(folder: Path) -> dict:
        acc = EventAccumulator(str(folder / "tb" / "collect"))
        acc.Reload()
        return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in acc.Tags()["scalars"]}

    assert scalars(out) == scalars(one_train) and len(scalars(out)["collect/successes"]) == 6


class _Reversed:
    """An executor whose shards finish in reverse order (computed here, handed back last first)."""

    parallel = 3
    description = "reversed"

    def __init__(self, device) -> None:
        self.inner = LocalExecutor(device)
        self.local_device = device

    def map(self, shards, progress=None):
        done = list(self.inner.map(shards, progress))
        assert len(done) > 1
        return iter(done[::-1])

    def close(self) -> None:
        pass


def test_shards_finishing_in_any_order_give_the_same_files(work, one_eval, one_train, monkeypatch, capsys) -> None:
    import torch

    from torchbc.cli.evaluate import main as evaluate_main
    from torchbc.cli.train import main as train_main

    monkeypatch.setattr(executors_mod, "make_executor", lambda *a, **k: _Reversed(torch.device("cpu")))
    assert run_here(evaluate_main, *EVAL, "--out", "eval_rev", cwd=work, capsys=capsys).returncode == 0
    same_files(one_eval, work / "eval_rev", EVAL_FILES)
    r = run_here(train_main, *TRAIN, "--config", "ae.toml", "--out", "train_rev", cwd=work, capsys=capsys)
    assert r.returncode == 0, r.stderr
    same_files(one_train, work / "train_rev", TRAIN_FILES)


# ----------------------------------------------------------------------------- faults


def test_a_killed_worker_is_an_error_that_names_it_and_a_resume_ends_with_the_same_files(work, one_eval) -> None:
    out = work / "eval_kill"
    r = run("evaluate.py", *EVAL, "--workers", "2", "--out", out.name, cwd=work, fault="kill:2")
    one_line_error(r, "error: worker ", "(pid ", "was killed by SIGKILL", "while running shard 2 (simple, ", "--resume")
    assert (out / "checkpoint.npz").exists() and not (out / "summary.json").exists()  # the shards before it kept
    r = run("evaluate.py", "--out", out.name, "--resume", "--workers", "3", "--quiet", cwd=work)
    assert r.returncode == 0, r.stderr
    same_files(one_eval, out, EVAL_FILES)


def test_an_exception_in_a_worker_names_the_worker_and_the_shard(work) -> None:
    r = run("evaluate.py", *EVAL, "--workers", "2", "--out", "eval_raise", cwd=work, fault="raise:1")
    assert r.returncode == 2, r.stderr
    last = r.stderr.strip().splitlines()[-1]
    assert last.startswith("error: worker ") and "failed: RuntimeError: TORCHBC_POOL_FAULT raised this" in last, last
    assert "while running shard 1 (simple, " in last and "Traceback" in r.stderr  # the worker's, for debugging


def test_ctrl_c_stops_every_worker_and_a_resume_ends_with_the_same_files(work, one_train) -> None:
    out = work / "train_int"
    proc = start(
        "train.py", *TRAIN, "--config", "ae.toml", "--workers", "2", "--out", out.name, cwd=work, fault="stall:2"
    )
    wait_for(out / "checkpoint.npz", proc)  # shard 2 never ends, so the command is still searching
    workers = children(proc.pid)
    assert len(workers) == 2, workers
    os.killpg(proc.pid, signal.SIGINT)  # as a terminal's Ctrl-C: to the command and its workers
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 130 and "Traceback" not in err, err
    assert err.strip().splitlines()[-1] == "interrupted; run again with --resume to continue", err
    assert all_gone(workers)
    r = run("train.py", "--out", out.name, "--resume", "--workers", "3", "--quiet", cwd=work)
    assert r.returncode == 0, r.stderr
    same_files(one_train, out, TRAIN_FILES)


def test_a_killed_command_leaves_no_worker_and_resumes_to_the_same_files(work, one_train) -> None:
    out = work / "train_kill"
    proc = start(
        "train.py", *TRAIN, "--config", "ae.toml", "--workers", "3", "--out", out.name, cwd=work, fault="stall:1"
    )
    wait_for(out / "checkpoint.npz", proc)
    workers = children(proc.pid)
    assert len(workers) == 3, workers
    proc.send_signal(signal.SIGKILL)  # the command alone: its workers must not search on, nor keep its lock
    proc.wait(timeout=60)
    assert all_gone(workers)
    r = run("train.py", "--out", out.name, "--resume", "--workers", "2", "--quiet", cwd=work)
    assert r.returncode == 0, r.stderr  # the folder lock ended with the command
    same_files(one_train, out, TRAIN_FILES)


def test_a_shard_that_finishes_before_an_earlier_one_is_checkpointed_at_once(work, one_train) -> None:
    """Shard 0 of the training (source runs 0 and 1) stalls while the other worker finishes shards 1-3:
    each goes into the checkpoint as it finishes, so a kill then loses only shard 0."""
    import numpy as np

    from torchbc.experiment.tasks import TRAIN as RANGE

    out = work / "train_gap"
    proc = start(
        "train.py", *TRAIN, "--config", "ae.toml", "--workers", "2", "--out", out.name, cwd=work, fault="stall:0"
    )
    later = set(RANGE.seeds(6 + 2, 4))  # shards 1-3: blocks(6, 2, 2) = [0, 1], [2, 3], [4], [5] from task 6
    deadline, held = time.time() + 300, set()
    while held != later and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
        try:
            held = {int(s) for s in np.load(out / "checkpoint.npz")["runs"][:, 0]}
        except (OSError, ValueError, KeyError):
            continue
    workers = children(proc.pid)
    proc.send_signal(signal.SIGKILL)
    proc.wait(timeout=60)
    assert held == later, held
    assert all_gone(workers)
    r = run("train.py", "--out", out.name, "--resume", "--workers", "1", cwd=work)
    assert r.returncode == 0, r.stderr
    assert "6 source runs on 'simple'" in r.stderr and "4 already done" in r.stderr, r.stderr
    same_files(one_train, out, TRAIN_FILES)
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(out / "tb" / "collect"))
    acc.Reload()
    assert [e.step for e in acc.Scalars("collect/successes")] == list(range(1, 7))


# ----------------------------------------------------------------------------- progress, memory, flags


def test_the_progress_bar_adds_up_every_worker(work) -> None:
    r = run_on_terminal("train.py", *[a for a in TRAIN if a != "--quiet"], "--config", "ae.toml", "--workers", "2",
                        "--out", "train_bar", cwd=work)  # fmt: skip
    assert r.returncode == 0, r.stderr
    states = [s for s in bar_states(r.stderr) if s.startswith("source runs (simple)")]
    rows = (work / "train_bar" / "runs.csv").read_text().splitlines()[1:]
    total, solved = sum(int(x.split(",")[2]) for x in rows), sum(x.split(",")[1] == "1" for x in rows)
    assert "0%|" in states[0] and "runs 0/6, 0 solved" in states[0], states[0]
    assert "100%|" in states[-1] and f"runs 6/6, {solved} solved" in states[-1], states[-1]
    summary = [line for line in r.stderr.splitlines() if line.startswith("source runs (simple): 6 runs searched")]
    assert summary and f"{total:,} evaluations in " in summary[0]
    assert "shards run in 2 worker processes of this machine" in r.stderr


def test_workers_report_every_generation_and_the_steps_add_up_to_the_results() -> None:
    from torchbc.core.run import Step
    from torchbc.core.search import SearchConfig
    from torchbc.experiment.pool import PoolExecutor
    from torchbc.experiment.shards import Shard, shard_step

    cfg = SearchConfig(max_evals=1500)
    methods = (("fit", "fitness", None), ("xy", "novelty", "xy"))
    work = [Shard(i, "simple", tuple((m, s) for m in ("fit", "xy") for s in (i, i + 3)), methods, cfg, 0, slots=2)
            for i in range(3)]  # fmt: skip
    steps: dict[int, list[Step]] = {}
    ex = PoolExecutor(2)
    handles = list(ex.workers)
    try:
        got = {s.index: res for s, res in ex.map(work, progress=lambda s, st: steps.setdefault(s.index, []).append(st))}
    finally:
        ex.close()
    assert len(handles) == 2 and not [w for w in handles if w.proc.is_alive()]  # closed: every worker ended
    local = {s.index: res for s, res in LocalExecutor(__import__("torch").device("cpu")).map(work)}
    key = lambda res: [(label, r.task_seed, r.solved, r.evaluations, r.best_fitness) for label, r in res]  # noqa: E731
    for s in work:
        assert key(got[s.index]) == key(local[s.index])
        assert sum(steps[s.index], Step()) == shard_step(s, got[s.index])  # exactly
        assert len(steps[s.index]) >= 15  # one per generation: a run not solved within 1,500 takes 15


def _refuse(what: str) -> None:
    from torchbc.errors import UsageError

    raise UsageError(f"refused {what}")


def test_a_call_aside_runs_on_an_idle_worker_or_here_when_asked() -> None:
    import torch

    from torchbc.errors import UsageError
    from torchbc.experiment.pool import PoolExecutor
    from torchbc.experiment.shards import Later, aside

    ex = PoolExecutor(2)
    try:
        a, b = aside(ex, os.getpid), aside(ex, os.getpid)  # both workers busy with one each
        c = aside(ex, os.getpid)  # none idle: here, when asked
        assert isinstance(c, Later)
        pids = {a.result(), b.result()}
        assert pids == {w.proc.pid for w in ex.workers} and c.result() == os.getpid()
        with pytest.raises(UsageError, match="^refused this$"):  # a UsageError keeps its message
            aside(ex, _refuse, "this").result()
    finally:
        ex.close()
    later = aside(LocalExecutor(torch.device("cpu")), _refuse, "later")
    with pytest.raises(UsageError, match="refused later"):  # one process: called when its result is asked for
        later.result()


def test_the_memory_estimate_counts_every_worker(monkeypatch) -> None:
    from torchbc.core.search import SearchConfig
    from torchbc.errors import UsageError
    from torchbc.experiment import resources
    from torchbc.experiment.pool import PoolExecutor
    from torchbc.experiment.settings import RaySettings

    one = resources.estimate(["complex_open_forest"], SearchConfig(), 64, 1000)
    four = one.with_workers(4)
    assert four.total_mb == resources.BASE_MB + 4 * (resources.WORKER_MB + 64 * one.run_mb)
    assert one.total_mb == resources.BASE_MB + 64 * one.run_mb  # one worker searches in the command's process
    room = one.with_workers(2).total_mb + 1  # two fit, three do not
    with pytest.raises(UsageError, match=r"4 workers × 64 runs at once .* --workers 2 or fewer would fit"):
        resources.check_fits(four, room)
    monkeypatch.setattr(resources, "available_mb", lambda: room)
    monkeypatch.setattr(shards_mod, "cores", lambda: 4)
    ex = executors_mod.make_executor(RaySettings(), "cpu", one)  # the default: as many as fit
    try:
        assert isinstance(ex, PoolExecutor) and ex.parallel == 2 and "2 of 4 cores" in ex.description
    finally:
        ex.close()
    with pytest.raises(UsageError, match="--workers 2 or fewer would fit"):
        executors_mod.make_executor(RaySettings(), "cpu", one, workers=3)  # asked for: refused, nothing started
    monkeypatch.setattr(resources, "available_mb", lambda: one.total_mb + 1)
    ex = executors_mod.make_executor(RaySettings(), "cpu", one)
    assert isinstance(ex, LocalExecutor) and "1 of 4 cores" in ex.description


@pytest.mark.parametrize(
    "args, needles",
    [
        (["--workers", "0"], ["--workers 0 is out of range; allowed: 1 to 4096"]),
        (["--workers", "5000"], ["--workers 5000 is out of range"]),
        (["--workers", "two"], ["--workers", "invalid int value"]),
        (["--workers", "2", "--ray", "local"], ["--workers 2 runs shards on this machine's cores", "one of the two"]),
    ],
)
def test_bad_worker_counts_are_one_line_errors(tmp_path, args, needles, capsys) -> None:
    from torchbc.cli.evaluate import main as evaluate_main

    r = run_here(evaluate_main, *EVAL, *args, "--out", "out", cwd=tmp_path, capsys=capsys)
    one_line_error(r, *needles)
    assert not (tmp_path / "out").exists()


@pytest.mark.skipif(shutil.which("taskset") is None, reason="needs taskset (util-linux)")
def test_one_core_means_one_process(work, one_eval) -> None:
    r = subprocess.run(
        ["taskset", "-c", "0", sys.executable, str(ROOT / "evaluate.py"), *EVAL, "--out", "eval_pinned"],
        cwd=work,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    assert json.loads((work / "eval_pinned/summary.json").read_text())["ran_on"] == "this process (cpu)"
    same_files(one_eval, work / "eval_pinned", EVAL_FILES)


def test_tasks_per_shard_reads_the_extent_without_making_a_maze() -> None:
    """The cap on open-maze shards comes from the domain's extent (the same as any of its tasks'), so the
    command's own process makes no maze (and loads no maze kernel) before the workers do."""
    from torchbc.experiment.shards import WORLD_BYTES, tasks_per_shard
    from torchbc.maze import DOMAINS, get_domain

    for name in DOMAINS.names():
        xmin, ymin, xmax, ymax = get_domain(name).task(0).extent
        want = max(1, min(64, WORLD_BYTES // ((xmax - xmin + 1) * (ymax - ymin + 1) * 4 * 16)))
        assert tasks_per_shard(name, 64) == want, name
    assert tasks_per_shard("complex", 64) == 64 and tasks_per_shard("complex_open_forest", 64) == 19


@pytest.mark.skipif(sys.platform != "linux", reason="workers fork only on Linux")
def test_a_bar_shown_before_does_not_make_the_next_pool_spawn() -> None:
    """tqdm starts a monitor thread with any bar (a disabled one too) and it outlives the bar: with it
    running, every pool after a command's first step spawned its workers (each importing torch again)."""
    code = (
        "import threading\n"
        "from tqdm.auto import tqdm\n"
        "from torchbc.experiment import pool\n"
        "tqdm(total=1, disable=True).close()\n"
        "assert any(t.name == 'tqdm_monitor' for t in threading.enumerate())\n"
        "print(pool._start_method(), threading.active_count())\n"
        "import io\n"
        "bar = tqdm(total=2, file=io.StringIO())\n"  # a later bar still works: tqdm starts another monitor
        "bar.update(2)\n"
        "bar.close()\n"
        "print(bar.n)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert r.stdout.split() == ["fork", "1", "2"]
