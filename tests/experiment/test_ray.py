"""`--ray`: train.py and evaluate.py on a real Ray cluster (bound to loopback on this machine).

Sharded runs must write the same files as single-process runs; a worker killed
mid-shard must cost nothing but time; a driver killed mid-way must resume (with
or without Ray) to the same files; bad clusters and missing installs must end in
one line before any compute.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import ROOT, one_line_error, run_script, signal_at_checkpoint
from ray_cluster import LoopbackCluster, free_port

EVAL_FILES = ("per_task.csv", "curves.csv", "table.md")
TRAIN_FILES = ("runs.csv", "bcs/i2s.safetensors", "bcs/xs.safetensors", "bcs/autoencoder.safetensors")
QUIET = ["--quiet", "--threads", "1"]


def both(script: str, args: list[str], local: Path, sharded: Path, ray: list[str], env: dict) -> None:
    """The same run in this process and through Ray, side by side (two cores)."""
    cmd = [sys.executable, str(ROOT / script), *args]
    a = subprocess.Popen(
        [*cmd, "--out", str(local)], cwd=local.parent, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    b = subprocess.run(
        [*cmd, "--out", str(sharded), "--ray", *ray],
        cwd=local.parent,
        env=env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    _, err = a.communicate(timeout=600)
    assert a.returncode == 0, err
    assert b.returncode == 0, b.stderr


def same_files(a: Path, b: Path, names) -> None:
    for n in names:
        assert (a / n).read_bytes() == (b / n).read_bytes(), n


def same_dataset(a: Path, b: Path) -> None:
    za, zb = np.load(a / "dataset.npz"), np.load(b / "dataset.npz")
    for k in ("states", "actions", "success", "task_seed"):
        np.testing.assert_array_equal(za[k], zb[k])


# ----------------------------------------------------------------------------- on a cluster

pytest.importorskip("ray", reason="Ray is not installed (pip install 'torchbc[ray]')")


@pytest.fixture(scope="module")
def cluster():
    c = LoopbackCluster(cpus=2)
    yield c
    c.stop()


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("ray")


@pytest.fixture(scope="module")
def trained(cluster, work):
    """The same tiny training twice: in this process and through Ray."""
    args = ["--source", "simple", "--runs", "6", "--batch-runs", "2", *QUIET]
    both("train.py", args, work / "train_local", work / "train_ray", [cluster.address], cluster.env)
    assert "Ray cluster" in json.loads((work / "train_ray" / "summary.json").read_text())["ran_on"]
    return work / "train_local", work / "train_ray"


def test_train_through_ray_equals_single_process(trained):
    a, b = trained
    same_files(a, b, TRAIN_FILES)
    same_dataset(a, b)


def test_evaluate_through_ray_equals_single_process(cluster, work, trained):
    args = [
        "--target",
        "simple",
        "--bcs",
        str(trained[0]),
        "--methods",
        "fitness,ns_xy,ns_spirit_i2s,ns_autoencoder",
        "--tasks",
        "4",
        "--batch-runs",
        "2",
        "--max-evals",
        "400",
        *QUIET,
    ]
    a, b = work / "eval_local", work / "eval_ray"
    # 'auto' finds the cluster through RAY_ADDRESS (cluster.env), as Ray resolves it
    both("evaluate.py", args, a, b, ["auto"], cluster.env)
    assert "Ray cluster (auto): 1 node(s), 2 CPUs" in json.loads((b / "summary.json").read_text())["ran_on"]
    same_files(a, b, EVAL_FILES)


def test_worker_killed_mid_shard_is_rerun(cluster, work):
    args = [
        "--target",
        "complex",
        "--methods",
        "fitness,ns_xy",
        "--tasks",
        "8",
        "--batch-runs",
        "4",
        "--max-evals",
        "1500",
        *QUIET,
    ]
    a, b = work / "kill_local", work / "kill_ray"
    local = subprocess.Popen(
        [sys.executable, str(ROOT / "evaluate.py"), *args, "--out", str(a)],
        cwd=work,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    sharded = subprocess.Popen(
        [sys.executable, str(ROOT / "evaluate.py"), *args, "--out", str(b), "--ray", cluster.address],
        cwd=work,
        env=cluster.env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    killed = None
    deadline = time.time() + 120
    while killed is None and sharded.poll() is None and time.time() < deadline:
        busy = cluster.shard_workers()
        if busy:
            killed = busy[0]
            os.kill(killed, signal.SIGKILL)
        time.sleep(0.02)
    out, err = sharded.communicate(timeout=600)
    assert local.wait(timeout=600) == 0, local.stderr.read()
    assert killed is not None, "no shard was seen running"
    assert sharded.returncode == 0, err
    same_files(a, b, EVAL_FILES)
    rows = (b / "per_task.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 8  # every (method, task) once: none lost, none twice


@pytest.mark.slow  # CI keeps the Ray worker kill above; a killed driver's resume is the workers' and the CLIs' too
def test_driver_killed_resumes_without_ray_to_the_same_files(cluster, work):
    args = [
        str(ROOT / "evaluate.py"),
        "--target",
        "simple",
        "--methods",
        "fitness,ns_xy",
        "--tasks",
        "6",
        "--batch-runs",
        "1",
        "--max-evals",
        "400",
        *QUIET,
    ]
    a, b = work / "resume_local", work / "resume_mixed"
    local = subprocess.Popen(
        [sys.executable, *args, "--out", str(a)], cwd=work, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    proc = signal_at_checkpoint(
        [*args, "--out", str(b), "--ray", cluster.address], work, b / "checkpoint.npz", signal.SIGKILL, env=cluster.env
    )
    proc.wait(timeout=300)
    assert local.wait(timeout=600) == 0, local.stderr.read()
    assert (b / "checkpoint.npz").exists() and not (b / "summary.json").exists()
    r = subprocess.run(
        [sys.executable, *args, "--out", str(b), "--resume", "--ray", "none"], cwd=work, capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    same_files(a, b, EVAL_FILES)


def test_unreachable_address_fails_fast(cluster, tmp_path):
    t0 = time.time()
    r = run_script(
        "evaluate.py",
        "--target",
        "simple",
        "--tasks",
        "2",
        "--ray",
        f"127.0.0.1:{free_port()}",
        "--out",
        str(tmp_path / "o"),
        cwd=tmp_path,
        env=cluster.env,
    )
    one_line_error(r, "cannot reach a Ray cluster")
    assert time.time() - t0 < 60 and not (tmp_path / "o").exists()


def test_cuda_on_a_cluster_without_gpus(cluster, tmp_path):
    r = run_script(
        "train.py",
        "--source",
        "simple",
        "--runs",
        "2",
        "--device",
        "cuda",
        "--ray",
        cluster.address,
        "--out",
        str(tmp_path / "o"),
        cwd=tmp_path,
        env=cluster.env,
    )
    one_line_error(r, "--device cuda", "0 GPUs")
    assert not (tmp_path / "o").exists()


def test_a_shard_larger_than_any_node_is_refused(cluster, tmp_path):
    r = run_script(
        "evaluate.py",
        "--target",
        "complex_open_forest",
        "--methods",
        "fitness",
        "--tasks",
        "200000",
        "--batch-runs",
        "100000",
        "--ray",
        cluster.address,
        "--out",
        str(tmp_path / "o"),
        cwd=tmp_path,
        env=cluster.env,
    )
    one_line_error(r, "a shard needs about", "lower --batch-runs")
    assert not (tmp_path / "o").exists()


def test_cluster_without_torchbc_on_the_workers(tmp_path):
    bare = LoopbackCluster(cpus=1, hide=("torchbc",))
    try:
        r = run_script(
            "evaluate.py",
            "--target",
            "simple",
            "--tasks",
            "2",
            "--ray",
            bare.address,
            "--out",
            str(tmp_path / "o"),
            cwd=tmp_path,
            env=bare.env,
        )
    finally:
        bare.stop()
    one_line_error(r, "cannot import torchbc", "install torchbc on every node")
    assert not (tmp_path / "o").exists()


def test_a_port_that_is_not_ray_gives_up_after_the_connect_timeout(tmp_path):
    """Something listens (so the TCP check passes) but never speaks Ray: the watchdog ends the
    wait after ray.connect_timeout_s with one line, before anything is written."""
    import socket
    import threading

    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen(16)
    server.settimeout(0.5)
    held, stop = [], threading.Event()

    def accept() -> None:
        while not stop.is_set():
            try:
                held.append(server.accept()[0])
            except OSError:
                pass

    threading.Thread(target=accept, daemon=True).start()
    cfg = tmp_path / "ray.toml"
    cfg.write_text(f'[ray]\naddress = "127.0.0.1:{server.getsockname()[1]}"\nconnect_timeout_s = 3.0\n')
    try:
        t0 = time.time()
        r = run_script(
            "evaluate.py",
            "--target",
            "simple",
            "--tasks",
            "2",
            "--config",
            str(cfg),
            "--out",
            str(tmp_path / "o"),
            cwd=tmp_path,
            env={**os.environ, "RAY_AUTH_MODE": "disabled"},
        )
    finally:
        stop.set()
        server.close()
        for c in held:
            c.close()
    one_line_error(r, "did not accept this process within 3 s")
    assert time.time() - t0 < 60 and not (tmp_path / "o").exists()


PROGRESS_SCRIPT = """
import json, sys
import torch
from torchbc.core.run import Step
from torchbc.core.search import SearchConfig
from torchbc.experiment.distributed import LocalExecutor, RayExecutor, Shard, shard_step
from torchbc.experiment.settings import RaySettings

