"""Shared helpers for the command-line tests: the repository root, run a CLI in-process or as a script,
check the one-line error contract (exit 2, `error: ...`, no traceback), and the tiny-budget settings the
stream and diagnose tests share."""

from __future__ import annotations

import contextlib
import io
import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_script(name: str, *args: str, cwd: Path, env: "dict | None" = None) -> subprocess.CompletedProcess:
    """`python <repo>/<name> args...` in a fresh interpreter, as a user runs it."""
    return subprocess.run(
        [sys.executable, str(ROOT / name), *args], cwd=cwd, capture_output=True, text=True, timeout=600, env=env
    )


def run_torchbc(*args: str, cwd: Path, env: "dict | None" = None, timeout: int = 600) -> subprocess.CompletedProcess:
    """`python -m torchbc args...` (the `torchbc` command) in a fresh interpreter, importing this checkout's
    package whatever is installed."""
    env = dict(os.environ if env is None else env)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    return subprocess.run(
        [sys.executable, "-m", "torchbc", *args], cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env
    )


def run_here(main: Callable[[list[str]], int], *args: str, cwd: Path, capsys) -> subprocess.CompletedProcess:
    """The script's entry point in this process (much faster than a new interpreter per case)."""
    old = os.getcwd()
    os.chdir(cwd)
    try:
        code = main(list(args))
    finally:
        os.chdir(old)
    out, err = capsys.readouterr()
    return subprocess.CompletedProcess(args, code, out, err)


def one_line_error(r: subprocess.CompletedProcess, *needles: str) -> None:
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in r.stderr, r.stderr
    for n in needles:
        assert n in lines[0], (n, lines[0])


def run_with_kills(fresh: list[str], resume: list[str], delays, cwd: Path, started: Path) -> int:
    """Run a command, SIGKILL it after each delay in turn and restart it (with `resume` once
    `started` exists) until one attempt finishes; then one last uninterrupted resume if none did.
    Returns how many kills happened."""
    import signal

    kills = 0
    for delay in delays:
        cmd = [sys.executable, *(resume if started.exists() else fresh)]
        proc = subprocess.Popen(cmd, cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
        try:
            proc.wait(timeout=delay)
        except subprocess.TimeoutExpired:
            proc.send_signal(signal.SIGKILL)
            proc.wait()
            kills += 1
            continue
        assert proc.returncode == 0, proc.stderr.read()
        return kills
    r = subprocess.run([sys.executable, *resume], cwd=cwd, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    return kills


def signal_when(
    args: list[str], cwd: Path, ready: Callable[[], bool], sig: int, env: "dict | None" = None
) -> subprocess.Popen:
    """Start `python args...` and send `sig` as soon as `ready()` holds (or the run ends); the caller waits."""
    import time

    proc = subprocess.Popen(
        [sys.executable, *args], cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env
    )
    deadline = time.time() + 300
    while not ready() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.005)
    proc.send_signal(sig)
    return proc


def signal_at_checkpoint(
    args: list[str], cwd: Path, checkpoint: Path, sig: int, env: "dict | None" = None
) -> subprocess.Popen:
    """Start `python args...`, send `sig` as soon as `checkpoint` appears (or the run ends); the caller waits."""
    return signal_when(args, cwd, checkpoint.exists, sig, env)


def run_on_terminal(name: str, *args: str, cwd: Path, env: "dict | None" = None) -> subprocess.CompletedProcess:
    """`python <repo>/<name> args...` with its stderr on a pseudo-terminal (200 columns), as in a shell:
    progress bars are drawn there. Returns stdout and everything written to the terminal (as stderr)."""
    import fcntl
    import pty
    import struct
    import termios
    import threading

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 50, 200, 0, 0))
    proc = subprocess.Popen(
        [sys.executable, str(ROOT / name), *args], cwd=cwd, stdout=subprocess.PIPE, stderr=slave, env=env
    )
    os.close(slave)
    chunks: list[bytes] = []

    def pump() -> None:  # keep reading, so the child never blocks on a full terminal
        while True:
            try:
                data = os.read(master, 65536)
            except OSError:  # EIO: every writer has closed the terminal
                return
            if not data:
                return
            chunks.append(data)

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    try:
        out, _ = proc.communicate(timeout=600)
    finally:
        reader.join(timeout=10)
        os.close(master)
    text = b"".join(chunks).decode("utf-8", "replace")
    return subprocess.CompletedProcess(args, proc.returncode, out.decode("utf-8", "replace"), text)


def bar_states(terminal: str) -> list[str]:
    """Every rendering of a progress bar (the text between carriage returns and newlines)."""
    import re

    return [s.strip() for s in re.split(r"[\r\n]+", terminal) if "%|" in s]


# Small searches that still solve some Simple Open tasks: the pre-0.2 DNN (design §4.5),
# 1,000 evaluations, 100-step episodes.
SEARCH = """
[search]
max_evals = 1000
max_steps = 100

[dnn]
init_weight = 1.0
mutation_order = "structure_first"
"""
# λ = 1: at λ = 8 the few behaviours of a tiny training give BCs that solve next to nothing
LEARN = """
[learners.i2s]
lam = 1.0

[learners.xs]
lam = 1.0

[learners.autoencoder]
epochs = 3
hidden = [4]
code_size = 2
partial_epochs = 1
"""


def cli(main, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    """A command line's main() in this process, its output captured and its folder lock released after."""
    from torchbc.cli.common import _held

    held = len(_held)
    out, err = io.StringIO(), io.StringIO()
    old = os.getcwd()
    os.chdir(cwd)
    try:
        with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
            code = main(list(args))
    finally:
        os.chdir(old)
        while len(_held) > held:
            _held.popitem()[1].close()
    return subprocess.CompletedProcess(args, code, out.getvalue(), err.getvalue())


def stream(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    from torchbc.cli.stream import main

    return cli(main, *args, cwd=cwd)
