"""What every command line shares: one-line errors (`run_main`), flags declared from the
settings dataclasses, output-folder checks and locks, device selection, and the
version facts summaries record."""

from __future__ import annotations

import argparse
import os
import platform
import sys
from collections.abc import Callable
from typing import Any

import numpy as np
import torch

from torchbc.errors import UsageError
from torchbc.sensors import GOAL_FRAMES


class Parser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are `UsageError`s (one line, exit status 2)."""

    def error(self, message: str):  # type: ignore[override]
        raise UsageError(f"{message} (see '{self.prog} --help')")


def run_main(body: Callable[[], int], interrupted: str = "interrupted; run again with --resume to continue") -> int:
    """Run a CLI body: a UsageError (or Ctrl-C) becomes one line on stderr and exit status 2 / 130.

    The one error wrapper of every torchbc command line.
    """
    try:
        return body()
    except UsageError as e:
        print("error: " + " ".join(str(e).split()), file=sys.stderr)  # exactly one line
        return 2
    except KeyboardInterrupt:
        print(interrupted, file=sys.stderr)
        return 130


def script_exit(code: int) -> None:
    """End a command-line process with `code`, once its files are written and closed.

    The interpreter's last garbage collections walk every object torch, numba and
    matplotlib made (0.4-0.6 s here, at the end of every command); frozen
    (`gc.freeze`), those objects are left to the operating system, which frees the
    memory anyway. Only for a process that ends now: in-process callers of main()
    (tests, notebooks) never get here.
    """
    import gc

    sys.stdout.flush()
    sys.stderr.flush()
    gc.freeze()
    sys.exit(code)


def _setting_type(cls: type, key: str) -> Any:
    """The annotation of dotted settings key `key` of dataclass `cls` (KeyError if there is none)."""
    import dataclasses
    from typing import get_type_hints

    tp: Any = cls
    for part in key.split("."):
        if not (isinstance(tp, type) and dataclasses.is_dataclass(tp)):
            raise KeyError(key)
        hints = get_type_hints(tp)
        if part not in hints:
            raise KeyError(key)
        tp = hints[part]
    return tp


def add_setting(p: argparse.ArgumentParser, flag: str, cls: type, key: str, help: str, **kw: Any) -> None:
    """A flag that overrides settings key `key` of `cls` (checked to exist; its type comes from the field).

    List settings take several values (`--learners i2s xs`) or one comma-separated value.
    """
    from typing import get_origin

    tp = _setting_type(cls, key)
    if get_origin(tp) in (tuple, list):
        kw.setdefault("nargs", "+")
    elif tp in (int, float):
        kw.setdefault("type", tp)
    p.add_argument(flag, dest=key, default=None, help=help, **kw)
    p.set_defaults(_settings=(*(p.get_default("_settings") or ()), key))


def setting_overrides(args: argparse.Namespace) -> dict[str, Any]:
    """{dotted key: value} of every `add_setting` flag given (list values split at commas too)."""
    out = {}
    for key in getattr(args, "_settings", ()):
        v = getattr(args, key)
        if isinstance(v, list):
            v = [x.strip() for item in v for x in item.split(",") if x.strip()]
            if not v:
                raise UsageError(f"--{key.split('.')[-1].replace('_', '-')} is empty; give at least one value")
        out[key] = v
    return out


def parse_device(name: str) -> torch.device:
    """The torch device a --device value names (cpu or cuda[:N]), not yet checked to exist here."""
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError):
        raise UsageError(f"--device {name!r} is not a device; allowed: cpu, cuda, cuda:N") from None
    if dev.type not in ("cpu", "cuda"):
        raise UsageError(f"--device {name!r} is not supported; allowed: cpu, cuda, cuda:N")
    return dev


def pick_device(name: str) -> torch.device:
    """A torch device the user named, checked to exist here."""
    dev = parse_device(name)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise UsageError(f"--device {name!r}: CUDA is not available on this machine; allowed: cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise UsageError(f"--device {name!r}: this machine has {torch.cuda.device_count()} CUDA devices")
    return dev


def prepare_out(path: str, resume: bool, marker: str) -> None:
    """Make sure `path` can take a new run (absent or empty) or, with resume, holds one (has `marker`)."""
    if not path:
        raise UsageError("--out is empty; allowed: a folder path")
    if os.path.exists(path) and not os.path.isdir(path):
        raise UsageError(f"--out {path!r} is a file; allowed: a folder (created if missing)")
    if resume:
        if not os.path.isfile(os.path.join(path, marker)):
            raise UsageError(f"--resume: {path!r} holds no run to resume (no {marker}); drop --resume to start one")
    elif os.path.isdir(path) and set(os.listdir(path)) - {LOCK}:
        raise UsageError(f"--out {path!r} is not empty; use --resume to continue the run in it, or another folder")
    try:
        os.makedirs(path, exist_ok=True)
    except OSError as e:
        raise UsageError(f"cannot create --out {path!r}: {e.strerror}") from None
    probe = os.path.join(path, ".write-test")
    try:
        with open(probe, "w") as f:
            f.write("")
        os.unlink(probe)
    except OSError as e:
        raise UsageError(f"cannot write in --out {path!r}: {e.strerror}") from None
    _lock(path)
    if resume:
        _remove_stale_temporaries(path)


def _remove_stale_temporaries(path: str) -> None:
    """Temporary files of atomic writes that a killed run left behind (never trusted; just clutter)."""
    for folder, _, files in os.walk(path):
        for name in files:
            if name.startswith(".") and name.endswith(".tmp"):
                try:
                    os.unlink(os.path.join(folder, name))
                except OSError:
                    pass


LOCK = ".lock"
_held: dict = {}  # folder -> its open lock file: released when the process ends, however it ends


def _lock(path: str) -> None:
    """Take an exclusive lock on the folder, so two runs never write into one --out at once
    (a folder this process has locked before stays locked by it: a later step may reuse it)."""
    import fcntl

    key = os.path.realpath(path)
    if key in _held:
        return
    f = open(os.path.join(path, LOCK), "a+")
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.close()
        raise UsageError(
            f"--out {path!r} is in use by another torchbc run; wait for it or use another folder"
        ) from None
    _held[key] = f


def release_inherited_locks() -> None:
    """In a worker forked from a command: close its copies of the command's folder locks, so that the
    locks end with the command (the command's own copies keep them held while it runs)."""
    for f in _held.values():
        try:
            f.close()
        except OSError:
            pass
    _held.clear()


def versions() -> dict:
    """The versions a result was made with (summary.json's "versions"). scikit-learn's is read from its
    installed metadata: importing it only for its version would cost a run that never fits a learner ≈ 1 s."""
    from importlib.metadata import version

    from torchbc import __version__

    return {
        "torchbc": __version__,
        "python": platform.python_version(),
        "torch": torch.__version__,
        "numpy": np.__version__,
        "scikit-learn": version("scikit-learn"),
        "platform": platform.platform(),
    }


def saved_settings(path: str) -> dict:
    """The settings table a run folder was made with: its config.toml, read as the version that wrote it.

    A config without [dnn] was written by torchbc 0.1, before the paper's DNN defaults:
    it means the DNN of then (`LEGACY_DNN`), not today's defaults; a [dnn] without a key
    added later (`ADDED_KEYS`: `hidden_bias`, new in 0.3) means that key's value of then.
    So a resume or an extension of an old folder never mixes two DNNs in one result.
    """
    from torchbc.core.controllers import ADDED_KEYS, LEGACY_DNN
    from torchbc.experiment.config import load_toml

    data = load_toml(path)
    if "dnn" not in data:
        data["dnn"] = dict(LEGACY_DNN)
    elif isinstance(data["dnn"], dict):
        data["dnn"] = {**ADDED_KEYS, **data["dnn"]}
    return data


def resolve_settings(cls: type, args: Any, overrides: dict, not_results: tuple[str, ...], saved_name: str) -> Any:
    """Settings: defaults <- --config <- flags; with --resume the folder's saved settings are the base,
    and only the `not_results` keys may change."""
    from torchbc.experiment.checkpoint import result_settings
    from torchbc.experiment.config import from_dict, load_config

    saved = os.path.join(args.out, saved_name)
    if args.resume and os.path.isfile(saved):
        data = saved_settings(saved)
        old = from_dict(cls, data)
        cfg = load_config(cls, args.config, overrides) if args.config else load_config(cls, None, overrides, data)
        a, b = result_settings(old, not_results), result_settings(cfg, not_results)
        diff = [f"{k} (was {a.get(k)!r}, now {b.get(k)!r})" for k in sorted(set(a) | set(b)) if a.get(k) != b.get(k)]
        if diff:
            raise UsageError(f"--resume: {args.out!r} was made with other settings: {'; '.join(diff[:3])}")
        return cfg
    return load_config(cls, args.config, overrides)


def run_with_executor(
    settings: Any, device: str, need: Any, body: Callable[[Any], int], workers: "int | None" = None
) -> int:
    """`body(executor)` with the executor that `settings` (RaySettings), `device` and `workers` (--workers)
    name, closed afterwards (its worker processes stopped, also after an error or Ctrl-C).

    The executor is made before anything is written, so a bad device, an unusable
    cluster or a memory estimate that cannot fit stops the command with nothing done.
    """
    from torchbc.experiment.shards import make_executor

    if workers is not None and (isinstance(workers, bool) or not 1 <= workers <= 4096):
        raise UsageError(f"--workers {workers} is out of range; allowed: 1 to 4096")
    executor = make_executor(settings, device, need, workers)
    try:
        return body(executor)
    finally:
        executor.close()


def add_run_flags(p: argparse.ArgumentParser, cls: type, out: str, what: str, ray: bool = True) -> None:
    """The flags every run command has: --out, --config, --device, --resume, --ray, --workers, --threads, --quiet.

    out: how the command picks --out when none is given (for --help; the command fills it in:
    `args.out` is None then); what: what --resume continues ("training", "evaluation");
    ray: whether the command runs shards (--ray, --workers).
    """
    p.add_argument("--out", default=None, help=f"output folder; must be new or empty unless --resume (default {out})")
    p.add_argument("--config", help="a TOML settings file (e.g. configs/paper.toml); flags override it")
    p.add_argument(
        "--device", default="cpu", help="torch device for the search (and the autoencoder): cpu, cuda, cuda:N"
    )
    p.add_argument(
        "--resume", action="store_true", help=f"continue the interrupted {what} in --out with its saved settings"
    )
    if ray:
        add_ray_flag(p, cls)
        p.add_argument(
            "--workers",
            type=int,
            metavar="N",
            help="worker processes that search the shards, one thread each (default: every core this process may "
            "run on, e.g. 1 under taskset -c 0; fewer if the memory estimate fits fewer). 1 searches in this "
            "process. The results are the same for any N; for several commands side by side on one machine give "
            "each its share of the cores",
        )
    add_setting(
        p,
        "--goal-frame",
        cls,
        "goal_frame",
        choices=GOAL_FRAMES,
        help="goal sensors centred on the heading (egocentric: front/right/back/left, the default) or on "
        "north (compass: N/E/S/W); the mazes are the same. Learned BCs must come from the same frame",
    )
    add_setting(
        p,
        "--init-weight",
        cls,
        "dnn.init_weight",
        metavar="W",
        help="initial and new-connection weights are uniform in [-W, W] (default 1, as in the first author's own "
        "DNN code; 5, the appendix's weight limit read as nn2's range, was torchbc 0.2's default; design 4.5)",
    )
    add_setting(
        p,
        "--mutation-order",
        cls,
        "dnn.mutation_order",
        choices=("weights_first", "structure_first"),
        help="perturb the weights before changing the structure (weights_first: nn2's order, the default) or "
        "after (structure_first: torchbc's order before 0.2)",
    )
    add_setting(
        p,
        "--hidden-bias",
        cls,
        "dnn.hidden_bias",
        action=argparse.BooleanOptionalAction,
        help="give every neuron an add-node mutation makes a connection from the bias input (the default, as both "
        "lineages of the paper's DNN do); --no-hidden-bias: torchbc 0.2's DNN, where a hidden neuron got a bias only "
        "if an add-connection picked it. The 0.2 DNN: --init-weight 5 --mutation-order weights_first --no-hidden-bias",
    )
    add_threads_flag(p, workers=ray)
    p.add_argument(
        "--quiet", action="store_true", help="no progress bars or progress lines (bars are drawn only on a terminal)"
    )


def add_threads_flag(p: argparse.ArgumentParser, workers: bool = False) -> None:
    """--threads: torch's threads in the command's own process. workers: the command searches on worker
    processes (one thread each), so its own process fits learners and, with --workers 1, searches; then the
    default is one thread, whose sums give the same bits on any machine."""
    if workers:
        p.add_argument(
            "--threads",
            type=int,
            default=1,
            help="CPU threads for torch in this process: the learners' fit and, with --workers 1, the search "
            "(default 1; each worker process searches with one). The results do not depend on it for the "
            "search; a second thread speeds a search far less than a second worker (docs/benchmarks.md)",
        )
        return
    p.add_argument(
        "--threads",
        type=int,
        help="CPU threads for torch (default: torch's choice, all cores). With several jobs on one machine "
        "use 1 per job: oversubscribed threads make searches several times slower",
    )


def add_ray_flag(p: argparse.ArgumentParser, cls: type) -> None:
    add_setting(
        p,
        "--ray",
        cls,
        "ray.address",
        metavar="auto|local|ADDRESS|none",
        help="run the batches as shards on Ray: auto (the "
        "cluster started on this machine with 'ray start --head'), local (a private Ray instance), a head "
        "node's HOST:PORT or ray://HOST:PORT, or none (in this process; the default). Needs pip install "
        "'torchbc[ray]'. Results equal a run without Ray; a --resume keeps the saved choice unless given",
    )


def apply_threads(n: "int | None") -> None:
    if n is None:
        return
    if isinstance(n, bool) or n < 1 or n > 4096:
        raise UsageError(f"--threads {n} is out of range; allowed: 1 to 4096")
    torch.set_num_threads(n)


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, in MB (Linux: ru_maxrss is in KiB)."""
    import resource

    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return round(kb / (1024 * 1024 if sys.platform == "darwin" else 1024), 1)
