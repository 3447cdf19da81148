"""Shards on a Ray cluster (`--ray`): `RayExecutor`, one of the executors of `torchbc.experiment.shards`.

Ray is optional (`pip install 'torchbc[ray]'`). A shard whose worker dies is
re-run by Ray (`RaySettings.retries` times); a shard reaches the caller exactly
once, so nothing is lost or counted twice.

Progress: on Ray each shard's worker sends its steps, gathered over at most
`PROGRESS_EVERY_S`, to a small actor that the driver polls as it waits; when a
shard's results arrive the driver sends one correcting step, so each shard's
steps add up exactly to its results (a re-run shard counts twice only while it
runs again; steps that arrive later are dropped). If the actor cannot be used,
progress falls back to one step per finished shard.

`Shard`, `run_shard`, `shard_step`, `LocalExecutor` and `log`
live in `torchbc.experiment.shards` and are importable from here too.
"""

from __future__ import annotations

import os
import socket
import sys
import time
from collections.abc import Iterator, Sequence
from dataclasses import astuple, replace
from typing import Any

import torch

from torchbc.core.run import Step
from torchbc.core.search import RunResult
from torchbc.errors import UsageError
from torchbc.experiment.devices import parse_device
from torchbc.experiment.shards import (  # noqa: F401  (importable from here as before)
    LocalExecutor,
    Progress,
    Shard,
    log,
    run_shard,
    shard_step,
)

RAY_INSTALL = "pip install 'torchbc[ray]'"
PROBE_TIMEOUT_S = 120.0
CONNECT_TIMEOUT_S = 5.0
PROGRESS_EVERY_S = 0.5
"""A Ray shard sends its progress at most this often; the driver polls for it as often."""


class _ProgressSink:
    """The Ray actor that collects shards' progress for the driver (`put` from workers, `take` by the driver)."""

    def __init__(self) -> None:
        self.items: list[tuple[int, tuple[int, int, int, int]]] = []

    def put(self, index: int, step: tuple[int, int, int, int]) -> None:
        self.items.append((index, step))

    def take(self) -> list[tuple[int, tuple[int, int, int, int]]]:
        items, self.items = self.items, []
        return items


class _Relay:
    """A worker's side of the progress of one shard: steps gathered and sent at most every PROGRESS_EVERY_S."""

    def __init__(self, sink: Any, index: int) -> None:
        self.sink, self.index = sink, index
        self.pending = Step()
        self.last = time.monotonic()

    def __call__(self, step: Step) -> None:
        self.pending += step
        now = time.monotonic()
        if self.sink is not None and now - self.last >= PROGRESS_EVERY_S:
            self.last = now
            try:
                self.sink.put.remote(self.index, astuple(self.pending))
            except Exception:  # progress is a display: never let it stop a shard
                self.sink = None
            self.pending = Step()


def _ray_shard(shard: Shard, device: str, sink: Any, *bcs: Any) -> list[tuple[Any, RunResult]]:
    """A shard on a Ray worker (BC objects travel separately, each put once in the object store).

    sink: the driver's progress actor, or None.
    """
    methods = tuple((label, scorer, bc) for (label, scorer, _), bc in zip(shard.methods, bcs))
    relay = _Relay(sink, shard.index) if sink is not None else None
    return run_shard(replace(shard, methods=methods), device, progress=relay)


def import_ray() -> Any:
    try:
        import ray
    except ImportError:
        raise UsageError(f"--ray needs Ray, which is not installed here; install it with: {RAY_INSTALL}") from None
    return ray


def _first_line(e: BaseException) -> str:
    text = str(e).strip().splitlines()
    return f"{type(e).__name__}: {text[0] if text else ''}".rstrip(": ")


def check_reachable(address: str) -> None:
    """A quick TCP check of HOST:PORT, so an unreachable cluster fails in seconds, not after Ray's long retries."""
    hostport = address[len("ray://") :] if address.startswith("ray://") else address
    host, _, port = hostport.rpartition(":")
    host = host.strip("[]")
    try:
        with socket.create_connection((host, int(port)), timeout=CONNECT_TIMEOUT_S):
            pass
    except OSError as e:
        why = e.strerror or type(e).__name__
        raise UsageError(
            f"--ray {address}: cannot reach a Ray cluster there ({why}); start one with "
            "'ray start --head' and give its address, or use --ray local"
        ) from None


# Sent by value (its module is not importable), so it runs even where torchbc is missing.
_PROBE_SOURCE = """
def probe():
    import sys
    try:
        import torchbc
    except Exception as e:
        return None, type(e).__name__ + ": " + str(e), sys.executable
    return torchbc.__version__, "", sys.executable
"""


