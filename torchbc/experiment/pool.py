"""Shards on worker processes of this machine (`--workers N`): every core busy, without Ray.

`PoolExecutor(n)` starts n worker processes, each searching with one torch
thread, and hands a shard to whichever worker comes free (one queue for all, so
the last shards balance). Results come back as shards finish, in any order; the
callers merge them by key or in task order, as they do Ray's, so the files never
depend on the order or on n. This process only schedules, checkpoints, draws the
progress bar and writes TensorBoard; the searches run in the workers.

Start: on Linux, while this process runs no other Python thread (tqdm's monitor thread is
stopped first: it would make every later pool of a multi-step command spawn), the workers are
forked from it, so they start at once with everything it has imported (a spawned
worker imports torch and torchbc again, ≈ 2 s of a core each); otherwise (other
threads running, or another OS) they are spawned. Each worker is started once
per command and takes shards until it is closed.

Progress: when asked (the bar is drawn), a worker sends what each generation did
(`torchbc.core.run.Step`) as it ends, before its shard's results, so the bar
moves every generation and each shard's steps add up exactly to its results.

Faults: a worker that dies (killed, out of memory, crashed) is a `UsageError`
naming it, how it ended and the shard it held; the other workers are stopped,
and the caller's checkpoint holds every shard finished before. An exception in a
worker comes back as an error naming the worker and the shard (a `UsageError`
keeps its message; anything else also prints the worker's traceback). Ctrl-C:
the workers ignore SIGINT (a terminal sends it to them too); this process stops
them, and its KeyboardInterrupt goes on as without workers. A worker dies with
this process (PR_SET_PDEATHSIG on Linux; everywhere it checks its parent every
generation), so a killed command leaves no orphan searching or holding a lock.

For tests, the environment variable TORCHBC_POOL_FAULT (comma-separated
`kill:I`, `stall:I` or `raise:I`) makes the worker that takes shard I kill
itself with SIGKILL as it starts it, wait there until it is stopped, or raise
an exception there.
"""

from __future__ import annotations

import gc
import os
import pickle
import signal
import sys
import time
import traceback
from collections import deque
from collections.abc import Iterator, Sequence
from multiprocessing import connection, get_context
from typing import Any

from torchbc.core.run import Step
from torchbc.core.search import RunResult
from torchbc.errors import UsageError
from torchbc.experiment.shards import Progress, Shard, run_shard

STOP_WAIT_S = 5.0
FAULT_ENV = "TORCHBC_POOL_FAULT"

_parent_ends: list = []  # this process's ends of the workers' pipes: a forked worker closes its copies


def _send(conn: Any, msg: Any) -> None:
    # plain pickle: tensors travel as bytes, not as shared-memory handles (torch.multiprocessing's reductions)
    conn.send_bytes(pickle.dumps(msg, protocol=pickle.HIGHEST_PROTOCOL))


def _recv(conn: Any) -> Any:
    return pickle.loads(conn.recv_bytes())


def _start_method() -> str:
    """'fork' on Linux while this process runs no other Python thread (nothing to import again), else 'spawn'.

    Native thread pools do not count: OpenBLAS's (started by importing NumPy) shuts
    down around a fork, and torch's OpenMP pool is never entered by a worker, which
    searches with one thread (as torch's own DataLoader workers do).
    """
    import threading

    _stop_tqdm_monitors()
    return "fork" if sys.platform == "linux" and threading.active_count() == 1 else "spawn"


def _stop_tqdm_monitors() -> None:
    """Stop tqdm's monitor thread, which any bar starts (a disabled one too) and which outlives it.

    Left running it made every later pool of a multi-step command (`paper run`, `beyond run`) spawn
    its workers: 34.8 s instead of 13.9 s for a tiny two-target `paper run` on 2 cores (measured
    2026-12-24). tqdm starts a new monitor with its next bar.
    """
    try:
        from tqdm._monitor import TMonitor
    except ImportError:  # tqdm without its monitor: nothing to stop
        return
    import threading

    for thread in threading.enumerate():
        if isinstance(thread, TMonitor):
            thread.exit()
            if getattr(thread.tqdm_cls, "monitor", None) is thread:
                thread.tqdm_cls.monitor = None


def _faults() -> dict[int, str]:
    out = {}
    for item in os.environ.get(FAULT_ENV, "").split(","):
        what, _, index = item.strip().partition(":")
        if what in ("kill", "stall", "raise") and index.strip().isdigit():
            out[int(index)] = what
    return out


# ----------------------------------------------------------------------------- the worker's side


class _ParentGone(BaseException):
    """The process that started this worker has ended: stop at once."""


def _die_with_parent(parent: int) -> None:
    """Ask Linux to SIGKILL this process when its parent ends; _Relay checks it too, everywhere."""
    if sys.platform == "linux":
        try:
            import ctypes

            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent:
        raise _ParentGone


