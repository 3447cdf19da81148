"""The task stream, `torchbc stream` (issue 15 §1, docs/incremental.md).

Tiny streams (Simple Open, 1,000 evaluations of 100 steps, waves of 4 tasks,
the pre-0.2 DNN so that some tasks are solved at that budget): every output
written and read back; the stream learner after the run equals `fit` on the
concatenation of what it was fed, and every wave was searched with the BC
learned from the waves before it; the `spirit` and `frozen` rows equal
evaluate.py's `ns_spirit` and `ns_spirit_i2s`; determinism; a SIGKILL and a
resume, and a short stream extended to a longer one, give the outputs of an
uninterrupted run; one-line errors for bad input.
"""

from __future__ import annotations

import csv
import json
import os
import shutil
import signal
from pathlib import Path

import numpy as np
import pytest
import scipy.sparse as sp
import torch
from cli_helpers import LEARN, ROOT, SEARCH, cli, one_line_error, signal_at_checkpoint, stream

from torchbc.experiment.tasks import TEST

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"

TRAIN = "runs = 24\n" + SEARCH + LEARN
STREAM_ARGS = ("--domain", "simple_open", "--tasks", "12", "--wave", "4", "--threads", "1", "--quiet")


def rows(path: Path) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def summary_of(out: Path) -> dict:
    s = json.loads((out / "summary.json").read_text())
    s.pop("run")  # wall time, memory, versions
    return s


def same_outputs(a: Path, b: Path) -> None:
    """Every result file of two stream folders is the same (not TensorBoard's wall times or the PNG's bytes)."""
    from torchbc.learners.dataset import BehaviourSet

    for name in ("per_task.csv", "stream.csv", "curves.csv", "config.toml"):
        assert (a / name).read_text() == (b / name).read_text(), name
    assert summary_of(a) == summary_of(b)
    for f in sorted(p.name for p in (a / "bcs").iterdir()):
        assert (a / "bcs" / f).read_bytes() == (b / "bcs" / f).read_bytes(), f
    da, db = BehaviourSet.load(a / "stream_dataset.npz"), BehaviourSet.load(b / "stream_dataset.npz")
    for k in ("states", "actions", "success", "task_seed"):
        np.testing.assert_array_equal(getattr(da, k), getattr(db, k), err_msg=k)
    assert (b / "stream.png").read_bytes()[:8] == PNG_MAGIC


def settings(out: Path):
    from torchbc.experiment.config import from_dict, load_toml
    from torchbc.experiment.stream import StreamConfig

    return from_dict(StreamConfig, load_toml(out / "config.toml"))


def per_task(out: Path, method: str) -> list[tuple[int, int, int]]:
    return [
        (int(r["task_seed"]), int(r["solved"]), int(r["evaluations"]))
        for r in rows(out / "per_task.csv")
        if r["method"] == method
    ]


@pytest.fixture(scope="module")
def work(tmp_path_factory) -> Path:
    tmp = tmp_path_factory.mktemp("stream")
    (tmp / "search.toml").write_text(SEARCH)  # evaluate.py's (the learners' settings come with --bcs)
    (tmp / "stream.toml").write_text(SEARCH + LEARN)
    (tmp / "train.toml").write_text(TRAIN)
    return tmp


@pytest.fixture(scope="module")
def trained(work: Path) -> Path:
    """A tiny train.py output on Simple Open (closed and open mazes share their 10 sensors)."""
    from torchbc.cli.train import main

    r = cli(main, "--config", "train.toml", "--source", "simple_open", "--out", "trained", "--quiet", cwd=work)
    assert r.returncode == 0, r.stderr
    assert json.loads((work / "trained" / "summary.json").read_text())["successful_runs"] >= 2
    return work / "trained"


@pytest.fixture(scope="module")
def streamed(work: Path, trained: Path) -> Path:
    r = stream(
        *STREAM_ARGS, "--learners", "i2s", "--bcs", str(trained), "--config", "stream.toml", "--out", "s", cwd=work
    )
    assert r.returncode == 0, r.stderr
    assert "12 tasks: stream" in r.stdout
    # the learner was updated (the bookkeeping tests below need it)
    assert json.loads((work / "s" / "summary.json").read_text())["stream_learner"]["updates"] >= 1
    return work / "s"


# ----------------------------------------------------------------------------- outputs


