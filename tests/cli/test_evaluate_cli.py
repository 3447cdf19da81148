"""End-to-end tests of `python evaluate.py`: per-task results, curves, figures and
TensorBoard read back, several targets with the paper's source pairing, resume
after a kill, and one-line errors for bad input and untrustworthy BC folders."""

from __future__ import annotations

import csv
import json
import os
import pickle
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_helpers import (
    ROOT,
    bar_states,
    one_line_error,
    run_here,
    run_on_terminal,
    run_with_kills,
    signal_at_checkpoint,
    signal_when,
)

from torchbc.experiment.tasks import TEST, TRAIN

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
TRAIN_TINY = """
runs = 4
first_task = 8
[search]
max_evals = 1500
[learners.autoencoder]
epochs = 3
hidden = [8]
code_size = 2

# The pre-0.2 DNN (design §4.5) from training task 8: its tiny searches solve some of their tasks
# within 1,500 evaluations (on Complex and the forest sources too), which these tests need.
[dnn]
init_weight = 1.0
mutation_order = "structure_first"
"""


def script(name: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / name), *args], cwd=cwd, capture_output=True, text=True, timeout=600
    )


@pytest.fixture(scope="module")
def bcs(tmp_path_factory) -> dict[str, Path]:
    """Two tiny train.py outputs: a closed-maze source and a forest source."""
    tmp = tmp_path_factory.mktemp("bcs")
    (tmp / "t.toml").write_text(TRAIN_TINY)
    out = {}
    for source in ("simple", "simple_forest"):
        r = script("train.py", "--config", "t.toml", "--source", source, "--out", source, "--quiet", cwd=tmp)
        assert r.returncode == 0, r.stderr
        out[source] = tmp / source
    return out


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def tb_scalars(folder: Path) -> dict[str, list[tuple[int, float]]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder))
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


@pytest.fixture(scope="module")
def single(tmp_path_factory, bcs) -> Path:
    tmp = tmp_path_factory.mktemp("eval")
    r = script(
        "evaluate.py",
        "--target",
        "simple",
        "--bcs",
        str(bcs["simple"]),
        "--tasks",
        "5",
        "--max-evals",
        "800",
        "--out",
        "out",
        "--quiet",
        cwd=tmp,
    )
    assert r.returncode == 0, r.stderr
    assert "| ns_spirit_i2s |" in r.stdout
    return tmp / "out"


def test_a_run_that_cannot_fit_in_memory_is_refused_up_front(tmp_path: Path, capsys) -> None:
    r = _evaluate_here(
        "--target",
        "complex_open_forest",
        "--methods",
        "fitness",
        "--tasks",
        "200000",
        "--batch-runs",
        "100000",
        "--out",
        "out",
        cwd=tmp_path,
        capsys=capsys,
    )
    one_line_error(r, "--batch-runs 100000 on 'complex_open_forest' needs about", "GB available", "would fit")
    assert not (tmp_path / "out").exists()


def test_measured_peak_memory_stays_within_the_estimate(single: Path) -> None:
    from torchbc.experiment.config import from_dict, load_toml
    from torchbc.experiment.resources import estimate
    from torchbc.experiment.settings import EvalConfig

    cfg = from_dict(EvalConfig, load_toml(single / "config.toml"))
    peak = json.loads((single / "summary.json").read_text())["peak_rss_mb"]
    assert 100 < peak <= estimate(cfg.targets, cfg.search, cfg.batch_runs, cfg.tasks).total_mb


def test_every_method_runs_on_the_same_held_out_tasks(single: Path) -> None:
    per = rows(single / "per_task.csv")
    methods = ["fitness", "ns_xy", "ns_action_history", "ns_spirit", "ns_spirit_i2s", "ns_spirit_xs", "ns_autoencoder"]
    assert list(dict.fromkeys(r["method"] for r in per)) == methods
    tasks = {m: [int(r["task_seed"]) for r in per if r["method"] == m] for m in methods}
    assert all(t == list(TEST.seeds(0, 5)) for t in tasks.values())
    trained = {
        int(r["task_seed"])
        for r in rows(Path(json.loads((single / "summary.json").read_text())["settings"]["bcs"][0]) / "runs.csv")
    }
    assert not trained & set(tasks["fitness"]) and all(TRAIN.start <= t < TRAIN.stop for t in trained)
    assert all(int(r["evaluations"]) <= 800 for r in per)


