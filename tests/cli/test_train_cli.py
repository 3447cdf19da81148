"""End-to-end tests of `python train.py`: outputs, TensorBoard read back, resume
after a kill, and one-line errors on bad input (run through subprocess, as a user would)."""

from __future__ import annotations

import csv
import json
import os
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
    run_script,
    run_with_kills,
    signal_at_checkpoint,
    signal_when,
)

from torchbc.learners import load_learner
from torchbc.learners.dataset import BehaviourSet

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

TINY = """
source = "simple"
runs = 6
first_task = 6
batch_runs = 3

[search]
max_evals = 1500

[learners.autoencoder]
epochs = 5
hidden = [16]
code_size = 3

# The pre-0.2 DNN (design §4.5) from training task 6: three of its six tiny searches solve their
# Simple task within 1,500 evaluations, which these tests of files and resumes need.
[dnn]
init_weight = 1.0
mutation_order = "structure_first"
"""


def train(*args: str, cwd: Path, **kw) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, str(ROOT / "train.py"), *args], cwd=cwd, capture_output=True, text=True, timeout=600, **kw
    )


def tiny_config(tmp_path: Path, extra: str = "") -> Path:
    p = tmp_path / "tiny.toml"
    p.write_text(TINY + extra)
    return p


def scalars(folder: Path, tag: str) -> list[tuple[int, float]]:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(folder))
    acc.Reload()
    return [(e.step, e.value) for e in acc.Scalars(tag)]


@pytest.fixture(scope="module")
def trained(tmp_path_factory) -> Path:
    """The tiny training as a user runs it in a shell: no --out (so runs/train_simple), stderr on a
    terminal (so the progress bar is drawn, fed once per generation; what the terminal showed is
    kept in terminal.txt). The resume tests below, run with --quiet and so without any progress
    callback, must end with the same files: progress never changes a result."""
    tmp = tmp_path_factory.mktemp("train")
    # TQDM_MININTERVAL=0 (tqdm's own override): every update drawn, however fast the machine runs the tiny search
    # (with tqdm's 0.1 s an idle machine drew 4 states, too few to tell per-generation progress from per-shard)
    env = dict(os.environ, TQDM_MININTERVAL="0")
    r = run_on_terminal("train.py", "--config", str(tiny_config(tmp)), cwd=tmp, env=env)
    assert r.returncode == 0, r.stderr
    (tmp / "terminal.txt").write_text(r.stderr)
    return tmp / "runs" / "train_simple"


def test_train_writes_every_output(trained: Path) -> None:
    for f in (
        "dataset.npz",
        "runs.csv",
        "summary.json",
        "config.toml",
        "figure4.png",
        "figure5.png",
        "bcs/i2s.safetensors",
        "bcs/xs.safetensors",
        "bcs/autoencoder.safetensors",
    ):
        assert (trained / f).is_file(), f
    assert not (trained / "checkpoint.npz").exists()
    for fig in ("figure4.png", "figure5.png"):
        assert (trained / fig).read_bytes()[:8] == PNG_MAGIC
    rows = list(csv.DictReader(open(trained / "runs.csv")))
    assert [int(r["task_seed"]) for r in rows] == list(range(6, 12))  # tasks 6.. of the training range (first_task)
    assert all(int(r["evaluations"]) <= 1500 for r in rows)
    solved = [r["solved"] == "1" for r in rows]
    s = json.loads((trained / "summary.json").read_text())
    assert s["source"] == "simple" and s["runs"] == 6 and s["successful_runs"] == sum(solved)
    assert s["size_I"] == s["size_S"] == sum(solved) and s["behaviours"] == 2 * sum(solved)
    assert s["settings"]["search"]["max_evals"] == 1500 and s["settings"]["learners"]["i2s"]["lam"] == 8.0
    assert set(s["learners"]) == {"i2s", "xs", "autoencoder"} and s["wall_time_s"] > 0
    assert {"torch", "numpy", "scikit-learn", "python"} <= set(s["versions"])
    data = BehaviourSet.load(trained / "dataset.npz")
    assert data.n_initial == data.n_success == sum(solved)
    assert sorted(set(data.task_seed.tolist())) == [int(r["task_seed"]) for r in rows if r["solved"] == "1"]
    i2s = load_learner(trained / "bcs/i2s.safetensors")
    assert i2s.weights_.shape == (3 * 1024,) and i2s.extra_["source"] == "simple"