def test_a_stream_writes_every_output(streamed: Path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    names = {p.name for p in streamed.iterdir()}
    want = {"per_task.csv", "stream.csv", "curves.csv", "stream.png", "summary.json", "config.toml", "tb", "bcs"}
    assert want | {"stream_dataset.npz", "checkpoint.npz"} <= names
    assert not [n for n in names if n.endswith(".tmp")]
    pt = rows(streamed / "per_task.csv")
    assert list(pt[0]) == ["method", "task_index", "task_seed", "wave", "solved", "evaluations"]
    assert [r["method"] for r in pt] == ["stream"] * 12 + ["spirit"] * 12 + ["frozen"] * 12
    for r in pt:
        i = int(r["task_index"])
        assert int(r["task_seed"]) == TEST.start + i and int(r["wave"]) == i // 4
        assert 1 <= int(r["evaluations"]) <= 1000 if r["solved"] == "1" else int(r["evaluations"]) == 1000
    waves = rows(streamed / "stream.csv")
    assert [int(w["tasks_done"]) for w in waves] == [4, 8, 12]
    assert waves[0]["stream_bc"] == "learned"  # from --bcs: learned from the first task on
    for w in waves:
        lo, hi = int(w["first_task"]), int(w["tasks_done"])
        for m in ("stream", "spirit", "frozen"):
            solved = [int(r["solved"]) for r in pt if r["method"] == m and lo <= int(r["task_index"]) < hi]
            assert float(w[f"solved_{m}"]) == pytest.approx(np.mean(solved))
    curves = rows(streamed / "curves.csv")
    window = [c for c in curves if c["curve"] == "window" and c["method"] == "spirit"]
    assert [int(c["x"]) for c in window] == list(range(12)) and [int(c["n"]) for c in window] == list(range(1, 13))
    spirit = [int(r["solved"]) for r in pt if r["method"] == "spirit"]
    assert float(window[-1]["solved_fraction"]) == pytest.approx(np.mean(spirit))
    evals = [c for c in curves if c["curve"] == "evaluations" and c["method"] == "stream"]
    assert sorted({c["segment"] for c in evals}) == ["1", "2", "3", "4"] and len(evals) == 4 * 101
    assert (streamed / "stream.png").read_bytes()[:8] == PNG_MAGIC
    s = json.loads((streamed / "summary.json").read_text())
    assert s["format"] == "torchbc.stream" and s["tasks"] == 12 and s["waves"] == 3
    assert set(s["methods"]) == {"stream", "spirit", "frozen"}
    assert s["methods"]["spirit"]["solved_fraction"] == pytest.approx(np.mean(spirit))
    assert [len(range(g["first_task"], g["last_task"] + 1)) for g in s["methods"]["stream"]["segments"]] == [3] * 4
    assert [(p["a"], p["b"]) for p in s["paired_tests"]] == [("stream", "spirit"), ("stream", "frozen")]
    assert {"overall", "last_segment"} <= set(s["paired_tests"][0])
    assert s["start"]["start_equals_bcs_learner"] in (True, False) and s["start"]["start_max_difference"] < 1e-12
    acc = EventAccumulator(str(streamed / "tb"))
    acc.Reload()
    tags = acc.Tags()["scalars"]
    assert {"solved/stream", "solved/spirit", "solved/frozen", "learner/seen_S"} <= set(tags)
    assert [e.step for e in acc.Scalars("solved/stream")] == [4, 8, 12]
    # config.toml is the strict settings file a resume reads
    cfg = settings(streamed)
    assert (cfg.target, cfg.tasks, cfg.wave, cfg.learner, cfg.learners.names) == ("simple_open", 12, 4, "i2s", ("i2s",))


# ----------------------------------------------------------------------------- the learner's bookkeeping


def test_the_stream_learner_equals_fit_on_everything_it_was_fed(streamed: Path, trained: Path) -> None:
    from torchbc.learners import I2S, load_learner
    from torchbc.learners.dataset import BehaviourSet

    train = BehaviourSet.load(trained / "dataset.npz")
    fed = BehaviourSet.load(streamed / "stream_dataset.npz")
    # I and S as train.py builds them: the first and the successful behaviour of every solved stream run
    solved = [seed for seed, s, _ in per_task(streamed, "stream") if s]
    assert fed.task_seed.tolist() == [t for seed in solved for t in (seed, seed)]
    assert fed.success.tolist() == [False, True] * len(solved)
    x = sp.vstack([train.spirit(), fed.spirit()], format="csr")
    y = np.concatenate([train.success, fed.success]).astype(np.int64)
    final = load_learner(streamed / "bcs" / "i2s.safetensors")
    ref = I2S(lam=1.0).fit(x, y)
    np.testing.assert_allclose(final.weights_, ref.weights_, rtol=1e-12, atol=0)
    assert (final.n_initial_, final.n_success_) == (train.n_initial + fed.n_initial, train.n_success + fed.n_success)
    s = json.loads((streamed / "summary.json").read_text())["stream_learner"]
    assert (s["seen_I"], s["seen_S"]) == (final.n_initial_, final.n_success_)


def test_every_wave_searches_with_the_bc_learned_from_the_waves_before(streamed: Path, trained: Path) -> None:
    from torchbc.core.run import run_search
    from torchbc.learners import I2S, load_learner
    from torchbc.learners.dataset import BehaviourSet

    cfg = settings(streamed)
    train = BehaviourSet.load(trained / "dataset.npz")
    fed = BehaviourSet.load(streamed / "stream_dataset.npz")
    learner = I2S(lam=1.0).partial_fit(train.spirit(), train.success.astype(np.int64))
    frozen = load_learner(trained / "bcs" / "i2s.safetensors")
    assert np.array_equal(learner.to_bc().w.numpy(), frozen.to_bc().w.numpy())  # the start is the batch fit
    got = per_task(streamed, "stream")
    for lo in range(0, 12, 4):
        seeds = list(TEST.seeds(lo, 4))
        res = run_search("simple_open", seeds, "novelty", learner.to_bc(), cfg.search, cfg.dnn, cfg.seed)
        assert [(r.task_seed, int(r.solved), r.evaluations) for r in res] == got[lo : lo + 4]
        m = np.isin(fed.task_seed, seeds)
        if m.any():
            learner.partial_fit(
                BehaviourSet(fed.domain, fed.states[m], fed.actions[m], fed.success[m], fed.task_seed[m]).spirit(),
                fed.success[m].astype(np.int64),
            )
    assert got[:4] == per_task(streamed, "frozen")[:4]  # before any update, stream and frozen share their BC


def test_spirit_and_frozen_are_evaluate_runs_of_ns_spirit_and_ns_spirit_i2s(
    work: Path, streamed: Path, trained: Path
) -> None:
    from torchbc.cli.evaluate import main

    r = cli(
        main,
        *("--target", "simple_open", "--methods", "ns_spirit", "ns_spirit_i2s", "--bcs", str(trained)),
        *("--tasks", "12", "--config", "search.toml", "--out", "ev", "--quiet"),
        cwd=work,
    )
    assert r.returncode == 0, r.stderr
    ev = rows(work / "ev" / "per_task.csv")
    for ours, theirs in (("spirit", "ns_spirit"), ("frozen", "ns_spirit_i2s")):
        want = [(int(x["task_seed"]), int(x["solved"]), int(x["evaluations"])) for x in ev if x["method"] == theirs]
        assert per_task(streamed, ours) == want, ours


# ----------------------------------------------------------------------------- from scratch, determinism


def test_from_scratch_the_stream_starts_as_spirit_and_is_deterministic(work: Path) -> None:
    from torchbc.learners import XS, load_learner
    from torchbc.learners.dataset import BehaviourSet

    for out in ("x1", "x2"):
        r = stream(*STREAM_ARGS, "--learners", "xs", "--config", "stream.toml", "--out", out, cwd=work)
        assert r.returncode == 0, r.stderr
    same_outputs(work / "x1", work / "x2")
    out = work / "x1"
    waves = rows(out / "stream.csv")
    assert waves[0]["stream_bc"] == "spirit" and waves[0]["solved_frozen"] == ""
    assert per_task(out, "stream")[:4] == per_task(out, "spirit")[:4]  # before any update: plain SPIRIT
    fed = BehaviourSet.load(out / "stream_dataset.npz")
    assert len(fed) > 0, "no stream run solved its task: the test needs some"
    final = load_learner(out / "bcs" / "xs.safetensors")
    np.testing.assert_array_equal(final.weights_, XS(lam=1.0).fit(fed.spirit(), fed.success.astype(int)).weights_)
    assert json.loads((out / "summary.json").read_text())["start"] is None


# ----------------------------------------------------------------------------- interruptions


def test_a_killed_stream_resumes_to_the_same_outputs(work: Path, streamed: Path, trained: Path) -> None:
    out = work / "killed"
    args = [*STREAM_ARGS, "--learners", "i2s", "--bcs", str(trained), "--config", "stream.toml", "--out", str(out)]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    proc = signal_at_checkpoint(["-m", "torchbc", "stream", *args], work, out / "checkpoint.npz", signal.SIGKILL, env)
    proc.communicate(timeout=600)
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "summary.json").exists()
    r = stream(*args, "--resume", cwd=work)
    assert r.returncode == 0, r.stderr
    same_outputs(streamed, out)
    r = stream(*args, "--resume", cwd=work)
    assert r.returncode == 0 and "nothing to do" in r.stdout


