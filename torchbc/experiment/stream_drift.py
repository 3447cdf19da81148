"""`diagnose --stream`: how much each update of a task stream's learner moved its BC (design §12).

The updates are replayed from the stream's checkpoint (`stream_drift`); `write_drift` writes
drift.csv, drift.png, TensorBoard scalars and summary.json.
"""

from __future__ import annotations

import math
import os
from typing import Any

import numpy as np
import torch

from torchbc.analysis.diagnostics import neighbourhood_preservation
from torchbc.analysis.figures_diagnose import drift_figure
from torchbc.errors import UsageError
from torchbc.experiment.runfolder import finish
from torchbc.fileio import SUMMARY, write_atomic, write_csv, write_json


def _fmt(x: float) -> str:
    return "" if x is None or not math.isfinite(float(x)) else f"{float(x):.6g}"


DRIFT_HEADER = ("update", "tasks", "seen_I", "seen_S", "neighbour_drift", "weight_change", "probe")
DRIFT_PROBE = 2000  # the most stream behaviours the neighbour drift is measured on


def _weights(est: Any) -> "np.ndarray | None":
    w = getattr(est, "weights_", None)
    return None if w is None else np.array(w, dtype=np.float64)  # a copy: the learner's own may change


def _distances(est: Any, x: Any) -> torch.Tensor:
    """float64 [n, n]: the learned BC's distances between the rows of x (Euclidean in its transform),
    from sparse products when the transform is sparse (forest SPIRIT rows have 196,608 columns)."""
    import scipy.sparse as sp

    z = est.transform(x)
    if sp.issparse(z):
        g = torch.from_numpy(np.asarray((z @ z.T).todense(), dtype=np.float64))
    else:
        zt = torch.from_numpy(np.asarray(z, dtype=np.float64))
        g = zt @ zt.T
    sq = torch.diagonal(g)
    return (sq[:, None] + sq[None, :] - 2 * g).clamp_min_(0).sqrt_()


def check_stream_folder(folder: str) -> None:
    """UsageError unless `folder` holds a task stream (its config.toml and checkpoint.npz)."""
    if not all(os.path.isfile(os.path.join(folder, f)) for f in ("config.toml", "checkpoint.npz")):
        raise UsageError(
            f"--stream {folder!r} is not a task stream's folder (no config.toml and checkpoint.npz); "
            "allowed: an output folder of torchbc stream"
        )


