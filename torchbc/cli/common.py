"""What every command line shares: one-line errors (`run_main`), flags declared from the
settings dataclasses, output-folder checks and locks, device selection, and the
version facts summaries record."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from typing import Any

import torch

from torchbc.errors import UsageError
from torchbc.experiment.devices import parse_device, pick_device  # noqa: F401  (the commands' device helpers)
from torchbc.experiment.runfolder import (  # noqa: F401  (the run-folder helpers every command uses)
    LOCK,
    _held,
    finish,
    peak_rss_mb,
    prepare_out,
    release_inherited_locks,
    resolve_settings,
    saved_settings,
    versions,
)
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


def add_setting(
    p: argparse.ArgumentParser, flag: str, cls: type, key: str, help: "str | None" = None, **kw: Any
) -> None:
    """A flag that overrides settings key `key` of `cls` (checked to exist; its type comes from the field).

    List settings take several values (`--learners i2s xs`) or one comma-separated value. Without `help`,
    the flag's help is the one the setting's field declares, with its default (`torchbc.setting`).
    """
    from typing import get_origin

    from torchbc.setting import flag_help

    tp = _setting_type(cls, key)
    if help is None:
        help = flag_help(cls, key)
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


def run_with_executor(
    settings: Any, device: str, need: Any, body: Callable[[Any], int], workers: "int | None" = None
) -> int:
    """`body(executor)` with the executor that `settings` (RaySettings), `device` and `workers` (--workers)
    name, closed afterwards (its worker processes stopped, also after an error or Ctrl-C).

    The executor is made before anything is written, so a bad device, an unusable
    cluster or a memory estimate that cannot fit stops the command with nothing done.
    """
    from torchbc.experiment.executors import make_executor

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
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="delete what --out holds and start again (only a torchbc run folder: one with config.toml or "
        "summary.json)",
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
