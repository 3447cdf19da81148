"""Broken files (hypothesis): every file torchbc reads — datasets, learned BCs, checkpoints,
configs, result tables — truncated, overwritten or bit-flipped at random, either still
loads (a harmless change) or is refused with a UsageError naming the file; nothing else
(no IndexError from deep inside, no crash). And a resume from a damaged folder fails in
one line without touching what the folder holds."""

from __future__ import annotations

import hashlib
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cli_helpers import ROOT, one_line_error, run_here
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from torchbc.errors import UsageError
from torchbc.experiment.checkpoint import Checkpoint
from torchbc.experiment.config import load_config
from torchbc.experiment.settings import EvalConfig, TrainConfig
from torchbc.learners import I2S, SpiritAutoencoder, load_learner, save_learner
from torchbc.learners.dataset import BehaviourSet

TRAIN_CFG = TrainConfig(source="simple", runs=2)
EVAL_CFG = EvalConfig(targets=("simple",), tasks=2)


def _dataset() -> BehaviourSet:
    rng = np.random.default_rng(0)
    states = rng.integers(0, 1024, size=(6, 12)).astype(np.int32)
    states[:, 9:] = -1
    actions = rng.integers(0, 3, size=(6, 12)).astype(np.int8)
    return BehaviourSet("simple", states, actions, np.array([False, True] * 3), np.array([1, 1, 2, 2, 3, 3]))


def _loaders(folder: Path) -> dict:
    """name -> (a valid file's bytes, a function loading a file of that kind)."""
    from torchbc.experiment import evaluate, train
    from torchbc.experiment.checkpoint import Checkpoint
    from torchbc.experiment.evaluate import Results
    from torchbc.experiment.train import Progress

    train_cfg = TrainConfig(source="simple", runs=3)

    def train_ckpt(p):
        return Checkpoint(str(p), "train", train.result_hash(train_cfg))

    def eval_ckpt(p):
        return Checkpoint(str(p), "evaluate", evaluate.result_hash(EVAL_CFG))

    d = _dataset()
    d.save(folder / "dataset.npz")
    save_learner(I2S().fit(d.spirit(), d.success), folder / "i2s.safetensors")
    save_learner(
        SpiritAutoencoder(code_size=2, hidden=(4,), epochs=2).fit(d.spirit(), d.success), folder / "ae.safetensors"
    )
    prog = Progress(TRAIN_CFG)
    prog.parts = [d]
    prog.rows = [(1, True, 10, 0.0), (2, True, 20, 0.0), (3, True, 30, 0.0)]
    prog.cfg = train_cfg
    prog.save(train_ckpt(folder / "train_checkpoint.npz"))
    res = Results(EVAL_CFG)
    res.rows = {("simple", "fitness", 1_000_000): (True, 12), ("simple", "fitness", 1_000_001): (False, 10_000)}
    res.save(eval_ckpt(folder / "eval_checkpoint.npz"))
    (folder / "config.toml").write_text('source = "simple"\nruns = 3\n[search]\nmax_evals = 500\n')
    return {
        "dataset.npz": lambda p: BehaviourSet.load(p),
        "i2s.safetensors": lambda p: load_learner(p),
        "ae.safetensors": lambda p: load_learner(p).to_bc(),
        "train_checkpoint.npz": lambda p: Progress.load(train_ckpt(p), train_cfg),
        "eval_checkpoint.npz": lambda p: Results.load(eval_ckpt(p), EVAL_CFG),
        "config.toml": lambda p: load_config(TrainConfig, str(p)),
    }


_ORIGINALS: dict = {}


def originals(tmp_path_factory) -> dict:
    """name -> (valid bytes, loader); made once (not a fixture, so hypothesis does not print it)."""
    if not _ORIGINALS:
        folder = tmp_path_factory.mktemp("valid")
        loaders = _loaders(folder)
        _ORIGINALS.update({name: ((folder / name).read_bytes(), load) for name, load in loaders.items()})
    return _ORIGINALS