def test_a_short_stream_extended_equals_a_long_one(work: Path) -> None:
    """6 tasks (a partial second wave), then --resume --tasks 12, with an update every 2 waves."""
    common = ("--domain", "simple_open", "--wave", "4", "--update-every", "8", "--learners", "i2s")
    common += ("--config", "stream.toml", "--threads", "1", "--quiet")
    r = stream(*common, "--tasks", "12", "--out", "long", cwd=work)
    assert r.returncode == 0, r.stderr
    r = stream(*common, "--tasks", "6", "--out", "ext", cwd=work)
    assert r.returncode == 0, r.stderr
    assert len(rows(work / "ext" / "per_task.csv")) == 12
    one_line_error(stream("--out", "ext", "--resume", "--tasks", "4", cwd=work), "--tasks 6 or more")
    r = stream("--out", "ext", "--resume", "--tasks", "12", "--quiet", cwd=work)
    assert r.returncode == 0, r.stderr
    same_outputs(work / "long", work / "ext")
    waves = rows(work / "long" / "stream.csv")
    fed = rows(work / "long" / "per_task.csv")
    solved_by = [
        sum(int(x["solved"]) for x in fed if x["method"] == "stream" and int(x["task_index"]) < t) for t in (4, 8, 12)
    ]
    # updates after 8 tasks, and (for the learner written out) after the last wave; never after the first
    assert [w["updated_after"] for w in waves] == [
        "0",
        str(int(solved_by[1] > 0)),
        str(int(solved_by[2] > solved_by[1])),
    ]
    assert int(waves[2]["seen_S"]) == solved_by[2]
    assert waves[1]["stream_bc"] == "spirit"  # the first update comes after wave 1