def test_the_default_output_folder_is_runs_train_source(trained: Path) -> None:
    """train.py --source S writes runs/train_S (where evaluate.py looks for learned BCs); --resume finds it too."""
    assert trained.relative_to(trained.parents[1]) == Path("runs/train_simple") and (trained / "summary.json").is_file()
    assert sorted(p.name for p in (trained.parent).iterdir()) == ["train_simple"]
    r = train("--source", "simple", "--resume", cwd=trained.parents[1])
    assert r.returncode == 0 and "runs/train_simple: training already finished" in r.stdout, r.stderr
    assert "runs/train_<source>" in train("--help", cwd=trained.parents[1]).stdout


def test_the_progress_bar_moves_per_generation_and_ends_at_exactly_100_percent(trained: Path) -> None:
    """On a terminal the bar counts evaluations out of the budget still to do: 6 runs x 1,500 at the
    start, less what each solved run left unspent, so it ends at 100 % with the exact total."""
    terminal = (trained.parents[1] / "terminal.txt").read_text()
    states = [s for s in bar_states(terminal) if s.startswith("source runs (simple)")]
    rows = list(csv.DictReader(open(trained / "runs.csv")))
    total = sum(int(r["evaluations"]) for r in rows)
    solved = sum(r["solved"] == "1" for r in rows)
    assert "0%|" in states[0] and "/9.00k" in states[0] and "runs 0/6, 0 solved" in states[0]
    assert "100%|" in states[-1] and f"runs 6/6, {solved} solved" in states[-1] and "evals/s" in states[-1]
    # two shards of 3 runs on two workers (one of 6 on one core): a bar fed per shard would show
    # 0 %, 100 % and at most one state between
    assert len({s.split("%|")[0] for s in states}) >= 5
    summary = [line for line in terminal.splitlines() if line.startswith("source runs (simple): 6 runs searched")]
    assert summary and f"{solved} solved, {total:,} evaluations in " in summary[0]


