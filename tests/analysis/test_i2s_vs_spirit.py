"""torchbc.analysis.i2s_vs_spirit (`torchbc analyze i2s-vs-spirit`): the instrumented search is the search it
measures, with the committed BCs and the DNN they were trained with."""

from __future__ import annotations

import pytest
import torch
from cli_helpers import ROOT

from torchbc.analysis import i2s_vs_spirit as bench
from torchbc.cli.analyze import dnn_of
from torchbc.core.run import run_search
from torchbc.core.search import SearchConfig
from torchbc.learners import load_learner

BCS = ROOT / "results" / "paper_v2" / "train_complex"  # 0.2's BCs and DNN (the seeds below are theirs)
I2S_FILE = BCS / "bcs" / "i2s.safetensors"


@pytest.mark.skipif(not I2S_FILE.exists(), reason="needs the committed Complex I2S weights")
@pytest.mark.parametrize("driver", ["spirit", "i2s"])
def test_probe_search_matches_run_search(driver):
    torch.set_num_threads(1)
    learners = {"i2s": load_learner(I2S_FILE)}
    # with the committed BCs' DNN (0.2's), SPIRIT solves 1_000_034 in generation 2, I2S 1_000_018 and 1_000_034
    # in generations 3 and 4: runs leave the batch part-way
    seeds, gens, dnn = [1_000_000, 1_000_034, 1_000_018], 6, dnn_of("source", str(BCS))[0]
    rows, results = bench.drive("simple", seeds, learners, driver, gens, dnn, seed=0, max_evals=gens * 100)
    bc = "spirit" if driver == "spirit" else learners["i2s"].to_bc()
    ref = run_search("simple", seeds, bc=bc, config=SearchConfig(max_evals=gens * 100), dnn=dnn, seed=0)
    for r in ref:
        got = results[r.task_seed]
        assert (got.solved, got.evaluations, got.best_fitness) == (r.solved, r.evaluations, r.best_fitness)
    assert sum(r.solved for r in ref) == (1 if driver == "spirit" else 2)
    probe = [row for row in rows if row["probe"] != "variance"]
    assert probe and all(0.0 <= row["overlap"] <= 1.0 for row in probe)
    assert {row["probe"] for row in probe} == ({"i2s", "xy"} if driver == "spirit" else {"spirit", "xy"})


def test_the_dnn_is_the_one_the_bcs_were_trained_with():
    dnn, name = dnn_of("source", str(BCS))
    assert name == "source (0.2)" and (dnn.init_weight, dnn.mutation_order, dnn.hidden_bias) == (
        5.0,
        "weights_first",
        False,
    )


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--tasks", "0"], "--tasks=0 is out of range"),
        (["--domains", "simple_forest"], "has 16 sensors, but --bcs"),
        (["--domains", "moon"], "invalid choice: 'moon'"),
        (["--drivers", "xs"], "invalid choice: 'xs'"),
        (["--bcs", "nowhere"], "--bcs 'nowhere' is not a folder"),
        (["--first-task", "999999", "--tasks", "2"], "go past the test range"),
        (["--source", str(BCS)], "unrecognized arguments: --source"),  # it is --bcs, as everywhere
    ],
)
def test_bad_input_is_one_line_before_any_search(tmp_path, capsys, argv, needle):
    from torchbc.cli.main import main

    bcs = [] if "--bcs" in argv else ["--bcs", str(BCS)]
    assert main(["analyze", "i2s-vs-spirit", *bcs, *argv, "--out", str(tmp_path / "r.json")]) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.splitlines()) == 1 and err.startswith("error: ") and needle in err, err
    assert list(tmp_path.iterdir()) == []