def test_an_autoencoder_stream_continues_the_bcs_autoencoder(work: Path, trained: Path) -> None:
    from torchbc.learners import load_learner, make_learner
    from torchbc.learners.dataset import BehaviourSet

    args = (
        "--domain",
        "simple_open",
        "--tasks",
        "8",
        "--wave",
        "4",
        "--learners",
        "autoencoder",
        "--bcs",
        str(trained),
    )
    r = stream(*args, "--config", "stream.toml", "--out", "ae", "--threads", "1", "--quiet", cwd=work)
    assert r.returncode == 0, r.stderr
    out = work / "ae"
    s = json.loads((out / "summary.json").read_text())
    assert s["start"]["start_equals_bcs_learner"] is True  # the dataset fits the replay buffer: the batch fit
    train = BehaviourSet.load(trained / "dataset.npz")
    fed = BehaviourSet.load(out / "stream_dataset.npz")
    ref = make_learner("autoencoder", epochs=3, hidden=(4,), code_size=2, partial_epochs=3)
    ref.partial_fit(train.spirit(), train.success.astype(int))
    ref.set_params(partial_epochs=1)
    for seeds in (TEST.seeds(0, 4), TEST.seeds(4, 4)):
        m = np.isin(fed.task_seed, list(seeds))
        if m.any():
            part = BehaviourSet(fed.domain, fed.states[m], fed.actions[m], fed.success[m], fed.task_seed[m])
            ref.partial_fit(part.spirit(), part.success.astype(int))
    final = load_learner(out / "bcs" / "autoencoder.safetensors")
    for (k, a), b in zip(final.encoder_.state_dict().items(), ref.encoder_.state_dict().values()):
        assert torch.equal(a, b), k
    assert per_task(out, "stream")[:4] == per_task(out, "frozen")[:4]


# ----------------------------------------------------------------------------- bad input


def forest_folder(path: Path) -> Path:
    """A well-formed train.py folder learned on simple_forest (16 sensors), from random table policies."""
    from torchbc.core.rollout import rollout
    from torchbc.core.sim import TablePolicy, World
    from torchbc.learners import I2S, save_learner
    from torchbc.learners.dataset import BehaviourSet
    from torchbc.maze import get_domain

    world = World.from_mazes(get_domain("simple_forest").tasks(range(1)))
    task = torch.zeros(4, dtype=torch.int64)
    table = torch.randint(0, 3, (4, world.n_states), dtype=torch.int8, generator=torch.Generator().manual_seed(0))
    ep = rollout(world, task, TablePolicy(table))
    data = BehaviourSet(
        "simple_forest", ep.states.numpy(), ep.actions.numpy(), np.arange(4) % 2 == 1, np.zeros(4, np.int64)
    )
    (path / "bcs").mkdir(parents=True)
    data.save(path / "dataset.npz")
    save_learner(I2S().fit(data.spirit(), data.success.astype(int)), path / "bcs" / "i2s.safetensors")
    summary = {"format": "torchbc.train", "source": "simple_forest", "learners": {"i2s": {}}, "settings": {}}
    (path / "summary.json").write_text(json.dumps(summary))
    return path