def test_train_logs_figures_and_settings_to_tensorboard(trained: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(str(trained / "tb" / "summary"))
    acc.Reload()
    assert set(acc.Tags()["images"]) == {"figures/figure4", "figures/figure5"}
    for tag in acc.Tags()["images"]:
        (img,) = acc.Images(tag)
        assert img.encoded_image_string[:8] == PNG_MAGIC and img.width > 300 and img.height > 200
    hp = hparams(acc)
    s = json.loads((trained / "summary.json").read_text())
    assert hp["command"] == "train" and hp["source"] == "simple" and hp["runs"] == 6
    assert hp["search.max_evals"] == 1500 and hp["dnn.mutation_order"] == "structure_first"
    assert hp["learners.names"] == "i2s, xs, autoencoder" and hp["learners.i2s.lam"] == 8.0
    metrics = {t: acc.Scalars(t)[0].value for t in acc.Tags()["scalars"]}
    assert metrics["result/success_rate"] == pytest.approx(s["success_rate"])
    assert metrics["result/successful_runs"] == s["successful_runs"]
    assert set(metric_tags(acc)) == set(metrics)


def hparams(acc) -> dict:
    """The hparams session a TensorBoard folder holds: {name: value}."""
    from google.protobuf.json_format import MessageToDict
    from tensorboard.plugins.hparams import plugin_data_pb2

    content = acc.PluginTagToContent("hparams")
    start = plugin_data_pb2.HParamsPluginData.FromString(content["_hparams_/session_start_info"])
    return {k: MessageToDict(v) for k, v in start.session_start_info.hparams.items()}


def metric_tags(acc) -> list[str]:
    """The metrics the hparams experiment declares (what the HParams dashboard shows per session)."""
    from tensorboard.plugins.hparams import plugin_data_pb2

    exp = plugin_data_pb2.HParamsPluginData.FromString(acc.PluginTagToContent("hparams")["_hparams_/experiment"])
    return [m.name.tag for m in exp.experiment.metric_infos]


def test_train_logs_collection_and_autoencoder_loss_to_tensorboard(trained: Path) -> None:
    rows = list(csv.DictReader(open(trained / "runs.csv")))
    cum = np.cumsum([r["solved"] == "1" for r in rows])
    succ = scalars(trained / "tb/collect", "collect/successes")
    assert [st for st, _ in succ] == list(range(1, 7))
    assert [v for _, v in succ] == cum.tolist()
    assert [v for _, v in scalars(trained / "tb/collect", "collect/behaviours")] == (2 * cum).tolist()
    loss = scalars(trained / "tb/autoencoder", "autoencoder/loss")
    s = json.loads((trained / "summary.json").read_text())
    assert [st for st, _ in loss] == [1, 2, 3, 4, 5]
    assert loss[-1][1] == pytest.approx(s["learners"]["autoencoder"]["final_loss"], rel=1e-6)


# Where a kill lands, told by what has just appeared in the output folder: before any result
# (only the saved settings), right after the first checkpoint, and while the final outputs
# (learned BCs, figures, summary) are being written.
KILL_POINTS = {
    "early": lambda out: (out / "config.toml").exists(),
    "mid-run": lambda out: (out / "checkpoint.npz").exists(),
    "near-the-end": lambda out: any((out / "bcs").glob("*.safetensors")),
}


@pytest.mark.parametrize("point", list(KILL_POINTS))
def test_resume_after_a_kill_ends_with_the_same_files(tmp_path: Path, trained: Path, point: str) -> None:
    cfg = tiny_config(tmp_path, "")
    out = tmp_path / "out"
    signal_when(
        [str(ROOT / "train.py"), "--config", str(cfg), "--out", "out", "--quiet", "--batch-runs", "2"],
        tmp_path,
        lambda: KILL_POINTS[point](out),
        signal.SIGKILL,
    ).wait()
    assert KILL_POINTS[point](out), "the run ended before the kill point; cannot test resume"
    assert not (out / "summary.json").exists()
    if point == "mid-run":  # settings that differ from the saved ones are refused ...
        r = train("--out", "out", "--resume", "--seed", "7", cwd=tmp_path)
        assert r.returncode == 2 and r.stderr.startswith("error: --resume") and "seed (was 0, now 7)" in r.stderr
    # ... the saved settings are used when none are given (batch size is not a result-changing setting, but is
    # saved); the fixture ran with torch's default threads (a thread per core), the resume runs with one
    r = train("--out", "out", "--resume", "--quiet", "--threads", "1", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (out / "runs.csv").read_text() == (trained / "runs.csv").read_text()
    a, b = BehaviourSet.load(out / "dataset.npz"), BehaviourSet.load(trained / "dataset.npz")
    for k in ("states", "actions", "success", "task_seed"):
        np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    for name in ("i2s", "xs"):
        np.testing.assert_array_equal(
            load_learner(out / f"bcs/{name}.safetensors").weights_,
            load_learner(trained / f"bcs/{name}.safetensors").weights_,
        )
    ae_a = load_learner(out / "bcs/autoencoder.safetensors")
    ae_b = load_learner(trained / "bcs/autoencoder.safetensors")
    x = b.spirit()
    np.testing.assert_array_equal(ae_a.transform(x), ae_b.transform(x))
    # every source run appears once in TensorBoard, even though a batch was logged before the kill
    assert [st for st, _ in scalars(out / "tb/collect", "collect/successes")] == list(range(1, 7))
    sa, sb = (json.loads((d / "summary.json").read_text()) for d in (out, trained))
    for k in ("runs", "successful_runs", "size_I", "size_S", "figure4", "figure5_against_greedy", "config_hash"):
        assert sa[k] == sb[k], k
    r = train("--out", "out", "--resume", cwd=tmp_path)
    assert r.returncode == 0 and "already finished" in r.stdout


def test_ctrl_c_stops_cleanly_and_says_how_to_resume(tmp_path: Path, trained: Path) -> None:
    cfg = tiny_config(tmp_path, "")
    ckpt = tmp_path / "out" / "checkpoint.npz"
    proc = signal_at_checkpoint(
        [str(ROOT / "train.py"), "--config", str(cfg), "--out", "out", "--quiet", "--batch-runs", "2"],
        tmp_path,
        ckpt,
        signal.SIGINT,
    )
    _, err = proc.communicate(timeout=120)
    if proc.returncode == 0:  # first: a finished training removes its checkpoint (the flaky order, issue 31)
        pytest.skip("the training finished before the interrupt arrived")
    assert ckpt.exists()
    assert proc.returncode == 130 and "Traceback" not in err and "--resume" in err.strip().splitlines()[-1]
    r = train("--out", "out", "--resume", "--quiet", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "runs.csv").read_text() == (trained / "runs.csv").read_text()


def test_resume_may_change_the_number_of_runs(tmp_path: Path, trained: Path, capsys) -> None:
    """Run i always uses training task i, so a training extended on resume equals a longer one from the start.
    In-process (four trainings; the resume and kill tests run train.py as a script)."""
    cfg = tiny_config(tmp_path, "")
    r = _train_here("--config", str(cfg), "--runs", "2", "--out", "out", "--quiet", cwd=tmp_path, capsys=capsys)
    assert r.returncode == 2 and "none of the 2 source runs" in r.stderr  # its checkpoint stays
    r = _train_here("--out", "out", "--resume", "--runs", "6", "--quiet", cwd=tmp_path, capsys=capsys)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "runs.csv").read_text() == (trained / "runs.csv").read_text()
    assert json.loads((tmp_path / "out" / "summary.json").read_text())["settings"]["runs"] == 6
    # a finished training extends too (runs.csv and dataset.npz are read back), and shrinks to a prefix
    r = _train_here("--out", "out", "--resume", "--runs", "3", "--quiet", cwd=tmp_path, capsys=capsys)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "runs.csv").read_text().splitlines() == (trained / "runs.csv").read_text().splitlines()[
        :4
    ]
    r = _train_here("--out", "out", "--resume", "--runs", "6", "--quiet", cwd=tmp_path, capsys=capsys)
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "out" / "runs.csv").read_text() == (trained / "runs.csv").read_text()
    np.testing.assert_array_equal(
        load_learner(tmp_path / "out/bcs/i2s.safetensors").weights_,
        load_learner(trained / "bcs/i2s.safetensors").weights_,
    )


