"""benchmarks/i2s_vs_spirit.py: the instrumented search is the search it measures."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import pytest
import torch

from torchbc.core.run import run_search
from torchbc.core.search import SearchConfig
from torchbc.learners import load_learner

ROOT = Path(__file__).resolve().parents[1]
_spec = importlib.util.spec_from_file_location("i2s_vs_spirit", ROOT / "benchmarks" / "i2s_vs_spirit.py")
bench = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(bench)

I2S_FILE = ROOT / "results" / "train_complex" / "bcs" / "i2s.safetensors"


@pytest.mark.skipif(not I2S_FILE.exists(), reason="needs the committed Complex I2S weights")
@pytest.mark.parametrize("driver", ["spirit", "i2s"])
def test_probe_search_matches_run_search(driver):
    torch.set_num_threads(1)
    learners = {"i2s": load_learner(I2S_FILE)}
    # 1_000_034 and 1_000_018 are solved in generations 1 and 3: runs leave the batch part-way
    seeds, gens, dnn = [1_000_000, 1_000_034, 1_000_018], 6, bench.DNNS["pre0.2"]
    rows, results = bench.drive("simple", seeds, learners, driver, gens, dnn, seed=0, max_evals=gens * 100)
    bc = "spirit" if driver == "spirit" else learners["i2s"].to_bc()
    ref = run_search("simple", seeds, bc=bc, config=SearchConfig(max_evals=gens * 100), dnn=dnn, seed=0)
    for r in ref:
        got = results[r.task_seed]
        assert (got.solved, got.evaluations, got.best_fitness) == (r.solved, r.evaluations, r.best_fitness)
    if driver == "spirit":
        assert sum(r.solved for r in ref) >= 2
    probe = [row for row in rows if row["probe"] != "variance"]
    assert probe and all(0.0 <= row["overlap"] <= 1.0 for row in probe)
    assert {row["probe"] for row in probe} == ({"i2s", "xy"} if driver == "spirit" else {"spirit", "xy"})