def test_bad_input_is_one_line_naming_the_value_and_what_is_allowed(work: Path, trained: Path, streamed: Path) -> None:
    forest = forest_folder(work / "forest_bcs")
    no_data = work / "no_data"
    shutil.copytree(trained, no_data)
    (no_data / "dataset.npz").unlink()
    (work / "bad.toml").write_text("wave = 4\nwaves = 3\n")
    base = ("--domain", "simple_open", "--tasks", "4", "--wave", "4", "--config", "stream.toml", "--quiet")
    cases = [
        (("--learners", "nope"), ("unknown learner 'nope'", "i2s, xs, autoencoder")),
        (("--learners", "i2s", "xs"), ("a stream learns one learner", "allowed: one of i2s, xs")),
        (("--first-test", "3"), ("unrecognized arguments: --first-test",)),
        (("--domain", "nowhere"), ("unknown domain 'nowhere'", "simple_open")),
        (("--update-every", "6"), ("update_every=6 is not a multiple of wave=4", "0 (after every wave)", "8")),
        (("--wave", "0"), ("wave=0 is out of range", "allowed: 1")),
        (("--tasks", "0"), ("tasks=0 is out of range",)),
        (("--bcs", str(forest)), ("16 sensors", "10 sensors", "allowed: BC folders learned on a domain with 10")),
        (("--bcs", str(trained), "--goal-frame", "compass"), ("goal_frame 'egocentric'", "--goal-frame compass")),
        (("--bcs", str(no_data)), ("no dataset.npz",)),
        (("--bcs", str(work / "absent")), ("is not a folder",)),
        (
            ("--bcs", str(trained), "--config", "search.toml"),  # the paper's λ = 8, not the --bcs learner's 1
            ("has lam = 1.0", "learners.i2s.lam = 8.0", "lam = 1.0 in --config"),
        ),
    ]
    for i, (extra, needles) in enumerate(cases):
        out = work / f"bad{i}"
        one_line_error(stream(*base, *extra, "--out", str(out), cwd=work), *needles)
        assert not out.exists() or not (out / "config.toml").exists(), extra
    one_line_error(stream("--config", "bad.toml", "--out", "bad_cfg", cwd=work), "unknown key 'waves'")
    one_line_error(stream(*base, "--out", "never", "--resume", cwd=work), "holds no run to resume")
    copy = work / "s_copy"
    shutil.copytree(streamed, copy)
    (copy / ".lock").unlink(missing_ok=True)
    one_line_error(stream("--out", str(copy), "--resume", "--wave", "2", cwd=work), "other settings", "wave")
    one_line_error(stream(*base, "--out", str(copy), cwd=work), "is not empty")


def test_the_number_of_worker_processes_changes_no_output(work: Path, streamed: Path, trained: Path) -> None:
    """Each wave's tasks are cut into blocks for the workers and the learner updates after the whole wave,
    so one worker (this process) and three write what the default (every core) wrote."""
    for n in ("1", "3"):
        args = (*STREAM_ARGS, "--learners", "i2s", "--bcs", str(trained), "--config", "stream.toml")
        r = stream(*args, "--out", f"workers{n}", "--workers", n, cwd=work)
        assert r.returncode == 0, r.stderr
        same_outputs(streamed, work / f"workers{n}")


def test_the_stream_figure_says_what_its_window_shows() -> None:
    """An 8-task stream with a 200-task window shows every task so far, and says so (not "last 200 tasks")."""
    from torchbc.analysis.figures_stream import stream_figure, window_label
    from torchbc.analysis.streams import segment_edges, window_curve

    solved = np.array([1, 0, 1, 1, 0, 0, 1, 1], dtype=bool)
    window = {"stream": window_curve(solved, 200), "spirit": window_curve(~solved, 200)}
    segs = segment_edges(8, 4)
    grid = np.array([0, 500, 1000])
    seg_curves = {m: [(grid, np.zeros(3), np.zeros(3)) for _ in segs] for m in window}
    fig = stream_figure(
        target="complex_open", learner="i2s", wave=4, tasks=8, window_tasks=200, max_evals=1000,
        window=window, segs=segs, seg_curves=seg_curves,
    )  # fmt: skip
    ax = fig.axes[0]
    assert "200" not in ax.get_ylabel() and "so far" in ax.get_ylabel()
    assert "8 tasks" in ax.get_title()
    assert window_label(200, 1000) == "% solved (the last 200 tasks)"