@pytest.mark.parametrize(
    "args,needles",
    [
        (["--source", "mars"], ["unknown source domain 'mars'", "complex_open_forest"]),
        (["--runs", "0"], ["runs=0 is out of range"]),
        (["--runs", "-3"], ["runs=-3"]),
        (["--runs", "x"], ["--runs", "invalid int value"]),
        (["--learners", "i2s,pca"], ["unknown learner 'pca'", "autoencoder"]),
        (["--device", "tpu"], ["--device 'tpu'"]),
        (["--config", "missing.toml"], ["config file 'missing.toml' not found"]),
        (["--first-task", "999999", "--runs", "5"], ["go past the train range"]),
        (
            ["--source", "complex_open_forest", "--runs", "100000", "--batch-runs", "100000"],
            ["--batch-runs 100000 on 'complex_open_forest' needs about", "would fit"],
        ),
        (["--ray", "localhost"], ["ray address 'localhost' is not valid", "HOST:PORT"]),
        pytest.param(
            ["--device", "cuda"],
            ["--device 'cuda': CUDA is not available"],
            marks=pytest.mark.skipif(torch.cuda.is_available(), reason="this machine has CUDA"),
        ),
    ],
)
def test_bad_arguments_give_one_line_errors_and_write_nothing(tmp_path: Path, args, needles, capsys) -> None:
    r = _train_here(*args, "--out", "out", cwd=tmp_path, capsys=capsys)
    one_line_error(r, *needles)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    "text,needles",
    [
        ("runz = 3\n", ["unknown key 'runz'", "allowed:"]),
        ("[search]\npopsize = 3\n", ["unknown key 'search.popsize'", "pop_size"]),
        ("runs = 'ten'\n", ["config key 'runs' must be an integer"]),
        ("[learners.i2s]\nlam = 0.0\n", ["learner 'i2s'", "'lam' parameter", "range (0.0, 32.0]", "Got 0.0"]),
        ("[learners]\nnames = ['i2s', 'lda']\n", ["unknown learner 'lda'"]),
        ("runs = [\n", ["is not valid TOML"]),
    ],
)
def test_bad_configs_name_the_key(tmp_path: Path, text: str, needles, capsys) -> None:
    (tmp_path / "bad.toml").write_text(text)
    one_line_error(_train_here("--config", "bad.toml", "--out", "out", cwd=tmp_path, capsys=capsys), *needles)
    assert not (tmp_path / "out").exists()