def test_curves_summary_and_tensorboard_agree_with_per_task_results(single: Path) -> None:
    per = rows(single / "per_task.csv")
    curves = rows(single / "curves.csv")
    s = json.loads((single / "summary.json").read_text())
    grid = sorted({int(r["evaluations"]) for r in curves})
    assert grid[0] == 0 and grid[-1] == 800 and len(grid) == 101
    tb = tb_scalars(single / "tb")
    for m, stats in s["methods"].items():
        mine = [r for r in per if r["method"] == m]
        solved = np.array([r["solved"] == "1" for r in mine])
        ev = np.array([int(r["evaluations"]) for r in mine])
        c = [r for r in curves if r["method"] == m]
        for r in c:
            e = int(r["evaluations"])
            p = float(np.mean(solved & (ev <= e)))
            assert float(r["solved_fraction"]) == pytest.approx(p)
            assert float(r["stderr"]) == pytest.approx(np.sqrt(p * (1 - p) / len(mine)))
        assert stats["solved_fraction"] == pytest.approx(solved.mean()) and stats["tasks"] == 5
        assert [st for st, _ in tb[f"simple/{m}"]] == grid
        assert [v for _, v in tb[f"simple/{m}"]] == pytest.approx(
            [100 * float(r["solved_fraction"]) for r in c], rel=1e-6
        )
    assert len(s["paired_tests"]) == 21 and all(0 <= t["p_value"] <= 1 for t in s["paired_tests"])
    assert (single / "figure6_simple.png").read_bytes()[:8] == PNG_MAGIC
    assert {"torch", "numpy"} <= set(s["versions"]) and s["test_seeds"]["first"] == TEST.start