def _probe_function() -> Any:
    ns: dict = {"__name__": "__torchbc_probe__"}
    exec(_PROBE_SOURCE, ns)
    return ns["probe"]


def _give_up(message: str) -> None:
    print(message, file=sys.stderr, flush=True)
    os._exit(2)


class RayExecutor:
    """Shards as Ray tasks, `max_in_flight` at a time, yielded as they complete."""

    def __init__(self, settings: Any, device: str, shard_mb: float = 0.0) -> None:
        if settings.address == "local":  # a private single-machine instance: keep every address on loopback
            os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        ray = import_ray()
        self.shard_mb = shard_mb
        self.ray = ray
        self.settings = settings
        address = settings.address
        dev = parse_device(device)  # the cluster's GPUs are checked below, not this machine's
        self.started = False
        if not ray.is_initialized():
            if address == "local":
                self._init(address="local", num_cpus=os.cpu_count() or 1)
            else:
                if address != "auto":
                    check_reachable(address)
                self._init(address=address)
            self.started = True
        try:
            self._check_cluster(dev)
        except BaseException:
            self.close()
            raise
        # a worker sees only the GPUs Ray gave it, so shards name the device without an index
        self.device = "cuda" if dev.type == "cuda" else "cpu"
        # (this process trains the autoencoder: a GPU index it lacks falls back to the CPU, as no CUDA does)
        local_ok = torch.cuda.is_available() and (dev.index or 0) < torch.cuda.device_count()
        self.local_device = dev if dev.type == "cpu" or local_ok else torch.device("cpu")
        self._remote = ray.remote(_ray_shard).options(
            num_cpus=settings.cpus_per_shard,
            num_gpus=settings.gpus_per_shard if dev.type == "cuda" else 0,
            memory=int(shard_mb * 2**20) or None,
            max_retries=settings.retries,
            retry_exceptions=False,
        )

    def _init(self, **kw: Any) -> None:
        import threading

        # ray.init can wait without end on a GCS it reached but cannot use (e.g. a cluster that
        # registered another IP of this machine); nothing is written yet, so give up cleanly.
        wait = self.settings.connect_timeout_s
        msg = (
            f"error: --ray {self.settings.address}: the Ray cluster did not accept this process within {wait:g} s "
            "(for a cluster started on this machine try --ray auto; see ray.connect_timeout_s)"
        )
        timer = threading.Timer(wait, _give_up, args=(msg,))
        timer.daemon = True
        timer.start()
        try:
            self.ray.init(logging_level="ERROR", log_to_driver=False, include_dashboard=False, **kw)
        except Exception as e:  # ConnectionError, AuthenticationError, ValueError, RuntimeError, ...
            raise UsageError(
                f"--ray {self.settings.address}: cannot connect to a Ray cluster ({_first_line(e)}); "
                "--ray none runs without Ray"
            ) from None
        finally:
            timer.cancel()

    def _check_cluster(self, dev: torch.device) -> None:
        from torchbc import __version__

        ray, s = self.ray, self.settings
        res = ray.cluster_resources()
        cpus, gpus = float(res.get("CPU", 0)), float(res.get("GPU", 0))
        where = f"the Ray cluster ({s.address})"
        if cpus < s.cpus_per_shard:
            raise UsageError(f"{where} has {cpus:g} CPUs; ray.cpus_per_shard = {s.cpus_per_shard} could never run")
        if dev.type == "cuda" and gpus < s.gpus_per_shard:
            raise UsageError(
                f"--device {dev}: {where} has {gpus:g} GPUs; ray.gpus_per_shard = {s.gpus_per_shard:g} "
                "could never run; use --device cpu or a cluster with GPUs"
            )
        slots = gpus / s.gpus_per_shard if dev.type == "cuda" else cpus / s.cpus_per_shard
        self.slots = max(1, int(slots))
        self.parallel = self.slots  # shards at once, what the callers cut their work for (shards.blocks)
        self.max_in_flight = s.max_in_flight or 2 * self.slots
        self.nodes = [n for n in ray.nodes() if n.get("Alive") and n.get("Resources", {}).get("CPU", 0) > 0]
        most = max((n["Resources"].get("memory", 0) / 2**20 for n in self.nodes), default=0.0)
        if self.shard_mb and most < self.shard_mb:
            raise UsageError(
                f"{where}: a shard needs about {self.shard_mb / 1024:.1f} GB but no node offers more than "
                f"{most / 1024:.1f} GB to Ray tasks; lower --batch-runs"
            )
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        probe = ray.remote(_probe_function())
        refs = [
            probe.options(
                num_cpus=0, scheduling_strategy=NodeAffinitySchedulingStrategy(n["NodeID"], soft=False)
            ).remote()
            for n in self.nodes
        ]
        try:
            answers = ray.get(refs, timeout=PROBE_TIMEOUT_S)
        except Exception as e:
            raise UsageError(
                f"{where}: workers did not answer a check within {PROBE_TIMEOUT_S:.0f} s ({_first_line(e)})"
            ) from None
        for n, (version, err, exe) in zip(self.nodes, answers):
            ip = n.get("NodeManagerAddress", "?")
            if version is None:
                raise UsageError(
                    f"{where}: workers on node {ip} cannot import torchbc ({err}; python {exe}); "
                    "install torchbc on every node (pip install 'torchbc[ray]') and restart the cluster"
                )
            if version != __version__:
                raise UsageError(
                    f"{where}: workers on node {ip} run torchbc {version}, this process {__version__}; "
                    "install the same version on every node"
                )
        self.description = (
            f"Ray cluster ({s.address}): {len(self.nodes)} node(s), {cpus:g} CPUs, {gpus:g} GPUs; "
            f"up to {self.max_in_flight} shards in flight"
        )

    def map(
        self, shards: Sequence[Shard], progress: "Progress | None" = None
    ) -> Iterator[tuple[Shard, list[tuple[Any, RunResult]]]]:
        """(shard, results) as shards complete; progress(shard, step) as their workers report (module docstring)."""
        ray = self.ray
        put: dict[int, Any] = {}
        pending: dict[Any, Shard] = {}
        todo = iter(shards)
        sink = self._progress_sink() if progress is not None else None
        by_index = {s.index: s for s in shards}
        seen: dict[int, Step] = {}  # steps passed on per shard still running
        finished: set[int] = set()
        asked: list = []  # the sink's answer still to come, if any (never waited for)

        def drain() -> None:
            nonlocal sink
            if sink is None:
                return
            try:
                if not asked:
                    asked.append(sink.take.remote())
                if not ray.wait(asked, timeout=0)[0]:
                    return
                items = ray.get(asked.pop())
                asked.append(sink.take.remote())  # the next answer, ready by the next poll
            except Exception:  # the actor is gone: per-shard progress from here on
                sink = None
                return
            for index, fields_ in items:
                if index in finished or index not in by_index:
                    continue  # late news of a shard already counted exactly
                step = Step(*fields_)
                seen[index] = seen.get(index, Step()) + step
                progress(by_index[index], step)

        def submit() -> bool:
            s = next(todo, None)
            if s is None:
                return False
            bcs = []
            for _, _, bc in s.methods:
                if bc is not None and not isinstance(bc, str):
                    if id(bc) not in put:
                        put[id(bc)] = ray.put(bc)
                    bc = put[id(bc)]
                bcs.append(bc)
            bare = replace(s, methods=tuple((label, scorer, None) for label, scorer, _ in s.methods))
            pending[self._remote.remote(bare, self.device, sink, *bcs)] = s
            return True

        while len(pending) < self.max_in_flight and submit():
            pass
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1, timeout=PROGRESS_EVERY_S if sink is not None else None)
                drain()
                if not done:
                    continue
                s = pending.pop(done[0])
                results = self._result(done[0], s)
                if progress is not None:  # make the shard's steps add up to its results
                    finished.add(s.index)
                    progress(s, shard_step(s, results) - seen.pop(s.index, Step()))
                yield s, results
                submit()
        finally:
            for ref in pending:
                ray.cancel(ref, force=True)
            if sink is not None:
                try:
                    ray.kill(sink)
                except Exception:
                    pass

    def _progress_sink(self) -> Any:
        """The progress actor (no CPU of its own), or None if Ray cannot start one."""
        try:
            sink = self.ray.remote(_ProgressSink).options(num_cpus=0, max_restarts=0).remote()
            # wait until it runs, so the first shards' workers can already report to it
            self.ray.get(sink.take.remote(), timeout=60)
            return sink
        except Exception:
            return None

    def _result(self, ref: Any, s: Shard) -> list[tuple[Any, RunResult]]:
        ray = self.ray
        try:
            return ray.get(ref)
        except ray.exceptions.RayTaskError as e:
            cause = getattr(e, "cause", None)
            if isinstance(cause, UsageError):
                raise cause from None
            raise UsageError(
                f"shard {s.index} ({s.domain_name}, {s.n_runs} runs) failed on a Ray worker: {_first_line(cause or e)}"
            ) from None
        except ray.exceptions.RayError as e:
            raise UsageError(
                f"shard {s.index} ({s.domain_name}, {s.n_runs} runs) was lost after "
                f"{self.settings.retries} retries ({_first_line(e)}); the checkpoint holds every shard "
                "finished before it: run again with --resume"
            ) from None

    def close(self) -> None:
        if self.started and self.ray.is_initialized():
            self.ray.shutdown()
        self.started = False