def test_output_folder_checks(tmp_path: Path, capsys) -> None:
    def train(*args, cwd):
        return _train_here(*args, cwd=cwd, capsys=capsys)

    (tmp_path / "afile").write_text("x")
    one_line_error(train("--out", "afile", cwd=tmp_path), "--out 'afile' is a file")
    one_line_error(train("--out", "afile/sub", cwd=tmp_path), "cannot create --out 'afile/sub'")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    one_line_error(train("--out", "full", cwd=tmp_path), "is not empty", "--resume")
    assert os.listdir(tmp_path / "full") == ["keep.txt"]
    one_line_error(train("--out", "nothing", "--resume", cwd=tmp_path), "holds no run to resume")


def test_no_successful_run_is_a_clear_error(tmp_path: Path) -> None:
    cfg = tiny_config(tmp_path, "")
    r = train("--config", str(cfg), "--source", "complex", "--runs", "2", "--out", "out", "--quiet", cwd=tmp_path)
    # with 1,500 evaluations, complex tasks 0 and 1 are not solved (checked when this test was written)
    one_line_error(r, "none of the 2 source runs on 'complex' succeeded")
    assert not (tmp_path / "out" / "summary.json").exists() and not (tmp_path / "out" / "runs.csv").exists()


def test_help_explains_every_flag(tmp_path: Path) -> None:
    r = train("--help", cwd=tmp_path)
    assert r.returncode == 0
    for flag in ("--source", "--runs", "--out", "--config", "--device", "--seed", "--resume", "--learners"):
        assert flag in r.stdout


def _train_here(*args: str, cwd: Path, capsys):
    from torchbc.cli.train import main

    return run_here(main, *args, cwd=cwd, capsys=capsys)


def test_two_runs_never_share_an_output_folder(tmp_path: Path, capsys) -> None:
    """While one run holds --out (here: this process, via the same lock), another is refused."""
    from torchbc.cli.common import _held, prepare_out

    prepare_out(str(tmp_path / "busy"), resume=False, marker="config.toml")
    try:
        (tmp_path / "busy" / "config.toml").write_text("")
        r = run_script("train.py", "--out", "busy", "--resume", cwd=tmp_path)
        one_line_error(r, "--out 'busy' is in use by another torchbc run")
    finally:
        _held.popitem()[1].close()
    # a folder holding only a stale lock file counts as empty
    (tmp_path / "stale").mkdir()
    (tmp_path / "stale" / ".lock").write_text("")
    prepare_out(str(tmp_path / "stale"), resume=False, marker="config.toml")
    _held.popitem()[1].close()


@pytest.mark.slow  # CI runs the three fixed kill points above; this adds kills at random moments
def test_repeated_kills_at_any_moment_lose_and_repeat_nothing(tmp_path: Path, trained: Path) -> None:
    """SIGKILL at growing delays (during start-up, searching, checkpointing, fitting, writing),
    resuming each time, until the training finishes: the files equal an uninterrupted run's."""
    cfg = tiny_config(tmp_path, "")
    fresh = [str(ROOT / "train.py"), "--config", str(cfg), "--out", "out", "--quiet", "--batch-runs", "1"]
    resume = [str(ROOT / "train.py"), "--out", "out", "--resume", "--quiet"]
    out = tmp_path / "out"
    kills = run_with_kills(
        fresh, resume, [0.3, 1.0, 2.0, 3.0, 4.0, 5.0, 6.5, 8.0, 10.0, 13.0], tmp_path, out / "config.toml"
    )
    assert kills >= 3
    assert (out / "runs.csv").read_text() == (trained / "runs.csv").read_text()
    a, b = BehaviourSet.load(out / "dataset.npz"), BehaviourSet.load(trained / "dataset.npz")
    np.testing.assert_array_equal(a.states, b.states)
    for name in ("i2s", "xs"):
        np.testing.assert_array_equal(
            load_learner(out / f"bcs/{name}.safetensors").weights_,
            load_learner(trained / f"bcs/{name}.safetensors").weights_,
        )
    assert [st for st, _ in scalars(out / "tb/collect", "collect/successes")] == list(range(1, 7))
    leftovers = [p.name for p in out.rglob("*.tmp")]
    assert not leftovers, leftovers
