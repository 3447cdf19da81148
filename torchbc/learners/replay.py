"""The autoencoder's replay stream under `partial_fit` (design §7.5): the buffer, the generator and
Adam's state, and how they are stored (safetensors tensors plus JSON facts, never pickle)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp
import torch

from torchbc.learners.mlp import AdamState, Network


def rng_state(rng: np.random.Generator) -> dict:
    """A PCG64 generator's state as JSON-able facts (its 128-bit integers as text)."""
    st = rng.bit_generator.state
    if st["bit_generator"] != "PCG64":
        raise ValueError(f"cannot store a {st['bit_generator']} generator")
    return {
        "bit_generator": "PCG64",
        "state": str(st["state"]["state"]),
        "inc": str(st["state"]["inc"]),
        "has_uint32": int(st["has_uint32"]),
        "uinteger": int(st["uinteger"]),
    }


def rng_from_state(state: dict) -> np.random.Generator:
    """The generator `rng_state` described; ValueError (or KeyError, TypeError) if it describes none."""
    if state.get("bit_generator") != "PCG64":
        raise ValueError(f"unknown generator {state.get('bit_generator')!r}")
    bits = np.random.PCG64()
    bits.state = {
        "bit_generator": "PCG64",
        "state": {"state": int(state["state"]), "inc": int(state["inc"])},
        "has_uint32": int(state["has_uint32"]),
        "uinteger": int(state["uinteger"]),
    }
    return np.random.Generator(bits)


@dataclass(frozen=True, eq=False)
class ReplayStream:
    """The autoencoder's state under `partial_fit` (design §7.5).

    buffer: float64 CSR [≤ replay_size, n_features], the replay buffer (global SPIRIT layout).
    seen: how many rows all partial_fit calls have offered (the buffer holds min(seen, replay_size)).
    rng_state: the generator of reservoir draws and batch orders, as `rng_state` gives it.
    adam: Adam's moments and step count (torchbc.learners.mlp.AdamState), in the network's layout.
    """

    buffer: sp.csr_matrix
    seen: int
    rng_state: dict
    adam: AdamState


def reservoir(
    buffer: sp.csr_matrix, seen: int, rows: sp.csr_matrix, size: int, rng: np.random.Generator
) -> sp.csr_matrix:
    """The buffer after offering `rows` to it (Vitter's Algorithm R).

    While the buffer has room, rows are appended (no draw); row number t (0-based
    over the whole stream) after that draws j uniform in 0..t and replaces slot j
    if j < size. After n rows, every one of them is in the buffer with
    probability min(1, size / n), whichever chunk it came in.
    """
    n_buf, m = buffer.shape[0], rows.shape[0]
    free = max(0, min(size - n_buf, m))
    src = np.arange(n_buf + free)
    rest = m - free
    if rest > 0:
        t = seen + free + np.arange(rest, dtype=np.int64)
        j = rng.integers(0, t + 1)
        for i in np.flatnonzero(j < size):  # in stream order: a later row replacing the same slot wins
            src[j[i]] = n_buf + free + i
    return sp.vstack([buffer, rows], format="csr", dtype=np.float64)[src]


def stream_tensors(stream: ReplayStream, net: Network) -> tuple[dict, dict]:
    """(tensors, facts) of a stream: `stream.buffer.data/indices/indptr` (CSR), `stream.adam.<i>.step/
    exp_avg/exp_avg_sq` per nn.Linear parameter in its layout (the step an int64 scalar); rows seen,
    buffer rows and the generator's state."""
    buf = stream.buffer
    tensors = {
        "stream.buffer.data": torch.from_numpy(np.ascontiguousarray(buf.data, dtype=np.float64)),
        "stream.buffer.indices": torch.from_numpy(buf.indices.astype(np.int64)),
        "stream.buffer.indptr": torch.from_numpy(buf.indptr.astype(np.int64)),
    }
    for i, (m, v) in enumerate(zip(net.torch_params(stream.adam.m), net.torch_params(stream.adam.v))):
        tensors[f"stream.adam.{i}.step"] = torch.tensor(int(stream.adam.step), dtype=torch.int64)
        tensors[f"stream.adam.{i}.exp_avg"] = torch.from_numpy(m)
        tensors[f"stream.adam.{i}.exp_avg_sq"] = torch.from_numpy(v)
    return tensors, {"seen": int(stream.seen), "rows": int(buf.shape[0]), "rng": dict(stream.rng_state)}


def load_stream(
    tensors: dict, info: dict, net: Network, vocab: np.ndarray, n_features: int, replay_size: int
) -> ReplayStream:
    """The inverse of `stream_tensors` for a network `net` over `vocab`; ValueError if anything does not fit."""
    if len(np.unique(vocab)) != vocab.size:
        raise ValueError("the vocabulary repeats a feature")
    rows, seen = int(info["rows"]), int(info["seen"])
    if rows != min(seen, int(replay_size)) or rows < 1:
        raise ValueError(f"a buffer of {rows} rows does not fit {seen} rows seen (replay_size {replay_size})")
    data = tensors["stream.buffer.data"].numpy()
    indices = tensors["stream.buffer.indices"].numpy()
    indptr = tensors["stream.buffer.indptr"].numpy()
    if data.dtype != np.float64 or indices.dtype != np.int64 or indptr.dtype != np.int64:
        raise ValueError("the replay buffer has the wrong dtypes")
    buffer = sp.csr_matrix((data, indices, indptr), shape=(rows, n_features))
    buffer.check_format(full_check=True)
    if not np.isfinite(buffer.data).all():
        raise ValueError("the replay buffer is not finite")
    state = dict(info["rng"])
    rng_from_state(state)  # checks it
    return ReplayStream(buffer=buffer, seen=seen, rng_state=state, adam=_load_adam(tensors, net))


def _load_adam(tensors: dict, net: Network) -> AdamState:
    """Adam's state from `stream.adam.<i>.*` (all parameters or none: none is a fresh state). Format 1
    files hold torch's float32 step per parameter: accepted where every one is the same whole number."""
    shapes = [p.shape for p in net.torch_params()]
    extra = [k for k in tensors if k.startswith("stream.adam.") and int(k.split(".")[2]) >= len(shapes)]
    if extra:
        raise ValueError(f"Adam's state names a parameter the network does not have ({extra[0]})")
    keys = [[f"stream.adam.{i}.{k}" for k in ("step", "exp_avg", "exp_avg_sq")] for i in range(len(shapes))]
    present = [k in tensors for ks in keys for k in ks]
    if not any(present):
        return AdamState.zeros(net.n_params)
    if not all(present):
        raise ValueError("Adam's state is incomplete")
    steps, moments = set(), ([], [])
    for i, (ks, shape) in enumerate(zip(keys, shapes)):
        step, avg, sq = (tensors[k] for k in ks)
        if step.numel() != 1 or tuple(avg.shape) != shape or tuple(sq.shape) != shape:
            raise ValueError(f"Adam's state of parameter {i} does not fit its shape {shape}")
        if avg.dtype != torch.float32 or sq.dtype != torch.float32:
            raise ValueError(f"Adam's moments of parameter {i} are not float32")
        s = float(step.reshape(()).item())
        if not (0 <= s < 2**53 and s == int(s)):
            raise ValueError(f"Adam's step count {s} of parameter {i} is not a whole number")
        steps.add(int(s))
        moments[0].append(avg.numpy())
        moments[1].append(sq.numpy())
    if len(steps) != 1:
        raise ValueError(f"Adam's parameters have different step counts {sorted(steps)}")
    m, v = (net.from_torch_params(ms) for ms in moments)
    return AdamState(m, v, steps.pop())
