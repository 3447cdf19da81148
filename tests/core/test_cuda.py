"""`--device cuda` end to end. Runs only where CUDA is available (skipped elsewhere: the
suite needs no GPU); `benchmarks/gpu_check.sh` runs it with the GPU benchmarks on a lent
GPU machine.

What CUDA must give: every path runs (simulator, controllers, every BC including learned
ones, novelty, the autoencoder's training), the random draws equal the CPU's, results are
well formed, and the learners stay usable on the CPU afterwards. Bit-identical results to
the CPU are not expected (docs/reproducibility.md "Determinism")."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_helpers import ROOT

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device here")


def test_random_draws_are_the_cpus() -> None:
    from torchbc.rng import RunRandom

    a, b = RunRandom([1, 2, 3], "cpu"), RunRandom([1, 2, 3], "cuda")
    for shape in ((4,), (2, 5)):
        np.testing.assert_array_equal(a.rand(*shape).numpy(), b.rand(*shape).cpu().numpy())


@pytest.mark.parametrize("bc", ["xy", "action_history", "spirit", "i2s", "autoencoder"])
def test_every_bc_searches_on_cuda(bc: str) -> None:
    from torchbc.core.run import run_search
    from torchbc.core.search import SearchConfig
    from torchbc.learners import I2S, SpiritAutoencoder
    from torchbc.learners.dataset import BehaviourSet

    cfg = SearchConfig(max_evals=600)
    learner = None
    if bc in ("i2s", "autoencoder"):
        runs = run_search("simple", [11, 12, 13, 14], bc="spirit", config=SearchConfig(max_evals=3000), device="cuda")
        data = BehaviourSet.from_runs("simple", runs)
        assert data.n_success > 0
        learner = (I2S() if bc == "i2s" else SpiritAutoencoder(epochs=3, device="cuda")).fit(
            data.spirit(), data.success
        )
        bc_obj = learner.to_bc()
    else:
        bc_obj = bc
    res = run_search("complex", [1, 2, 3], bc=bc_obj, config=cfg, device="cuda")
    assert [r.task_seed for r in res] == [1, 2, 3]
    assert all(0 < r.evaluations <= 600 for r in res)
    if learner is not None:  # the fitted learner still works on CPU input after a CUDA search
        learner.transform(BehaviourSet.from_runs("simple", runs).spirit())


def test_fitness_search_agrees_with_the_cpu_in_distribution() -> None:
    from torchbc.core.run import run_search
    from torchbc.core.search import SearchConfig

    seeds = list(range(100, 116))
    cfg = SearchConfig(max_evals=2000)
    cpu = run_search("simple", seeds, method="fitness", config=cfg, device="cpu")
    gpu = run_search("simple", seeds, method="fitness", config=cfg, device="cuda")
    same = sum(a.evaluations == b.evaluations and a.solved == b.solved for a, b in zip(cpu, gpu))
    # float32 sums may flip near-ties and let a run diverge; most runs should not
    assert same >= len(seeds) // 2, same


def test_train_and_evaluate_run_on_cuda(tmp_path: Path) -> None:
    def run(*args: str) -> None:
        r = subprocess.run([sys.executable, *args], cwd=tmp_path, capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stderr

    run(str(ROOT / "train.py"), "--source", "simple", "--runs", "8", "--device", "cuda", "--out", "train", "--quiet")
    run(
        str(ROOT / "evaluate.py"),
        "--target",
        "simple",
        "--bcs",
        "train",
        "--tasks",
        "4",
        "--max-evals",
        "1000",
        "--device",
        "cuda",
        "--out",
        "eval",
        "--quiet",
    )
    s = json.loads((tmp_path / "eval" / "summary.json").read_text())
    assert s["device"].startswith("cuda") and len(s["methods"]) == 7
