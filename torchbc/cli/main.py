"""`torchbc`: the one command line of torchbc. `torchbc COMMAND --help` is each command's own help.

The commands are listed in `COMMANDS` (name -> the module whose `main(argv)` runs it, and
one line of help); a command's module is imported only when that command runs, so
`torchbc --help` and a mistyped command answer at once. `python -m torchbc` is the same
command; `python train.py` / `python evaluate.py` in a clone are `torchbc train` / `torchbc evaluate`.
"""

from __future__ import annotations

import importlib
import sys

COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("torchbc.cli.train", "learn BCs from novelty-search runs on a source domain"),
    "evaluate": ("torchbc.cli.evaluate", "every method on held-out test tasks of target domains (Figure 6)"),
    "paper": ("torchbc.cli.paper", "the paper's whole experiment: train the sources, evaluate the six targets"),
    "claims": ("torchbc.cli.claims", "the paper's claims beside the measured results of an evaluation"),
    "sensitivity": ("torchbc.cli.sensitivity", "the DNN-and-sensor sensitivity study and the settling experiment"),
    "stream": ("torchbc.cli.stream", "a stream of test tasks whose learned BC keeps learning"),
    "diagnose": ("torchbc.cli.diagnose", "is a BC any good? short searches watched generation by generation"),
    "maze": ("torchbc.cli.maze", "export, trace and render maze tasks"),
    "demo": ("torchbc.cli.demo", "a small tour: mazes, the batched simulator, novelty search, a picture"),
    "beyond": ("torchbc.cli.beyond", "the stepping-stone learners head to head with I2S and SPIRIT (docs/beyond.md)"),
    "analyze": ("torchbc.cli.analyze", "analyses of finished results (I2S vs SPIRIT, discordant tasks)"),
}
"""Command name -> (module with `main(argv) -> int`, one line of help)."""

PROG = "torchbc"


def usage() -> str:
    """The text of `torchbc --help`."""
    from torchbc import __version__

    width = max(map(len, COMMANDS))
    rows = [f"  {name:<{width}}  {what}" for name, (_, what) in COMMANDS.items()]
    return "\n".join(
        [
            f"usage: {PROG} COMMAND [ARGS ...]",
            "",
            f"torchbc {__version__}: novelty search with learned behaviour characterizations, in PyTorch.",
            "",
            "commands:",
            *rows,
            "",
            f"'{PROG} COMMAND --help' shows a command's flags and outputs. Bad input prints one 'error: ...' line",
            "and exits with status 2.",
        ]
    )


def run_command(name: str, argv: list[str]) -> int:
    """Run command `name` (a key of COMMANDS) with its arguments `argv`; its exit status."""
    module = importlib.import_module(COMMANDS[name][0])
    return module.main(argv)


def main(argv: "list[str] | None" = None) -> int:
    """`torchbc COMMAND ARGS ...` (argv: the arguments after `torchbc`; default sys.argv[1:]); the exit status.

    Run as a process (argv None) the objects made so far are frozen before the status is
    returned, so the interpreter's last garbage collections skip them (see `common.script_exit`).
    """
    args = sys.argv[1:] if argv is None else list(argv)
    if not args:
        print(f"error: no command given; allowed: {', '.join(COMMANDS)} (see '{PROG} --help')", file=sys.stderr)
        return 2
    if args in (["-h"], ["--help"], ["help"]):
        print(usage())
        return 0
    if args == ["--version"]:
        from torchbc import __version__

        print(f"torchbc {__version__}")
        return 0
    if args[0] == "help":  # `torchbc help COMMAND` = `torchbc COMMAND --help`
        args = [*args[1:2], "--help"]
    name = args[0]
    if name not in COMMANDS:
        shown = name if len(name) <= 40 else name[:40] + "..."
        print(
            f"error: unknown command {shown!r}; allowed: {', '.join(COMMANDS)} (see '{PROG} --help')", file=sys.stderr
        )
        return 2
    try:
        code = run_command(name, args[1:])
    except SystemExit as e:  # --help (exit 0) of a command's parser
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    if argv is None:
        import gc

        sys.stdout.flush()
        sys.stderr.flush()
        gc.freeze()
    return code
