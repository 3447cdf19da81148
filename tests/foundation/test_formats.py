"""Every file torchbc reads carries a format version; a file of another version is refused
with a message naming it, and a crafted pickle payload never runs in any loader."""

from __future__ import annotations

import json
import os
import pickle

import numpy as np
import pytest

from torchbc.errors import UsageError
from torchbc.experiment.settings import EvalConfig, TrainConfig
from torchbc.fileio import load_npz, save_npz
from torchbc.learners import I2S, load_learner, save_learner
from torchbc.learners.dataset import BehaviourSet


def dataset() -> BehaviourSet:
    states = np.array([[1, 2, -1], [3, 3, 3]], dtype=np.int32)
    actions = np.array([[0, 2, 3], [1, 1, 2]], dtype=np.int8)
    return BehaviourSet("simple", states, actions, np.array([False, True]), np.array([5, 5]))


def test_dataset_of_another_version_is_refused(tmp_path) -> None:
    p = tmp_path / "d.npz"
    dataset().save(p)
    z = load_npz(p, "x")
    head = json.loads(str(z["header"]))
    for v in (0, 3):
        save_npz(p, {**z, "header": np.array(json.dumps({**head, "version": v}))})
        with pytest.raises(UsageError, match=f"format version {v}; this torchbc reads 1 and 2"):
            BehaviourSet.load(p)
    save_npz(p, {**z, "header": np.array(json.dumps({**head, "version": 2}))})  # 2 holds lineages (docs/beyond.md)
    with pytest.raises(UsageError, match="lacks a valid 'lineage_"):
        BehaviourSet.load(p)


def test_learned_bc_of_another_version_is_refused(tmp_path) -> None:
    from safetensors import safe_open
    from safetensors.torch import load_file, save_file

    p = tmp_path / "w.safetensors"
    d = dataset()
    save_learner(I2S().fit(d.spirit(), d.success), p)
    with safe_open(str(p), framework="pt") as f:
        meta = f.metadata()
    head = json.loads(meta["torchbc"])
    save_file(load_file(str(p)), str(p), metadata={"torchbc": json.dumps({**head, "version": 7})})
    with pytest.raises(UsageError, match="format version 7; this torchbc reads 1"):
        load_learner(p)


def test_checkpoints_of_another_version_are_refused(tmp_path) -> None:
    from torchbc.experiment import evaluate, train
    from torchbc.experiment.evaluate import Results
    from torchbc.experiment.train import Progress

    cfg = TrainConfig(source="simple", runs=2)
    ecfg = EvalConfig(targets=("simple",), tasks=2)
    for version, ckpt, state, load in [
        (3, train.checkpoint(cfg, str(tmp_path / "t")), Progress(cfg), lambda c: Progress.load(c, cfg)),
        (9, evaluate.checkpoint(ecfg, str(tmp_path / "e")), Results(ecfg), lambda c: Results.load(c, ecfg)),
    ]:
        os.makedirs(os.path.dirname(ckpt.path), exist_ok=True)
        state.save(ckpt)
        assert load(ckpt) is not None
        z = load_npz(ckpt.path, "x")
        head = json.loads(str(z["header"]))
        save_npz(ckpt.path, {**z, "header": np.array(json.dumps({**head, "version": version}))})
        with pytest.raises(UsageError, match=f"format version {version}"):
            load(ckpt)


class Boom:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_no_loader_runs_a_pickle_payload(tmp_path) -> None:
    from torchbc.experiment.checkpoint import Checkpoint
    from torchbc.experiment.evaluate import Results
    from torchbc.experiment.train import Progress

    marker = tmp_path / "pwned"
    payload = pickle.dumps(Boom(str(marker)))
    loaders = [
        lambda p: BehaviourSet.load(p),
        lambda p: load_learner(p),
        lambda p: Progress.load(Checkpoint(str(p), "train", "x"), TrainConfig(source="simple", runs=2)),
        lambda p: Results.load(Checkpoint(str(p), "evaluate", "x"), EvalConfig(targets=("simple",), tasks=2)),
        lambda p: load_npz(p, "file"),
    ]
    for i, load in enumerate(loaders):
        for blob in (payload, b"PK\x03\x04" + payload, b"\x93NUMPY" + payload):
            p = tmp_path / f"f{i}.bin"
            p.write_bytes(blob)
            with pytest.raises(UsageError):
                load(p)
    # an .npz holding an object array (which only pickle could load)
    np.savez(tmp_path / "obj.npz", header=np.array([Boom(str(marker))], dtype=object))
    with pytest.raises(UsageError):
        BehaviourSet.load(tmp_path / "obj.npz")
    assert not marker.exists()