mutation = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0, 1, exclude_max=True)),
    st.tuples(
        st.just("flip"),
        st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(1, 255)), min_size=1, max_size=8),
    ),
    st.tuples(st.just("replace"), st.binary(max_size=300)),
    st.tuples(st.just("append"), st.binary(min_size=1, max_size=64)),
)


def mutate(blob: bytes, m) -> bytes:
    kind, arg = m
    if kind == "truncate":
        return blob[: int(arg * len(blob))]
    if kind == "flip":
        b = bytearray(blob)
        for where, bits in arg:
            b[int(where * len(b))] ^= bits
        return bytes(b)
    if kind == "replace":
        return arg
    return blob + arg


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    name=st.sampled_from(
        [
            "dataset.npz",
            "i2s.safetensors",
            "ae.safetensors",
            "train_checkpoint.npz",
            "eval_checkpoint.npz",
            "config.toml",
        ]
    ),
    m=mutation,
)
def test_damaged_files_load_or_are_refused_by_name(tmp_path_factory, name, m) -> None:
    blob, load = originals(tmp_path_factory)[name]
    p = tmp_path_factory.mktemp("bad") / name
    p.write_bytes(mutate(blob, m))
    try:
        load(p)
    except UsageError as e:
        assert "\n" not in str(e) and (name in str(e) or str(p) in str(e) or "config" in str(e)), str(e)


def _digest(folder: Path) -> dict:
    return {
        str(f.relative_to(folder)): hashlib.sha256(f.read_bytes()).hexdigest()
        for f in sorted(folder.rglob("*"))
        if f.is_file() and f.name != ".lock"
    }


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A small finished evaluation (made once; each test works on a copy)."""
    out = tmp_path_factory.mktemp("finished") / "out"
    args = [
        sys.executable,
        str(ROOT / "evaluate.py"),
        "--target",
        "simple",
        "--methods",
        "fitness",
        "--tasks",
        "2",
        "--batch-runs",
        "1",
        "--max-evals",
        "200",
        "--out",
        str(out),
        "--quiet",
    ]
    r = subprocess.run(args, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    return out


def _resume(out: Path, *flags: str, capsys) -> subprocess.CompletedProcess:
    """`evaluate.py --out OUT --resume FLAGS` in this process; the folder lock it may take is let go."""
    from torchbc.cli.common import _held
    from torchbc.cli.evaluate import main

    n = len(_held)
    try:
        return run_here(main, "--out", str(out), "--resume", *flags, cwd=out.parent, capsys=capsys)
    finally:
        while len(_held) > n:
            _held.popitem()[1].close()


@pytest.mark.parametrize("damage", ["truncate", "garbage", "other-settings"])
def test_resume_from_a_damaged_checkpoint_touches_nothing(tmp_path: Path, finished: Path, damage: str, capsys) -> None:
    """An interrupted evaluation whose checkpoint was damaged: --resume refuses in one line and
    leaves every file of the folder as it was (the user can still rescue it)."""
    out = tmp_path / "out"
    shutil.copytree(finished, out)
    (out / "summary.json").unlink()  # as if it had been killed before the end, with a checkpoint left
    other = tmp_path / "other.npz"
    Checkpoint(str(other), "evaluate", "another hash").save({"elapsed_s": 1.0}, {})
    (out / "checkpoint.npz").write_bytes(
        {"truncate": other.read_bytes()[:40], "garbage": b"\x00\xff" * 10, "other-settings": other.read_bytes()}[damage]
    )
    before = _digest(out)
    one_line_error(_resume(out, "--quiet", capsys=capsys), "checkpoint", "another --out")
    assert _digest(out) == before


def test_bad_input_on_a_finished_folder_leaves_it_untouched(tmp_path: Path, finished: Path, capsys) -> None:
    out = tmp_path / "out"
    shutil.copytree(finished, out)
    before = _digest(out)
    for flags, needle in (
        (["--seed", "5"], "seed (was 0, now 5)"),
        (["--target", "mars"], "mars"),
        (["--ray", "nowhere"], "'nowhere' is not valid"),
        (["--config", "missing.toml"], "not found"),
    ):
        one_line_error(_resume(out, *flags, capsys=capsys), needle)
        assert _digest(out) == before, flags