cfg = SearchConfig(max_evals=40000)
methods = (("fit", "fitness", None), ("spirit", "novelty", "spirit"))
shards = [  # Simple Forest 14 is solved at once, 8 later, 0 and 5 not within 1,500 (tests/core/test_search.py):
    # the first shard's two unsolved tasks run 400 generations per method: long enough for news every 0.5 s
    # to reach the driver before the shard ends, even with the suite loading both cores (20,000 was not)
    Shard(i, "simple_forest", tuple((m, s) for m in ("fit", "spirit") for s in seeds), methods, cfg, 0, slots=2)
    for i, seeds in enumerate([(0, 5), (8, 14)])
]
key = lambda res: [(label, r.task_seed, r.solved, r.evaluations, r.best_fitness) for label, r in res]
local = {s.index: key(res) for s, res in LocalExecutor(torch.device("cpu")).map(shards)}
ex = RayExecutor(RaySettings(address=sys.argv[1]), "cpu")
steps, exact = {}, True
try:
    got = {}
    for s, res in ex.map(shards, progress=lambda s, st: steps.setdefault(s.index, []).append(st)):
        got[s.index] = key(res)
        exact &= sum(steps[s.index], Step()) == shard_step(s, res)
finally:
    ex.close()
print(json.dumps({"same": got == local, "exact": exact, "steps": [len(steps[s.index]) for s in shards]}))
"""


def test_progress_comes_back_from_ray_workers_during_a_shard_and_adds_up_exactly(cluster, tmp_path):
    """With a progress callback, each shard's worker reports its generations through the driver's
    progress actor while it runs; the driver's correcting step at the shard's end makes the steps add
    up exactly to its results; and the results equal a single-process run's."""
    r = subprocess.run(
        [sys.executable, "-c", PROGRESS_SCRIPT, cluster.address],
        cwd=tmp_path,
        env=cluster.env,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert r.returncode == 0, r.stderr
    got = json.loads(r.stdout.strip().splitlines()[-1])
    assert got["same"] and got["exact"], got
    assert sum(got["steps"]) > len(got["steps"]), got  # news arrived before the shards ended, not only at the end
