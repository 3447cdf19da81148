"""The settling experiment (torchbc.experiment.settling, `torchbc sensitivity settle`): the
artefact control's BC, and the runner end to end on tiny budgets (2 cells, a few runs and tasks): in chunks
it writes the same files as in one go, every summary records the cell's whole DNN, and bad input is one
error line."""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp

from torchbc.cli.sensitivity import main
from torchbc.core.controllers import DNNConfig
from torchbc.experiment import settling as st
from torchbc.learners import load_learner, make_learner, save_learner
from torchbc.learners.dataset import BehaviourSet
from torchbc.sensors import GOAL_BIT0

CELLS = ["w1_egocentric", "w1_compass"]  # one comparison (the goal frame) and the artefact control
TINY = "[search]\nmax_evals = 4000\n"


# --------------------------------------------------------------------------- the artefact control's BC


def behaviours(rng: np.random.Generator, n: int, patterns: list[int]) -> BehaviourSet:
    """n random behaviours over Complex's 1,024 states whose goal bits are one of `patterns`."""
    low = rng.integers(0, 1 << GOAL_BIT0, (n, 30))
    goal = np.array(patterns)[rng.integers(0, len(patterns), (n, 30))]
    states = (low | (goal << GOAL_BIT0)).astype(np.int32)
    states[:, 25:] = -1
    actions = rng.integers(0, 3, (n, 30)).astype(np.int8)
    actions[:, 25:] = 3
    return BehaviourSet("complex", states, actions, np.arange(n) % 2 == 1, np.arange(n, dtype=np.int64) // 2)


def test_seen_goal_slices_zero_the_slices_no_behaviour_visits(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    data = behaviours(rng, 40, [1, 2])  # north and east only, as a closed maze's compass frame
    x, y = data.spirit(), data.success.astype(int)
    est = make_learner("seen_goals").fit(x, y)
    state = np.arange(1024)
    slice_bits = (state >> GOAL_BIT0) & 15
    want = np.repeat(np.isin(slice_bits, [1, 2]).astype(float), 3)
    assert np.array_equal(est.weights_, want)
    assert est.fit_summary() == {"seen_goal_patterns": [1, 2], "zero_weight_features": int((want == 0).sum())}
    # chunks give fit's weights; a chunk visiting the south slice adds it
    more = behaviours(rng, 6, [4])
    chunked = make_learner("seen_goals").partial_fit(x[:15], y[:15]).partial_fit(x[15:], y[15:])
    assert np.array_equal(chunked.weights_, est.weights_)
    both = sp.vstack([x, more.spirit()], format="csr")
    assert np.array_equal(chunked.partial_fit(more.spirit(), more.success).weights_, make_learner("seen_goals").fit(
        both, np.zeros(both.shape[0])).weights_)  # fmt: skip
    # stored, loaded, and used as a weighted SPIRIT BC over every feature
    save_learner(est, tmp_path / "s.safetensors")
    back = load_learner(tmp_path / "s.safetensors")
    assert np.array_equal(back.weights_, est.weights_)
    assert back.to_bc().w.shape == (1024 * 3,) and float(back.to_bc().w.sum()) == want.sum()
    with pytest.raises(ValueError, match="not SPIRIT features"):
        make_learner("seen_goals").fit(np.zeros((2, 30)), [0, 1])


def test_the_control_is_no_default_learner() -> None:
    from torchbc.learners.registry import default_learners

    assert "seen_goals" not in default_learners()


# --------------------------------------------------------------------------- the runner, end to end


def settle(*argv: str, out: Path, config: Path, capsys=None) -> int:
    code = main(["settle", *argv, "--out", str(out)] + (["--config", str(config)] if argv[0] != "report" else []))
    if capsys is not None:
        capsys.readouterr()
    return code


def first_success(folder: Path) -> int:
    with open(folder / "runs.csv", newline="") as f:
        return next(i for i, r in enumerate(csv.DictReader(f)) if r["solved"] == "1")


RESULT_FILES = ("runs.csv", "dataset.npz", "bcs/i2s.safetensors", "bcs/seen_goals.safetensors", "per_task.csv")


def same_results(a: Path, b: Path, tables: bool = True) -> list[str]:
    """The result files under a and b that differ (or exist in one only); with `tables`, the report's too."""
    names = {p.relative_to(a) for p in a.rglob("*") if p.name in {Path(f).name for f in RESULT_FILES}}
    names |= {p.relative_to(b) for p in b.rglob("*") if p.name in {Path(f).name for f in RESULT_FILES}}
    names |= {Path("table.md"), Path("table.json")} if tables else set()
    return sorted(str(n) for n in names if not ((a / n).is_file() and (b / n).is_file()) or
                  (a / n).read_bytes() != (b / n).read_bytes())  # fmt: skip


@pytest.fixture(scope="module")
def one_go(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("settle")
    cfg = root / "tiny.toml"
    cfg.write_text(TINY)
    out = root / "one"
    argv = ["--cells", *CELLS, "--runs", "6", "--forest-runs", "4", "--tasks", "3", "--forest-tasks", "2"]
    assert settle("run", *argv, "--max-evals", "500", "--threads", "1", "--quiet", out=out, config=cfg) == 0
    return out, cfg


def test_the_experiment_runs_its_cells_with_their_whole_settings(one_go: tuple[Path, Path]) -> None:
    out, _ = one_go
    fields = {f for f in DNNConfig.__dataclass_fields__ if f not in ("n_sensors", "n_actions")}
    for name in CELLS:
        cell = st.CELLS[name]
        for folder in [out / name / f"train_{s}" for s in st.SOURCES] + [out / name / t for t in st.TARGETS]:
            s = json.loads((folder / "summary.json").read_text())
            dnn = s["settings"]["dnn"]
            assert set(dnn) == fields, folder  # every DNN setting is recorded
            assert (dnn["init_weight"], dnn["hidden_bias"], s["settings"]["goal_frame"]) == (
                cell.init_weight, cell.hidden_bias, cell.goal_frame)  # fmt: skip
        methods = json.loads((out / name / "complex_open" / "summary.json").read_text())["methods"]
        assert ("ns_spirit_seen_goals" in methods) == (name == "w1_compass")  # the control: compass only
        forest = json.loads((out / name / "complex_open_forest" / "summary.json").read_text())
        assert list(forest["methods"]) == list(st.FOREST_METHODS) and forest["tasks"] == 2
    # the same test tasks in every cell
    seeds = {name: (out / name / "complex" / "per_task.csv").read_text().split("\n", 1)[1] for name in CELLS}
    assert len({tuple(sorted(line.split(",")[1] for line in s.splitlines())) for s in seeds.values()}) == 1
    text = (out / "table.md").read_text()
    assert "compass vs egocentric goal slices: w1_compass − w1_egocentric" in text
    assert "The artefact control (w1_compass, complex_open)" in text and "south 0, west 0" in text
    for i in ("R1", "R3", "R4", "R5", "R7"):
        assert f"| {i} | " in text
    assert "| R2 |  |  | not measured" in text
    data = json.loads((out / "table.json").read_text())
    assert {c["a"] for c in data["control"]} == {"ns_spirit_seen_goals", "ns_spirit_i2s"}


def test_in_chunks_it_writes_the_files_of_one_go_and_a_rerun_changes_nothing(
    one_go: tuple[Path, Path], tmp_path: Path, capsys
) -> None:
    """One cell (w1_compass: it has the artefact control too) made in chunks of sources, runs, targets and
    tasks equals the same cell made in one go; the report is a function of those files (checked on one_go)."""
    ref, cfg = one_go
    out = tmp_path / "chunks"
    cell = "w1_compass"
    # a first chunk that holds a success (a learner needs one), then the rest
    first = first_success(ref / cell / "train_complex") + 1
    forest = first_success(ref / cell / "train_simple_forest") + 1
    cells = ["--cells", cell, "--quiet", "--threads", "1"]
    assert settle("train", *cells, "--runs", str(first), "--forest-runs", str(forest), out=out, config=cfg) == 0
    assert (
        settle("train", *cells, "--runs", "6", "--forest-runs", "4", "--sources", "complex", out=out, config=cfg) == 0
    )
    assert settle("train", *cells, "--runs", "6", "--forest-runs", "4", out=out, config=cfg) == 0
    ev = [*cells, "--runs", "6", "--forest-runs", "4", "--max-evals", "500"]
    assert settle("evaluate", *ev, "--tasks", "2", "--forest-tasks", "1", out=out, config=cfg) == 0
    assert (
        settle("evaluate", *ev, "--tasks", "3", "--forest-tasks", "2", "--targets", "complex", out=out, config=cfg) == 0
    )
    assert settle("evaluate", *ev, "--tasks", "3", "--forest-tasks", "2", out=out, config=cfg) == 0
    assert same_results(ref / cell, out / cell, tables=False) == []
    before = {p: p.read_bytes() for p in out.rglob("*.csv")}
    assert settle("run", *ev, "--tasks", "3", "--forest-tasks", "2", out=out, config=cfg, capsys=capsys) == 0
    assert {p: p.read_bytes() for p in before} == before  # the run adds the report, and changes no result


def test_a_matching_training_is_reused_and_extended(one_go: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    """--reuse starts a cell from a finished training with the cell's settings but other learners (as the
    sensitivity study's): extended, it equals the training made here from scratch."""
    from torchbc.cli.train import main as train_main

    ref, cfg = one_go
    old = tmp_path / "study" / "w1_compass" / "train_complex"
    n = first_success(ref / "w1_compass" / "train_complex") + 1  # a learner needs a success
    if n >= 6:
        pytest.skip("only the last of the 6 w1_compass source runs solves its task at this budget")
    flags = st.CELLS["w1_compass"].flags()
    argv = ["--source", "complex", "--runs", str(n), "--learners", "i2s", "xs", *flags, "--config", str(cfg)]
    assert train_main([*argv, "--out", str(old), "--quiet", "--threads", "1"]) == 0
    out = tmp_path / "new"
    train = ["--cells", "w1_compass", "--sources", "complex", "--runs", "6", "--quiet", "--threads", "1"]
    assert settle("train", *train, "--reuse", str(tmp_path / "study"), out=out, config=cfg, capsys=capsys) == 0
    for f in ("runs.csv", "dataset.npz", "bcs/i2s.safetensors", "bcs/seen_goals.safetensors"):
        assert (out / "w1_compass" / "train_complex" / f).read_bytes() == (
            ref / "w1_compass" / "train_complex" / f).read_bytes(), f  # fmt: skip
    # a training of another setting is refused, naming the difference
    other = tmp_path / "other"
    shutil.copytree(old, other / "w1_egocentric" / "train_complex")
    code = settle("train", "--cells", "w1_egocentric", "--sources", "complex", "--runs", "6", "--reuse", str(other),
                  out=tmp_path / "new2", config=cfg)  # fmt: skip
    assert code == 2 and "goal_frame" in capsys.readouterr().err


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["train", "--cells", "w2_nowhere"], "unknown cell 'w2_nowhere'; allowed: w1_bias_egocentric"),
        (["evaluate", "--tasks", "0"], "--tasks=0 is out of range"),
        (["train", "--sources", "mars"], "unknown source 'mars'"),
        (["evaluate", "--targets", "simple"], "unknown target 'simple'"),
        (["evaluate", "--cells", "w1_compass"], "needs the BCs of"),
        (["train", "--reuse", "/nonexistent/dir"], "--reuse '/nonexistent/dir' is not a folder"),
        (["report"], "no finished evaluation under"),
    ],
)
def test_bad_input_is_one_error_line(argv: list[str], needle: str, tmp_path: Path, capsys) -> None:
    assert main(["settle", *argv, "--out", str(tmp_path / "s")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and needle in err, err


def test_a_training_whose_bcs_are_in_use_is_not_extended(one_go: tuple[Path, Path], tmp_path: Path, capsys) -> None:
    ref, cfg = one_go
    out = tmp_path / "s"
    shutil.copytree(ref / "w1_compass", out / "w1_compass")
    code = settle("train", "--cells", "w1_compass", "--runs", "7", "--forest-runs", "4", out=out, config=cfg)
    err = capsys.readouterr().err
    assert code == 2 and "has 6 runs and its BCs are already used by complex, complex_open" in err