class _Relay:
    """A worker's progress callback for one shard: checks the parent every generation and (when asked)
    sends it the generation's step (a hundred bytes; a generation takes milliseconds or more)."""

    def __init__(self, conn: Any, index: int, report: bool, parent: int) -> None:
        self.conn, self.index, self.report, self.parent = conn, index, report, parent

    def __call__(self, step: Step) -> None:
        if os.getppid() != self.parent:
            raise _ParentGone
        if self.report:
            _send(self.conn, ("step", self.index, step))


def _peak_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024  # KiB on Linux


def _call(conn: Any, fn: Any, args: tuple) -> None:
    """A worker's side of `PoolExecutor.call`: fn(*args), its value or its error sent back."""
    try:
        value = fn(*args)
    except UsageError as e:
        _send(conn, ("usage", str(e)))
        return
    except Exception as e:
        traceback.print_exc()
        _send(conn, ("error", -1, f"{type(e).__name__}: {e}".splitlines()[0]))
        return
    _send(conn, ("returned", value))


def _worker(conn: Any, number: int, device: str, parent: int) -> None:
    """A worker process: take shards from `conn` and send back their progress and results, until told to stop."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # Ctrl-C is the parent's to handle: it stops the workers
    try:
        _die_with_parent(parent)
        for end in _parent_ends:  # copies a fork gave this worker: only the parent may hold them
            end.close()
        from torchbc.experiment.runfolder import release_inherited_locks

        release_inherited_locks()
        import torch

        torch.set_num_threads(1)  # one thread per worker: the workers fill the cores
        faults = _faults()
        while True:
            try:
                msg = _recv(conn)
            except (EOFError, OSError):
                return
            if msg[0] == "stop":
                return
            if msg[0] == "call":
                _call(conn, *msg[1:])
                continue
            _, shard, report = msg
            fault = faults.get(shard.index)
            if fault == "kill":
                os.kill(os.getpid(), signal.SIGKILL)
            while fault == "stall":
                time.sleep(0.05)
                if os.getppid() != parent:
                    return
            relay = _Relay(conn, shard.index, report, parent)
            try:
                if fault == "raise":
                    raise RuntimeError(f"{FAULT_ENV} raised this in shard {shard.index}")
                results = run_shard(shard, device, relay)
            except (_ParentGone, KeyboardInterrupt):
                raise
            except UsageError as e:
                _send(conn, ("error", shard.index, str(e)))
                continue
            except Exception as e:
                traceback.print_exc()  # the cause, for whoever debugs it; the parent names worker and shard
                _send(conn, ("error", shard.index, f"{type(e).__name__}: {e}".splitlines()[0]))
                continue
            _send(conn, ("done", shard.index, results, _peak_mb()))
    except (_ParentGone, BrokenPipeError, EOFError):
        return


# ----------------------------------------------------------------------------- this process's side


class _Handle:
    """One worker process, its pipe, and the shard it holds (None while it waits)."""

    def __init__(self, ctx: Any, number: int, device: str) -> None:
        ours, theirs = ctx.Pipe(duplex=True)
        self.number = number
        self.proc = ctx.Process(
            target=_worker, args=(theirs, number, device, os.getpid()), name=f"torchbc-worker-{number}", daemon=True
        )
        _parent_ends.append(ours)
        self.proc.start()
        theirs.close()
        self.conn = ours
        self.shard: Shard | None = None
        self.call: str | None = None  # the function it is running for `PoolExecutor.call`, if any

    def how_it_ended(self) -> str:
        self.proc.join(timeout=1.0)
        code = self.proc.exitcode
        if code is None:
            return "stopped answering"
        if code < 0:
            try:
                name = signal.Signals(-code).name
            except ValueError:
                name = f"signal {-code}"
            oom = " (out of memory? lower --workers or --batch-runs)" if -code == signal.SIGKILL else ""
            return f"was killed by {name}{oom}"
        return f"exited with status {code}"

    def name(self) -> str:
        return f"worker {self.number} (pid {self.proc.pid})"


class PoolExecutor:
    """Shards on `workers` processes of this machine, one torch thread each, handed out as workers come free."""

    def __init__(self, workers: int, device: str = "cpu", note: str = "") -> None:
        import torch

        self.parallel = workers
        self.device = device
        self.local_device = torch.device(device)  # the parent's: where the autoencoder trains after the runs
        self.note = note
        self.method = _start_method()
        ctx = get_context(self.method)
        self.workers: list[_Handle] = []
        self.peak_mb = 0.0
        self.broken = False
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})  # no Ctrl-C inside a half-made worker
        if self.method == "fork":  # the workers' collections skip what they inherit (and leave its pages shared)
            gc.freeze()
        try:
            for i in range(workers):
                self.workers.append(_Handle(ctx, i, device))
        except BaseException:
            self.close()
            raise
        finally:
            if self.method == "fork":
                gc.unfreeze()  # this process collects as before
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)

    @property
    def description(self) -> str:
        peak = f", peak {self.peak_mb:.0f} MB resident each" if self.peak_mb else ""
        note = f"; {self.note}" if self.note else ""
        return (
            f"{len(self.workers)} worker processes of this machine ({self.device}, one thread each, "
            f"{self.method}ed{peak}){note}"
        )

    def _fail(self, w: _Handle, what: str) -> UsageError:
        held = f" while running {w.shard.describe()}" if w.shard is not None else ""
        held = f" while running {w.call}()" if w.call is not None else held
        return UsageError(
            f"{w.name()} {what}{held}; the other workers were stopped and the checkpoint holds every shard "
            "finished before: run again with --resume"
        )

    def _give(self, w: _Handle, shard: Shard, report: bool) -> None:
        w.shard = shard
        try:
            _send(w.conn, ("run", shard, report))
        except OSError:
            raise self._fail(w, w.how_it_ended()) from None

    def map(
        self, shards: Sequence[Shard], progress: "Progress | None" = None
    ) -> Iterator[tuple[Shard, list[tuple[Any, RunResult]]]]:
        """(shard, results) as shards finish; progress(shard, step) as their workers report (module docstring)."""
        if self.broken:
            raise UsageError("the worker processes were stopped after an error; start the command again")
        todo = deque(shards)
        report = progress is not None
        try:
            for w in self.workers:
                if todo and w.call is None:
                    self._give(w, todo.popleft(), report)
            while any(w.shard is not None for w in self.workers):
                busy = [w for w in self.workers if w.shard is not None]
                ready = set(connection.wait([w.conn for w in busy] + [w.proc.sentinel for w in busy]))
                for w in busy:
                    if w.conn not in ready and w.proc.sentinel not in ready:
                        continue
                    while w.shard is not None and w.conn.poll():
                        try:
                            msg = _recv(w.conn)
                        except (EOFError, OSError):  # its end of the pipe closed: it has ended
                            raise self._fail(w, w.how_it_ended()) from None
                        if msg[0] == "step":
                            if progress is not None:
                                progress(w.shard, msg[2])
                            continue
                        if msg[0] == "error":
                            raise self._fail(w, f"failed: {msg[2]}")
                        shard, results, peak = w.shard, msg[2], msg[3]
                        self.peak_mb = max(self.peak_mb, peak)
                        w.shard = None
                        if todo:  # before the caller's checkpoint, so that the worker goes on at once
                            self._give(w, todo.popleft(), report)
                        yield shard, results
                    if w.shard is not None and not w.proc.is_alive():
                        raise self._fail(w, w.how_it_ended())
        except BaseException:  # an error, Ctrl-C, or the caller stopped early: no worker goes on
            self.broken = True
            self._stop(force=True)
            raise

    def call(self, fn: Any, *args: Any) -> Any:
        """fn(*args) (a module-level function, its arguments picklable) on an idle worker while this process
        goes on; `.result()` of what it returns waits for the value (or raises the worker's error). With no
        idle worker it runs here, when its result is asked for (`shards.Later`)."""
        from torchbc.experiment.shards import Later

        w = next((w for w in self.workers if w.shard is None and w.call is None and w.proc.is_alive()), None)
        if self.broken or w is None:
            return Later(fn, args)
        w.call = getattr(fn, "__name__", "a function")
        try:
            _send(w.conn, ("call", fn, args))
        except OSError:
            raise self._fail(w, w.how_it_ended()) from None
        return _Pending(self, w)

    def _stop(self, force: bool) -> None:
        for w in self.workers:
            if w.proc.is_alive() and not force and w.shard is None and w.call is None:
                try:
                    _send(w.conn, ("stop",))
                except OSError:
                    pass
            elif w.proc.is_alive():
                w.proc.terminate()
        deadline = time.monotonic() + STOP_WAIT_S
        for w in self.workers:
            w.proc.join(timeout=max(0.0, deadline - time.monotonic()))
            if w.proc.is_alive():
                w.proc.kill()
                w.proc.join(timeout=STOP_WAIT_S)
            try:
                w.conn.close()
            except OSError:
                pass
            if w.conn in _parent_ends:
                _parent_ends.remove(w.conn)

    def close(self) -> None:
        """Stop every worker (those still busy at once) and wait for them to end."""
        self._stop(force=False)
        self.workers = []


class _Pending:
    """The value of a `PoolExecutor.call` still being computed by worker `w`."""

    def __init__(self, pool: PoolExecutor, w: _Handle) -> None:
        self.pool, self.w = pool, w

    def result(self) -> Any:
        w = self.w
        try:
            connection.wait([w.conn, w.proc.sentinel])
            try:
                msg = _recv(w.conn)
            except (EOFError, OSError):
                raise self.pool._fail(w, w.how_it_ended()) from None
            if msg[0] == "usage":
                raise UsageError(msg[1])
            if msg[0] == "error":
                raise self.pool._fail(w, f"failed: {msg[2]}")
            w.call = None
            return msg[1]
        except BaseException:
            self.pool.broken = True
            self.pool._stop(force=True)
            raise