def test_several_targets_with_the_paper_pairing(tmp_path: Path, bcs) -> None:
    cfg = tmp_path / "p.toml"
    cfg.write_text(f"""
targets = ["simple_open", "simple_open_forest"]
methods = ["ns_spirit", "ns_spirit_i2s"]
bcs = ["{bcs["simple"]}", "{bcs["simple_forest"]}"]
pairing = "compatible"
tasks = 3
[search]
max_evals = 500
""")
    r = script("evaluate.py", "--config", str(cfg), "--out", "out", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "out"
    for t in ("simple_open", "simple_open_forest"):
        assert (out / t / f"figure6_{t}.png").is_file() and (out / t / "per_task.csv").is_file()
    assert (out / "figure6.png").read_bytes()[:8] == PNG_MAGIC
    s = json.loads((out / "summary.json").read_text())
    by = {x["target"]: x for x in s["targets"]}
    # each target gets the BCs whose sensors fit it: the forest source only for the forest target
    assert by["simple_open"]["methods"]["ns_spirit_i2s"]["source"] == "simple"
    assert by["simple_open_forest"]["methods"]["ns_spirit_i2s"]["source"] == "simple_forest"
    assert {r["target"] for r in rows(out / "curves.csv")} == {"simple_open", "simple_open_forest"}
    assert "simple_open_forest (n=3)" in (out / "table.md").read_text()
    # with pairing = "paper" (design §8) a simple-source BC is not used on simple_open: it needs a complex source
    cfg.write_text(cfg.read_text().replace('"compatible"', '"paper"'))
    r = script("evaluate.py", "--config", str(cfg), "--out", "out2", "--quiet", cwd=tmp_path)
    assert r.returncode == 2 and "'ns_spirit_i2s' on target 'simple_open'" in r.stderr


def test_tensorboard_shows_figure6_and_the_settings_with_each_methods_result(single: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from test_train_cli import hparams, metric_tags

    acc = EventAccumulator(str(single / "tb" / "summary"))
    acc.Reload()
    assert acc.Tags()["images"] == ["figure6/simple"]
    (img,) = acc.Images("figure6/simple")
    assert img.encoded_image_string[:8] == PNG_MAGIC and img.width > 300
    hp = hparams(acc)
    assert hp["command"] == "evaluate" and hp["target"] == "simple" and hp["tasks"] == 5
    s = json.loads((single / "summary.json").read_text())
    assert hp["search.max_evals"] == 800 and hp["bcs"] == s["settings"]["bcs"][0]
    assert set(metric_tags(acc)) == {f"solved/{m}" for m in s["methods"]}
    for m, stats in s["methods"].items():
        assert acc.Scalars(f"solved/{m}")[0].value == pytest.approx(stats["solved_fraction"])


def test_several_targets_also_put_the_combined_figure_in_tensorboard(tmp_path: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    r = script(
        "evaluate.py",
        "--target",
        "simple",
        "complex",
        "--methods",
        "fitness",
        "--tasks",
        "1",
        "--max-evals",
        "100",
        "--quiet",
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    out = tmp_path / "runs" / "evaluate"  # the default for several targets
    acc = EventAccumulator(str(out / "tb" / "summary"))
    acc.Reload()
    assert acc.Tags()["images"] == ["figure6/all_targets"]
    for t in ("simple", "complex"):
        acc = EventAccumulator(str(out / t / "tb" / "summary"))
        acc.Reload()
        assert acc.Tags()["images"] == [f"figure6/{t}"]


def test_without_bcs_and_no_training_only_the_baselines_run_and_it_says_how_to_add_more(tmp_path: Path) -> None:
    """No --bcs and no runs/train_complex: one line names the train.py command, then the baselines run.
    Off a terminal no bar is drawn, but one summary line of the search is printed."""
    r = script("evaluate.py", "--target", "simple", "--tasks", "1", "--max-evals", "100", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    lines = r.stderr.splitlines()
    assert lines[0] == (
        "no learned BCs found, so only the baselines run; torchbc train --source complex "
        "(the paper's source for simple) would add ns_spirit_i2s, ns_spirit_xs, ns_autoencoder; or give --bcs DIR"
    )
    assert "%|" not in r.stderr and any(x.startswith("evaluate simple: 4 runs searched, ") for x in lines)
    out = tmp_path / "runs" / "evaluate_simple"  # the default --out of one target
    assert [m["method"] for m in rows(out / "per_task.csv")] == ["fitness", "ns_xy", "ns_action_history", "ns_spirit"]
    assert json.loads((out / "summary.json").read_text())["settings"]["bcs"] == []


def test_without_bcs_the_default_training_folders_are_used_and_a_resume_keeps_its_own(tmp_path: Path, bcs) -> None:
    """`python train.py --source simple_forest && python evaluate.py --target simple_open_forest` chain: the
    evaluation finds runs/train_simple_forest (the paper's source), says so first, and records it, so a
    resume keeps those BCs even when another default folder appears meanwhile."""
    shutil.copytree(bcs["simple_forest"], tmp_path / "runs" / "train_simple_forest")
    args = ["--target", "simple_open_forest", "--methods", "ns_spirit_i2s", "--max-evals", "100"]
    r = script("evaluate.py", *args, "--tasks", "1", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stderr.splitlines()[0] == (
        "using learned BCs from runs/train_simple_forest (the paper's source for simple_open_forest); "
        "torchbc train --source simple_open_forest would add those from simple_open_forest; give --bcs to choose"
    )
    out = tmp_path / "runs" / "evaluate_simple_open_forest"
    assert json.loads((out / "summary.json").read_text())["settings"]["bcs"] == ["runs/train_simple_forest"]
    assert {m["method"] for m in rows(out / "per_task.csv")} == {"ns_spirit_i2s"}
    # the other source appears (here: the same BCs relabelled)
    other = tmp_path / "runs" / "train_simple_open_forest"
    shutil.copytree(bcs["simple_forest"], other)
    summary = json.loads((other / "summary.json").read_text())
    summary["source"] = "simple_open_forest"
    (other / "summary.json").write_text(json.dumps(summary))
    r = script("evaluate.py", "--target", "simple_open_forest", "--resume", "--tasks", "2", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "learned BCs" not in r.stderr
    assert [m["method"] for m in rows(out / "per_task.csv")] == ["ns_spirit_i2s"] * 2
    # a new evaluation takes both, labelled by source
    r = script("evaluate.py", *args, "--tasks", "1", "--out", "both", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert r.stderr.splitlines()[0].startswith(
        "using learned BCs from runs/train_simple_forest (the paper's source for simple_open_forest) and "
        "runs/train_simple_open_forest (the paper's source for simple_open_forest); give --bcs to choose"
    )
    assert [m["method"] for m in rows(tmp_path / "both" / "per_task.csv")] == [
        "ns_spirit_i2s@simple_forest",
        "ns_spirit_i2s@simple_open_forest",
    ]


def test_an_unfinished_default_training_is_not_used_and_the_line_says_how_to_finish_it(tmp_path: Path) -> None:
    (tmp_path / "runs" / "train_complex").mkdir(parents=True)
    (tmp_path / "runs" / "train_complex" / "config.toml").write_text("")
    r = script("evaluate.py", "--target", "complex", "--methods", "fitness,ns_spirit_xs", cwd=tmp_path)
    one_line_error(r, "'ns_spirit_xs' needs learned BCs", "torchbc train --source complex")
    r = script("evaluate.py", "--target", "complex", "--tasks", "1", "--max-evals", "50", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert "torchbc train --source complex --resume (the paper's source for complex)" in r.stderr.splitlines()[0]


def test_the_bar_on_a_terminal_never_changes_a_result(tmp_path: Path, single: Path, bcs) -> None:
    """The same evaluation as the `single` fixture (run with --quiet: no progress callback), on a terminal."""
    methods = ("ns_spirit", "ns_spirit_i2s")
    args = ["--target", "simple", "--bcs", str(bcs["simple"]), "--tasks", "5", "--max-evals", "800"]
    r = run_on_terminal("evaluate.py", *args, "--methods", ",".join(methods), "--out", "out", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    want = [m for m in rows(single / "per_task.csv") if m["method"] in methods]
    assert rows(tmp_path / "out" / "per_task.csv") == want
    states = [s for s in bar_states(r.stderr) if s.startswith("evaluate simple")]
    assert "/8.00k" in states[0] and "100%|" in states[-1] and "runs 10/10" in states[-1]


KILL_METHODS = ("fitness", "ns_spirit", "ns_autoencoder")  # a baseline, a hand-made and a learned BC
KILL_POINTS = {  # see test_train_cli.KILL_POINTS
    "early": lambda out: (out / "config.toml").exists(),
    "mid-run": lambda out: (out / "checkpoint.npz").exists(),
    "near-the-end": lambda out: (out / "per_task.csv").exists(),
}


@pytest.mark.parametrize("point", list(KILL_POINTS))
def test_resume_after_a_kill_gives_the_same_results(tmp_path: Path, single: Path, bcs, point: str) -> None:
    args = [
        "--target",
        "simple",
        "--bcs",
        str(bcs["simple"]),
        "--tasks",
        "5",
        "--max-evals",
        "800",
        "--out",
        "out",
        "--quiet",
        "--batch-runs",
        "2",
        "--methods",
        ",".join(KILL_METHODS),
    ]
    out = tmp_path / "out"
    signal_when([str(ROOT / "evaluate.py"), *args], tmp_path, lambda: KILL_POINTS[point](out), signal.SIGKILL).wait()
    assert KILL_POINTS[point](out), "finished before the kill point; cannot test resume"
    assert not (out / "summary.json").exists()
    if point == "mid-run":
        with np.load(out / "checkpoint.npz", allow_pickle=False) as z:
            assert 0 < len(z["task_seed"]) < 5 * len(KILL_METHODS)
        r = script("evaluate.py", "--out", "out", "--resume", "--seed", "3", cwd=tmp_path)
        assert r.returncode == 2 and "seed (was 0, now 3)" in r.stderr
    # the fixture ran with torch's default threads (a thread per core), the resume with one
    r = script("evaluate.py", "--out", "out", "--resume", "--quiet", "--threads", "1", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert rows(out / "per_task.csv") == [r for r in rows(single / "per_task.csv") if r["method"] in KILL_METHODS]
    want = [line for line in (single / "curves.csv").read_text().splitlines()[1:] if line.split(",")[1] in KILL_METHODS]
    assert (out / "curves.csv").read_text().splitlines()[1:] == want
    tb = tb_scalars(out / "tb")
    assert len(tb) == len(KILL_METHODS) and all(len(v) == 101 for v in tb.values())


def test_ctrl_c_stops_an_evaluation_cleanly_and_says_how_to_resume(tmp_path: Path, single: Path, bcs) -> None:
    args = [
        "--target",
        "simple",
        "--bcs",
        str(bcs["simple"]),
        "--tasks",
        "5",
        "--max-evals",
        "800",
        "--out",
        "out",
        "--quiet",
        "--batch-runs",
        "2",
        "--methods",
        ",".join(KILL_METHODS),
    ]
    ckpt = tmp_path / "out" / "checkpoint.npz"
    proc = signal_at_checkpoint([str(ROOT / "evaluate.py"), *args], tmp_path, ckpt, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 0:
        pytest.skip("the evaluation finished before the interrupt arrived")
    assert proc.returncode == 130 and "Traceback" not in err and "--resume" in err.strip().splitlines()[-1]
    r = script("evaluate.py", "--out", "out", "--resume", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert rows(tmp_path / "out" / "per_task.csv") == [
        r for r in rows(single / "per_task.csv") if r["method"] in KILL_METHODS
    ]


def test_a_finished_evaluation_extends_to_more_tasks_without_redoing_any(tmp_path: Path, single: Path, bcs) -> None:
    """Test task i is always first_test + i: `--resume --tasks M` adds tasks and keeps the finished ones."""
    r = script(
        "evaluate.py",
        "--target",
        "simple",
        "--bcs",
        str(bcs["simple"]),
        "--tasks",
        "3",
        "--max-evals",
        "800",
        "--methods",
        "fitness,ns_spirit_i2s",
        "--out",
        "out",
        "--quiet",
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    out = tmp_path / "out"
    # mark one finished row, so that a recomputation would show
    lines = (out / "per_task.csv").read_text().splitlines()
    assert lines[1].startswith("fitness,")
    lines[1] = ",".join(lines[1].split(",")[:2] + ["0", "777"])
    (out / "per_task.csv").write_text("\n".join(lines) + "\n")
    r = script("evaluate.py", "--out", "out", "--resume", "--tasks", "5", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    rows_now = rows(out / "per_task.csv")
    assert len(rows_now) == 10 and json.loads((out / "summary.json").read_text())["tasks"] == 5
    assert rows_now[0]["evaluations"] == "777"  # kept, not recomputed
    want = [r for r in rows(single / "per_task.csv") if r["method"] in ("fitness", "ns_spirit_i2s")]
    assert rows_now[1:] == want[1:]
    r = script("evaluate.py", "--out", "out", "--resume", cwd=tmp_path)
    assert r.returncode == 0 and "already finished" in r.stdout


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "args,needles",
    [
        (["--target", "moon"], ["unknown target domain 'moon'", "simple_open"]),
        (["--methods", "ns_xy,ns_magic"], ["unknown method 'ns_magic'", "ns_autoencoder"]),
        (["--methods", "ns_spirit_i2s"], ["needs learned BCs: give --bcs", "torchbc train --source complex"]),
        (["--tasks", "0"], ["tasks=0 is out of range"]),
        (["--max-evals", "0"], ["max_evals=0 is out of range"]),
        (["--first-task", "-1"], ["first_test=-1 is out of range", "allowed: 0 to 999999"]),
        (["--first-task", "999999", "--tasks", "3"], ["test tasks 999999 to 1000001 go past the test range"]),
        (["--test-seeds", "0:3"], ["unrecognized arguments: --test-seeds"]),  # gone: --first-task K --tasks N
        (["--bcs", "nowhere"], ["--bcs 'nowhere' is not a folder"]),
        pytest.param(
            ["--device", "cuda", "--methods", "fitness"],
            ["--device 'cuda': CUDA is not available"],
            marks=pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA"),
        ),
    ],
)
def test_bad_arguments(tmp_path: Path, capsys, args, needles) -> None:
    one_line_error(_evaluate_here(*args, "--out", "out", cwd=tmp_path, capsys=capsys), *needles)
    assert not (tmp_path / "out").exists()


def test_bc_folders_that_serve_no_method_are_refused(tmp_path: Path, capsys, bcs) -> None:
    """An explicit --bcs whose BCs fit none of the targets is an error, not a run of the baselines alone;
    a folder that no requested method needs is simply not used."""
    args = ("--target", "simple_forest", "--bcs", str(bcs["simple"]), "--tasks", "1", "--max-evals", "100")
    r = _evaluate_here(*args, "--out", "out", cwd=tmp_path, capsys=capsys)
    one_line_error(r, f"--bcs {str(bcs['simple'])!r} serves none of the methods on target simple_forest")
    assert "learned on simple (10 sensors) and serve ns_spirit_i2s" in r.stderr and "complex_open" in r.stderr
    assert not (tmp_path / "out").exists()
    r = _evaluate_here(*args, "--methods", "fitness", "--out", "out", "--quiet", cwd=tmp_path, capsys=capsys)
    assert r.returncode == 0, r.stderr
    r = _evaluate_here(*args[:2], "simple", *args[2:], "--out", "both", "--quiet", cwd=tmp_path, capsys=capsys)
    assert r.returncode == 0 and "| ns_spirit_i2s |" in r.stdout, r.stderr  # it serves simple: no error


def test_bcs_trained_with_another_dnn_are_used_with_a_note_naming_the_difference(tmp_path: Path, capsys, bcs) -> None:
    """A learned BC still applies under another DNN (it weights sensor states), but the table would then
    compare more than the BCs: the run says which [dnn] settings differ, and a matching one says nothing."""
    args = ("--target", "simple", "--bcs", str(bcs["simple"]), "--methods", "ns_spirit_i2s", "--tasks", "1")
    args += ("--max-evals", "100", "--quiet")
    r = _evaluate_here(*args, "--init-weight", "5", "--no-hidden-bias", "--out", "other", cwd=tmp_path, capsys=capsys)
    assert r.returncode == 0, r.stderr
    note = [line for line in r.stderr.splitlines() if line.startswith("note: --bcs")]
    assert note == [
        f"note: --bcs {bcs['simple']} was trained with init_weight=1.0, mutation_order=structure_first, "
        "hidden_bias=True; this evaluation searches with init_weight=5.0, mutation_order=weights_first, "
        "hidden_bias=False (give the same DNN flags as its training to compare the BCs alone)"
    ]
    r = _evaluate_here(*args, "--mutation-order", "structure_first", "--out", "same", cwd=tmp_path, capsys=capsys)
    assert r.returncode == 0 and "note:" not in r.stderr, r.stderr


def test_first_task_picks_the_test_tasks(tmp_path: Path, capsys) -> None:
    r = _evaluate_here(
        "--target", "simple", "--methods", "fitness", "--first-task", "7", "--tasks", "2", "--max-evals", "100",
        "--out", "out", "--quiet", cwd=tmp_path, capsys=capsys,
    )  # fmt: skip
    assert r.returncode == 0, r.stderr
    assert [int(x["task_seed"]) for x in rows(tmp_path / "out" / "per_task.csv")] == [TEST.start + 7, TEST.start + 8]


def test_untrustworthy_bc_folders_are_refused_without_running_code(tmp_path: Path, capsys, bcs) -> None:
    def check(folder: Path, *needles: str) -> None:
        one_line_error(_evaluate_here("--bcs", str(folder), "--out", "out", cwd=tmp_path, capsys=capsys), *needles)
        assert not (tmp_path / "out").exists()

    (tmp_path / "empty").mkdir()
    check(tmp_path / "empty", "has no summary.json")
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "summary.json").write_text('{"format": "something else"}')
    check(foreign, "not from torchbc's train.py")
    cut = tmp_path / "cut"
    shutil.copytree(bcs["simple"], cut)
    blob = (cut / "bcs" / "i2s.safetensors").read_bytes()
    (cut / "bcs" / "i2s.safetensors").write_bytes(blob[: len(blob) // 3])
    check(cut, "i2s.safetensors", "not a readable safetensors file")
    compass = tmp_path / "compass"  # BCs learned in the other goal frame weight other sensor states
    shutil.copytree(bcs["simple"], compass)
    summary = json.loads((compass / "summary.json").read_text())
    summary["settings"]["goal_frame"] = "compass"
    (compass / "summary.json").write_text(json.dumps(summary))
    check(compass, "learned with goal_frame 'compass'", "--goal-frame egocentric")
    missing = tmp_path / "missing"
    shutil.copytree(bcs["simple"], missing)
    (missing / "bcs" / "xs.safetensors").unlink()
    check(missing, "listed in summary.json but missing")

    class Boom:
        def __reduce__(self):
            return (os.system, (f"touch {tmp_path / 'pwned'}",))

    evil = tmp_path / "evil"
    shutil.copytree(bcs["simple"], evil)
    (evil / "bcs" / "autoencoder.safetensors").write_bytes(pickle.dumps(Boom()))
    check(evil, "autoencoder.safetensors")
    assert not (tmp_path / "pwned").exists()


def test_forest_bcs_cannot_serve_a_closed_maze_target(tmp_path: Path, capsys, bcs) -> None:
    r = _evaluate_here(
        "--target",
        "complex",
        "--bcs",
        str(bcs["simple_forest"]),
        "--methods",
        "ns_spirit_xs",
        "--out",
        "out",
        cwd=tmp_path,
        capsys=capsys,
    )
    one_line_error(r, "'ns_spirit_xs' on target 'complex' (3072 SPIRIT features)", "196608 features")


def test_help_explains_every_flag(tmp_path: Path) -> None:
    r = script("evaluate.py", "--help", cwd=tmp_path)
    assert r.returncode == 0
    for flag in (
        "--target",
        "--bcs",
        "--methods",
        "--tasks",
        "--first-task",
        "--max-evals",
        "--out",
        "--config",
        "--device",
        "--seed",
        "--resume",
    ):
        assert flag in r.stdout


def _evaluate_here(*args: str, cwd: Path, capsys):
    from torchbc.cli.evaluate import main

    return run_here(main, *args, cwd=cwd, capsys=capsys)


@pytest.mark.slow  # CI runs the three fixed kill points above; this adds kills at random moments
def test_repeated_kills_during_an_evaluation_lose_and_repeat_nothing(tmp_path: Path, single: Path, bcs) -> None:
    fresh = [
        str(ROOT / "evaluate.py"),
        "--target",
        "simple",
        "--bcs",
        str(bcs["simple"]),
        "--tasks",
        "5",
        "--max-evals",
        "800",
        "--methods",
        "fitness,ns_spirit,ns_autoencoder",
        "--batch-runs",
        "2",
        "--out",
        "out",
        "--quiet",
    ]
    resume = [str(ROOT / "evaluate.py"), "--out", "out", "--resume", "--quiet"]
    out = tmp_path / "out"
    kills = run_with_kills(fresh, resume, [0.5, 2.0, 3.5, 5.0, 6.5, 8.0, 10.0, 12.0], tmp_path, out / "config.toml")
    assert kills >= 2
    want = [r for r in rows(single / "per_task.csv") if r["method"] in ("fitness", "ns_spirit", "ns_autoencoder")]
    assert rows(out / "per_task.csv") == want
    assert all(len(v) == 101 for v in tb_scalars(out / "tb").values())
    assert not list(out.rglob("*.tmp"))


def test_a_resume_refuses_bcs_that_changed_since(tmp_path: Path, bcs) -> None:
    """An evaluation's results depend on its BC files' contents, not only their paths: after the training
    folder's I2S is rewritten (as `train.py --resume --runs N` would), extending the evaluation is refused."""
    from torchbc.learners import load_learner
    from torchbc.learners.store import save_learner

    folder = tmp_path / "bcs"
    shutil.copytree(bcs["simple"], folder)
    args = ("--target", "simple", "--bcs", str(folder), "--tasks", "2", "--max-evals", "300")
    r = script("evaluate.py", *args, "--methods", "fitness,ns_spirit_i2s", "--out", "out", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    recorded = json.loads((tmp_path / "out" / "summary.json").read_text())["bc_files"]
    assert str(folder / "bcs" / "i2s.safetensors") in recorded
    est = load_learner(folder / "bcs" / "i2s.safetensors")
    est.set_params(lam=1.0)
    est.weights_ = est.weights_ * 0.5  # other weights in the same place
    save_learner(est, folder / "bcs" / "i2s.safetensors")
    r = script("evaluate.py", "--out", "out", "--resume", "--tasks", "3", "--quiet", cwd=tmp_path)
    assert r.returncode != 0 and "was evaluated with other learned BCs" in r.stderr and "i2s.safetensors" in r.stderr
    assert len(rows(tmp_path / "out" / "per_task.csv")) == 4  # nothing added
