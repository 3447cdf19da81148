"""Every shipped config loads into its settings class, and the paper runner works end to end on a tiny budget."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import pytest
from cli_helpers import ROOT

from torchbc.experiment.config import load_config
from torchbc.experiment.settings import EvalConfig, TrainConfig

CONFIGS = sorted((ROOT / "configs").glob("*.toml"))


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.name)
def test_shipped_configs_load(path: Path) -> None:
    cls = TrainConfig if path.name.startswith("train_") else EvalConfig
    cfg = load_config(cls, path)
    if cls is TrainConfig:
        assert cfg.source in path.name or path.name == "train_quick.toml"
    else:
        assert cfg.targets


def test_paper_config_pairs_targets_with_the_papers_sources() -> None:
    cfg = load_config(EvalConfig, ROOT / "configs" / "paper.toml")
    assert len(cfg.targets) == 6 and cfg.pairing == "paper" and cfg.tasks >= 200


def test_paper_runner_trains_evaluates_and_combines(tmp_path: Path, capsys) -> None:
    from torchbc.cli.paper import main

    argv = [
        "run",
        "--tasks",
        "2",
        "--train-runs",
        "8",  # simple_open_forest's first 6 training tasks go unsolved with today's DNN: 8 give some successes
        "--max-evals",
        "300",
        "--targets",
        "simple,simple_open_forest",
        "--out",
        str(tmp_path / "p"),
        "--quiet",
    ]
    assert main(argv) == 0
    out = tmp_path / "p"
    s = json.loads((out / "summary.json").read_text())
    assert [t["target"] for t in s["targets"]] == ["simple", "simple_open_forest"]
    forest = s["targets"][1]["methods"]
    assert {"ns_spirit_i2s@simple_forest", "ns_spirit_i2s@simple_open_forest"} <= set(forest)
    assert (out / "figure6.png").is_file() and (out / "table.md").is_file()
    from torchbc.cli.claims import main as claims_main

    assert (
        claims_main(["--eval", str(out), "--train", str(out / "train_complex"), "--out", str(out / "claims.md")]) == 0
    )
    text = (out / "claims.md").read_text()
    for claim in (
        "ns_spirit_i2s is best",
        "simple_forest beat those trained on simple_open_forest",
        "Figure 4",
        "Figure 5",
    ):
        assert claim in text
    assert claims_main(["--eval", str(out / "simple")]) == 2  # a single-target folder is not a combined evaluation
    # a second run finds every step finished and only recombines
    assert main(argv) == 0
    capsys.readouterr()
    # with more tasks it extends the evaluations (keeping their rows) and leaves the trainings as they are
    before = (out / "simple" / "per_task.csv").read_text().splitlines()
    train_before = (out / "train_complex" / "summary.json").read_text()
    assert main([*argv[:2], "3", *argv[3:]]) == 0
    assert json.loads((out / "simple" / "summary.json").read_text())["tasks"] == 3
    after = (out / "simple" / "per_task.csv").read_text().splitlines()
    assert set(before) <= set(after) and len(after) - 1 == 3 * (len(before) - 1) // 2
    assert (out / "train_complex" / "summary.json").read_text() == train_before
    capsys.readouterr()
    assert main(["run", "--tasks", "0", "--out", str(tmp_path / "q")]) == 2
    assert "--tasks=0 is out of range" in capsys.readouterr().err


def test_paper_runner_trains_each_source_to_the_data_size(tmp_path: Path, capsys, monkeypatch) -> None:
    """Without --train-runs a source is trained to |I| + |S| >= its size: the smallest multiple of
    SIZE_STEP runs that gets there, by extending; one that evaluations used is never extended."""
    import torchbc.cli.paper as paper

    monkeypatch.setattr(paper, "SIZE_STEP", 2)
    monkeypatch.setitem(paper.PAPER_DATA_SIZES, "complex", 15)
    out = tmp_path / "p"
    argv = ["run", "--tasks", "1", "--max-evals", "100", "--targets", "simple", "--out", str(out), "--quiet"]
    argv += ["--workers", "1"]  # the runner's steps, not the workers: no pool to start per step
    assert paper.first_runs(7) == 4 and paper.first_runs(8) == 4 and paper.first_runs(15) == 8
    assert paper.main(argv) == 0
    s = json.loads((out / "train_complex" / "summary.json").read_text())
    solved = [r["solved"] == "1" for r in csv.DictReader((out / "train_complex" / "runs.csv").open())]
    runs = s["runs"]
    assert len(solved) == runs and runs % 2 == 0 and runs >= 4 and s["size_I"] + s["size_S"] == 2 * sum(solved)
    assert 2 * sum(solved) >= 15 and 2 * sum(solved[: runs - 2]) < 15  # the smallest multiple that gets there
    assert runs > paper.first_runs(15)  # one of the first 8 tasks goes unsolved, so it was extended at least once
    capsys.readouterr()
    monkeypatch.setitem(paper.PAPER_DATA_SIZES, "complex", 10 * runs)  # out of reach, but "simple" used it
    before = (out / "train_complex" / "summary.json").read_text()
    assert paper.main(argv) == 0
    assert "kept as it is" in capsys.readouterr().err
    assert (out / "train_complex" / "summary.json").read_text() == before
    # moved, its BC paths follow it (relocate), and it extends in the new place
    moved = tmp_path / "moved"
    out.rename(moved)
    rows = (moved / "simple" / "per_task.csv").read_text().splitlines()
    assert paper.main(["relocate", str(moved), "--from", str(out)]) == 0
    assert "files name" in capsys.readouterr().out
    texts = [p.read_text() for p in moved.rglob("*") if p.name in ("config.toml", "summary.json")]
    assert texts and not any(str(out) in t for t in texts) and any(str(moved) in t for t in texts)
    assert paper.main([*argv[:2], "2", *argv[3:-3], "--out", str(moved), "--quiet"]) == 0
    assert set(rows) <= set((moved / "simple" / "per_task.csv").read_text().splitlines())
    assert json.loads((moved / "simple" / "summary.json").read_text())["tasks"] == 2


def test_dnn_section_is_strict_and_reaches_the_search(tmp_path: Path) -> None:
    """[dnn] holds the controllers' settings (design §4.5): read strictly, the domain-set ones refused,
    and what it says is what the search runs with."""
    from torchbc.core.controllers import DNNConfig
    from torchbc.core.run import run_search
    from torchbc.core.search import SearchConfig
    from torchbc.errors import UsageError
    from torchbc.experiment.config import dump_toml, from_dict, load_toml

    (tmp_path / "c.toml").write_text("[dnn]\ninit_weight = 5.0\nmax_hidden = 8\nhidden_bias = false\n")
    cfg = load_config(TrainConfig, tmp_path / "c.toml")
    assert cfg.dnn == DNNConfig(init_weight=5.0, max_hidden=8, hidden_bias=False)
    (tmp_path / "back.toml").write_text(dump_toml(cfg))
    assert from_dict(TrainConfig, load_toml(tmp_path / "back.toml")) == cfg
    assert "n_sensors" not in dump_toml(cfg)
    for bad, needle in [
        ("n_sensors = 16", "unknown key 'dnn.n_sensors'"),
        ("p_weight = 2.0", "p_weight"),
        ("init_weight = 'five'", "dnn.init_weight"),
        ("hidden_bias = 1", "dnn.hidden_bias"),
    ]:
        (tmp_path / "bad.toml").write_text(f"[dnn]\n{bad}\n")
        with pytest.raises(UsageError, match=needle):
            load_config(EvalConfig, tmp_path / "bad.toml")
    small = SearchConfig(max_evals=800)
    seeds = [3, 4, 5, 7]
    one = run_search("simple", seeds, method="fitness", config=small)
    five = run_search("simple", seeds, method="fitness", config=small, dnn=cfg.dnn)
    assert [(r.evaluations, r.best_fitness) for r in one] != [(r.evaluations, r.best_fitness) for r in five]
    assert max(int(r.n_hidden.max()) for r in five) <= 8


def test_dnn_defaults_are_the_papers_appendix() -> None:
    """Paper appendix: weights clamped to [-5, 5], mutation rate 0.1, change range U[-1, 1]; initial weights
    U[-1, 1] and a bias on every new neuron, as the first author's DNN code has them (design §4.5)."""
    from torchbc.core.controllers import DNNConfig

    d = DNNConfig()
    assert (d.init_weight, d.weight_limit, d.p_weight, d.weight_step) == (1.0, 5.0, 0.1, 1.0)
    assert (d.p_add_conn, d.p_del_conn, d.p_add_node, d.p_del_node) == (0.15, 0.05, 0.05, 0.05)
    assert d.mutation_order == "weights_first" and d.hidden_bias is True


def test_goal_frame_setting_changes_the_sensors_not_the_mazes(tmp_path: Path) -> None:
    """goal_frame is a run setting: read strictly, part of the result hash, and it reaches the domain."""
    from torchbc.errors import UsageError
    from torchbc.experiment.evaluate import result_hash

    (tmp_path / "c.toml").write_text('goal_frame = "compass"\n')
    cfg = load_config(EvalConfig, tmp_path / "c.toml")
    assert cfg.goal_frame == "compass" and cfg.domain("complex").goal_frame == "compass"
    assert result_hash(cfg) != result_hash(EvalConfig())
    ego, comp = EvalConfig().domain("complex").task(5), cfg.domain("complex").task(5)
    assert (ego.box == comp.box).all() and ego.goal == comp.goal and comp.goal_frame == "compass"
    (tmp_path / "bad.toml").write_text('goal_frame = "polar"\n')
    with pytest.raises(UsageError, match="'goal_frame' must be one of 'egocentric', 'compass', got 'polar'"):
        load_config(EvalConfig, tmp_path / "bad.toml")