def stream_drift(folder: str, device: Any, k: int = 15) -> tuple[list[tuple], dict]:
    """How much each update of a task stream's learner moved its BC (rows of DRIFT_HEADER, facts).

    The updates are replayed from the stream's checkpoint: its start (--bcs) and
    the stream runs' I and S fed in the same chunks, with `partial_fit`, which is
    deterministic, so the replayed learner is the stream's (checked against the
    learner the checkpoint holds). For every update, on a fixed probe (the first
    DRIFT_PROBE stream behaviours): neighbour drift = 1 − the neighbourhood
    preservation of the new BC's k nearest neighbours against the old BC's (0: no
    behaviour's neighbours changed); and for weight learners 1 − the cosine of the
    old and new weight vectors.
    """
    from torchbc.experiment.config import from_dict
    from torchbc.experiment.runfolder import saved_settings
    from torchbc.experiment.stream import (
        CONFIG as STREAM_CONFIG,
    )
    from torchbc.experiment.stream import (
        StreamConfig,
        StreamState,
        feed,
        learned_bc,
        load_start,
        make_stream_learner,
        start_learner,
    )
    from torchbc.experiment.stream import (
        checkpoint as stream_checkpoint,
    )

    check_stream_folder(folder)
    path = os.path.join(folder, STREAM_CONFIG)
    cfg = from_dict(StreamConfig, saved_settings(path))  # as the version that wrote it ([dnn] keys added later)
    st = StreamState.load(stream_checkpoint(cfg, folder), cfg, device)
    start = load_start(cfg)
    est = start_learner(cfg, start, device)[0] if start is not None else None
    data = st.behaviours()
    probe = data.spirit()[: min(DRIFT_PROBE, len(data))]
    rows, fed, prev = [], 0, est
    for u, h in enumerate(st.history[1:], 1):
        chunk = st.between(fed, h["tasks"])
        fed = h["tasks"]
        if not len(chunk):
            continue
        old_bc = learned_bc(prev)
        old_d = _distances(prev, probe) if old_bc is not None else None
        old_w = _weights(prev) if old_bc is not None else None
        if est is None:
            est = make_stream_learner(cfg, device)
        feed(est, chunk)
        nd = wc = float("nan")
        if old_d is not None and learned_bc(est) is not None and probe.shape[0] > 1:
            keep, _ = neighbourhood_preservation(_distances(est, probe)[None], old_d[None], k)
            nd = 1.0 - float(keep[0])
            w0, w1 = old_w, _weights(est)
            if w0 is not None and w1 is not None:
                den = float(np.linalg.norm(w0) * np.linalg.norm(w1))
                wc = 1.0 - float(w0 @ w1) / den if den > 0 else float("nan")
        rows.append((u, h["tasks"], h["seen_I"], h["seen_S"], _fmt(nd), _fmt(wc), probe.shape[0]))
        prev = _snapshot(est)
    same = _same_learner(est, st.learner)
    if not same:
        raise UsageError(f"--stream {folder!r}: replaying its updates did not give the learner its checkpoint holds")
    facts = {"stream": folder, "learner": cfg.learner, "tasks": st.done, "updates": len(rows), "replay_equal": same}
    return rows, facts


def _snapshot(est: Any) -> Any:
    """An independent copy of a learner (the next partial_fit must not move it)."""
    import copy

    return copy.deepcopy(est)


def _same_learner(a: Any, b: Any) -> bool:
    if a is None or b is None:
        return a is None and b is None
    wa, wb = _weights(a), _weights(b)
    if wa is not None or wb is not None:
        return wa is not None and wb is not None and bool(np.array_equal(wa, wb))
    sa, sb = a.encoder_.state_dict(), b.encoder_.state_dict()
    return list(sa) == list(sb) and all(torch.equal(sa[n], sb[n]) for n in sa)


def write_drift(folder: str, out: str, device: Any, k: int, extra: dict) -> dict:
    """drift.csv, drift.png, TensorBoard scalars and summary.json of a stream's drift, in `out`."""
    import shutil

    from torch.utils.tensorboard import SummaryWriter

    from torchbc.experiment.tblog import add_figure
    from torchbc.maze.render import save_figure

    rows, facts = stream_drift(folder, device, k)
    write_csv(os.path.join(out, "drift.csv"), DRIFT_HEADER, rows)
    shutil.rmtree(os.path.join(out, "tb"), ignore_errors=True)  # rewritten whole
    fig = drift_figure(rows, facts)
    write_atomic(os.path.join(out, "drift.png"), lambda f: save_figure(fig, f, "png"), binary=True)
    writer = SummaryWriter(os.path.join(out, "tb"))
    try:
        for r in rows:
            if r[4] != "":
                writer.add_scalar("drift/neighbours", float(r[4]), r[1])
            if r[5] != "":
                writer.add_scalar("drift/weights", float(r[5]), r[1])
        add_figure(writer, "figures/drift", fig)
    finally:
        writer.close()
    nd = [float(r[4]) for r in rows if r[4] != ""]
    summary = {
        "format": "torchbc.diagnose.drift",
        "version": 1,
        **facts,
        "k": k,
        "neighbour_drift": {"first": nd[0] if nd else None, "last": nd[-1] if nd else None},
        **extra,
    }
    write_json(os.path.join(out, SUMMARY), summary)
    finish(out)
    return summary
