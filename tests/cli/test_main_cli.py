"""The one command, `torchbc` (torchbc.cli.main; `python -m torchbc` is the same): its help lists every
subcommand, each subcommand has its own help, a bad subcommand is one line, and the old module entry
points are gone."""

from __future__ import annotations

import importlib.util
import re
import tomllib
from pathlib import Path

import pytest
from cli_helpers import ROOT, one_line_error, run_here, run_torchbc

from torchbc.cli.main import COMMANDS, main

EXPECTED = (
    "train",
    "evaluate",
    "paper",
    "claims",
    "sensitivity",
    "stream",
    "diagnose",
    "maze",
    "demo",
    "beyond",
    "analyze",
)


def test_the_console_script_is_the_dispatcher() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert project["scripts"] == {"torchbc": "torchbc.cli.main:main"}
    assert tuple(COMMANDS) == EXPECTED


def test_help_lists_every_command_with_one_line(tmp_path: Path, capsys) -> None:
    r = run_here(main, "--help", cwd=tmp_path, capsys=capsys)
    assert r.returncode == 0 and r.stderr == ""
    listed = [ln.split()[0] for ln in r.stdout.splitlines() if re.match(r"^  [a-z]", ln)]
    assert listed == list(EXPECTED)
    for name in EXPECTED:
        line = next(ln for ln in r.stdout.splitlines() if ln.startswith(f"  {name} "))
        assert line.split(name, 1)[1].strip() == COMMANDS[name][1]


@pytest.mark.parametrize("name", EXPECTED)
def test_every_command_has_its_own_help(tmp_path: Path, capsys, name: str) -> None:
    r = run_here(main, name, "--help", cwd=tmp_path, capsys=capsys)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"usage: torchbc {name}"), r.stdout[:200]
    assert "python -m torchbc." not in r.stdout  # the old entry points are not advertised


@pytest.mark.parametrize(
    "argv,needles",
    [
        (["trian"], ["unknown command 'trian'", "allowed: " + ", ".join(EXPECTED)]),
        ([], ["no command given", "allowed: train, evaluate"]),
        (["--seed", "3"], ["unknown command '--seed'"]),
        (["x" * 500], ["unknown command 'xxxx", "..."]),
    ],
)
def test_a_bad_command_is_one_line(tmp_path: Path, capsys, argv, needles) -> None:
    r = run_here(main, *argv, cwd=tmp_path, capsys=capsys)
    one_line_error(r, *needles)
    assert r.stdout == "" and len(r.stderr) < 300


def test_a_subcommand_error_is_the_subcommand_s(tmp_path: Path, capsys) -> None:
    r = run_here(main, "evaluate", "--target", "moon", "--out", "o", cwd=tmp_path, capsys=capsys)
    one_line_error(r, "unknown target domain 'moon'")
    r = run_here(main, "maze", "render", "--domain", "simple", "--out", "m.png", cwd=tmp_path, capsys=capsys)
    one_line_error(r, "--task", "torchbc maze render --help")
    assert not list(tmp_path.iterdir())


def test_python_m_torchbc_is_the_same_command(tmp_path: Path) -> None:
    r = run_torchbc("--help", cwd=tmp_path, timeout=120)
    assert r.returncode == 0 and r.stderr == ""
    assert all(f"  {name} " in r.stdout for name in EXPECTED)
    r = run_torchbc("maze", "export", "--domain", "simple", "--tasks", "1", "--out", "t.jsonl", cwd=tmp_path)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert '"seed":1000000' in (tmp_path / "t.jsonl").read_text()  # test task 0 of the default split
    r = run_torchbc("mazes", cwd=tmp_path, timeout=120)
    assert r.returncode == 2 and r.stderr.startswith("error: unknown command 'mazes'") and r.stdout == ""


def test_the_old_entry_points_are_gone() -> None:
    for module in ("torchbc.stream", "torchbc.diagnose", "torchbc.maze.__main__"):
        assert importlib.util.find_spec(module) is None, module
    for f in sorted((ROOT / "torchbc" / "cli").glob("*.py")):
        assert '__name__ == "__main__"' not in f.read_text(), f  # commands run through torchbc.cli.main
    # (the one module run with -m: the README generator, a maintainer's tool rather than a command)
    launched = re.compile(
        r"python -m torchbc\.(?!analysis\.readme)|-m\", \"torchbc\.|torchbc\.cli\.\w+ (run|report|settle|--)"
    )
    places = [ROOT / "train.py", ROOT / "evaluate.py", *ROOT.glob("configs/*"), *ROOT.glob("examples/*.py")]
    places += [*ROOT.glob("benchmarks/*"), *ROOT.glob("tests/**/*.py"), *(ROOT / "torchbc" / "cli").glob("*.py")]
    found = [f"{p.name}: {m.group(0)}" for p in places if p.is_file() for m in launched.finditer(p.read_text())]
    assert [x for x in found if not x.startswith("test_main_cli.py")] == []


def test_help_numbers_are_read_from_the_code_not_written_in(tmp_path: Path, capsys) -> None:
    """Numbers that go stale (measured success rates, counts of runs) are not written into help texts and
    config comments; defaults are read from the settings they describe."""
    from torchbc.cli.paper import PAPER_DATA_SIZES
    from torchbc.experiment.settings import TrainConfig

    r = run_here(main, "train", "--help", cwd=tmp_path, capsys=capsys)
    assert f"(default {TrainConfig().runs};" in " ".join(r.stdout.split()) and "10,400" not in r.stdout
    r = run_here(main, "paper", "run", "--help", cwd=tmp_path, capsys=capsys)
    assert f"{PAPER_DATA_SIZES['complex']:,} (complex)" in " ".join(r.stdout.split())
    for f in sorted(ROOT.glob("configs/*")):
        text = f.read_text()
        assert not re.search(r"~ ?\d+ ?%|≈ ?[\d,]+ successes", text), f.name  # e.g. '~93 %' of tasks solved
