"""The training data of BC learning: initial set I and success set S (design §7).

For every source run that succeeds, the behaviour of the first individual it
evaluated joins I and that of the successful individual joins S. A behaviour is
stored raw (its sensor-state and action sequences), so any BC, including ones
not yet written, can be computed from the same file.

A training that records lineages (docs/beyond.md) also stores, for every solved run,
the ancestors of its successful individual (`torchbc.learners.lineage.LineageSet`):
format version 2, with five more arrays. A set without lineages is written exactly as
before (version 1), and both versions load.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
import torch

from torchbc.core.bcs import spirit_sparse
from torchbc.core.search import RunResult
from torchbc.errors import UsageError
from torchbc.fileio import check_format, load_npz, meta_string, save_npz
from torchbc.learners.lineage import LineageSet
from torchbc.maze import get_domain
from torchbc.sensors import PAD_ACTION, PAD_STATE, n_spirit_features

FORMAT = "torchbc.behaviours"
FORMAT_VERSION = 1
LINEAGE_VERSION = 2  # version 1 plus the lineage arrays (torchbc.learners.lineage)


@dataclass(frozen=True, eq=False)
class BehaviourSet:
    """Behaviours of I and S, one row each, in source-run order (I then S per run).

    Attributes:
        domain: the source domain's name.
        states: int32 [N, T] sensor states, -1 after the end.
        actions: int8 [N, T] actions, 3 after the end.
        success: bool [N], True for rows of S, False for rows of I.
        task_seed: int64 [N], the source task each row came from.
        lineages: the ancestors of each S row's individual (None: not recorded).
    """

    domain: str
    states: np.ndarray
    actions: np.ndarray
    success: np.ndarray
    task_seed: np.ndarray
    lineages: "LineageSet | None" = None

    def __post_init__(self) -> None:
        n = self.states.shape[0]
        if self.states.ndim != 2 or self.actions.shape != self.states.shape:
            raise UsageError(f"states {self.states.shape} and actions {self.actions.shape} must both be [N, T]")
        if self.success.shape != (n,) or self.task_seed.shape != (n,):
            raise UsageError(f"success and task_seed must have one entry per behaviour ({n})")
        bad = (self.states < -1) | (self.states >= self.n_states)
        if bool(bad.any()):
            raise UsageError(f"sensor states must lie in -1 to {self.n_states - 1} for domain {self.domain!r}")
        if bool(((self.actions < 0) | (self.actions > PAD_ACTION)).any()):
            raise UsageError(f"actions must lie in 0 to {PAD_ACTION} ({PAD_ACTION} = after the end)")
        if self.lineages is not None:
            lin = self.lineages
            if not np.array_equal(np.sort(lin.runs), np.sort(self.task_seed[self.success])):
                raise UsageError("the lineages must cover exactly the runs of the S rows")
            if bool(((lin.states < -1) | (lin.states >= self.n_states)).any()):
                raise UsageError(f"lineage sensor states must lie in -1 to {self.n_states - 1}")
            if bool(((lin.actions < 0) | (lin.actions > PAD_ACTION)).any()):
                raise UsageError(f"lineage actions must lie in 0 to {PAD_ACTION}")

    @property
    def n_states(self) -> int:
        return get_domain(self.domain).n_states

    @property
    def n_features(self) -> int:
        """Length of a SPIRIT vector in this domain: n_states · 3."""
        return n_spirit_features(self.n_states)

    def __len__(self) -> int:
        return int(self.states.shape[0])

    @property
    def n_initial(self) -> int:
        return int((~self.success).sum())

    @property
    def n_success(self) -> int:
        return int(self.success.sum())

    @classmethod
    def from_arrays(cls, domain: str, z: "Mapping[str, np.ndarray]") -> "BehaviourSet":
        """The set held in a checkpoint's arrays `z` (states, actions, success, task_seed), in its dtypes."""
        return cls(
            domain,
            z["states"].astype(np.int32),
            z["actions"].astype(np.int8),
            z["success"].astype(bool),
            z["task_seed"].astype(np.int64),
            LineageSet.from_arrays(z) if "lineage_runs" in z else None,
        )

    def arrays(self) -> dict[str, np.ndarray]:
        """The arrays a checkpoint stores (`from_arrays` reads them back), the lineages' too if recorded."""
        out = {"states": self.states, "actions": self.actions, "success": self.success, "task_seed": self.task_seed}
        return {**out, **(self.lineages.arrays() if self.lineages is not None else {})}

    def take(self, rows: np.ndarray) -> "BehaviourSet":
        """The set of `rows` (indices or a mask), in that order; the lineages of the runs whose S rows stay."""
        success, seeds = self.success[rows], self.task_seed[rows]
        lin = None
        if self.lineages is not None:
            lin = self.lineages.keep(seeds[success]).sorted()
        return BehaviourSet(self.domain, self.states[rows], self.actions[rows], success, seeds, lin)

    @classmethod
    def from_runs(cls, domain: str, results: Sequence[RunResult]) -> "BehaviourSet":
        """I and S from search results: the first and the successful behaviour of each solved run."""
        rows = []
        for r in results:
            if r.solved:
                rows.append((r.first, False, r.task_seed))
                rows.append((r.success, True, r.task_seed))
        tracked = any(r.lineage is not None or r.ancestors_peak > 0 for r in results)
        lin = LineageSet.from_runs(results) if tracked else None
        return replace(cls.concat(domain, [cls._of(domain, rows)]), lineages=lin)

    @classmethod
    def _of(cls, domain: str, rows: list) -> "BehaviourSet":
        steps = max([len(b.states) for b, _, _ in rows], default=0)
        states = np.full((len(rows), steps), PAD_STATE, dtype=np.int32)
        actions = np.full((len(rows), steps), PAD_ACTION, dtype=np.int8)
        for i, (b, _, _) in enumerate(rows):
            states[i, : len(b.states)] = b.states
            actions[i, : len(b.actions)] = b.actions
        return cls(
            domain=get_domain(domain).name,
            states=states,
            actions=actions,
            success=np.array([s for _, s, _ in rows], dtype=bool),
            task_seed=np.array([t for _, _, t in rows], dtype=np.int64),
        )

    @classmethod
    def concat(cls, domain: str, parts: Sequence["BehaviourSet"]) -> "BehaviourSet":
        """Rows of several sets of one domain, in order (episode lengths padded to the longest)."""
        lin = LineageSet.concat([p.lineages for p in parts]) if parts else None
        parts = [p for p in parts if len(p)]
        steps = max([p.states.shape[1] for p in parts], default=0)

        def pad(a: np.ndarray, fill: int) -> np.ndarray:
            out = np.full((a.shape[0], steps), fill, dtype=a.dtype)
            out[:, : a.shape[1]] = a
            return out

        return cls(
            domain=get_domain(domain).name,
            states=np.concatenate([pad(p.states, PAD_STATE) for p in parts]) if parts else np.zeros((0, 0), np.int32),
            actions=np.concatenate([pad(p.actions, PAD_ACTION) for p in parts]) if parts else np.zeros((0, 0), np.int8),
            success=np.concatenate([p.success for p in parts]) if parts else np.zeros(0, bool),
            task_seed=np.concatenate([p.task_seed for p in parts]) if parts else np.zeros(0, np.int64),
            lineages=lin,
        )

    def spirit(self) -> sp.csr_matrix:
        """float64 CSR [N, n_states · 3]: each behaviour's SPIRIT_o vector minus 1/3.

        The constant shift changes no distance and no I2S/XS weight (both use
        differences only), and it makes the vectors sparse: only visited states
        are stored, so a forest dataset (196,608 features) fits in a few MB.
        """
        n, d = len(self), self.n_features
        if n == 0:
            return sp.csr_matrix((0, d))
        out = []
        for lo in range(0, n, 4096):
            s = torch.from_numpy(self.states[lo : lo + 4096])
            a = torch.from_numpy(self.actions[lo : lo + 4096])
            coo = spirit_sparse(s, a, self.n_states)
            idx = coo.indices().numpy()
            out.append(sp.csr_matrix((coo.values().numpy().astype(np.float64), (idx[0], idx[1])), shape=(len(s), d)))
        return sp.vstack(out, format="csr")

    def save(self, path: "str | os.PathLike") -> None:
        """Write the set (version 1 without lineages, byte for byte as before; version 2 with them)."""
        version = FORMAT_VERSION if self.lineages is None else LINEAGE_VERSION
        header = {"format": FORMAT, "version": version, "domain": self.domain}
        if self.lineages is not None:
            header["lineages"] = True
        arrays = {
            "header": np.array(json.dumps(header)),
            "states": self.states,
            "actions": self.actions,
            "success": self.success,
            "task_seed": self.task_seed,
        }
        save_npz(path, {**arrays, **(self.lineages.arrays() if self.lineages is not None else {})})

    @classmethod
    def load(cls, path: "str | os.PathLike", what: str = "dataset") -> "BehaviourSet":
        """Read a file written by `save` (no pickle); UsageError if it is not one."""
        path = os.fspath(path)
        z = load_npz(path, what)
        try:
            header = json.loads(meta_string(z, "header", path, what))
        except json.JSONDecodeError:
            raise UsageError(f"{what} {path!r} has a broken header") from None
        version = header.get("version") if isinstance(header, dict) else None
        known = (FORMAT_VERSION, LINEAGE_VERSION)
        if isinstance(header, dict) and header.get("format") == FORMAT and version not in known:
            raise UsageError(
                f"{what} {path!r} has format version {version!r}; this torchbc reads {' and '.join(map(str, known))}"
            )
        version = version if version in known else FORMAT_VERSION
        check_format(header, FORMAT, version, path, what, "a torchbc behaviour set")
        want = {"states": "i", "actions": "i", "success": "b", "task_seed": "i"}
        for k, kind in want.items():
            if k not in z or z[k].dtype.kind != kind:
                raise UsageError(f"{what} {path!r} lacks a valid {k!r} array")
        try:
            return cls(
                domain=get_domain(str(header.get("domain"))).name,
                states=z["states"].astype(np.int32),
                actions=z["actions"].astype(np.int8),
                success=z["success"],
                task_seed=z["task_seed"].astype(np.int64),
                lineages=LineageSet.from_arrays(z) if version == LINEAGE_VERSION else None,
            )
        except UsageError as e:
            raise UsageError(f"{what} {path!r}: {e}") from None
