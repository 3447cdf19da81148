"""End-to-end tests of `torchbc maze` (export, trace, render), run through subprocess and in-process.

The tasks are chosen in the train split (`--split train --task K` is maze seed K), the mazes these tests
were written for."""

from __future__ import annotations

import json
import os
import subprocess

import pytest
from cli_helpers import run_here, run_torchbc

from torchbc.cli.maze import main as maze_main
from torchbc.maze import get_domain
from torchbc.sensors import HEADING_VECTORS, HEADINGS

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
EXPORT_KEYS = {"domain", "seed", "walls", "trees", "extent", "start", "heading", "goal", "complexity"}


def cli(*args: str, cwd) -> subprocess.CompletedProcess:
    return run_torchbc("maze", *args, cwd=cwd, timeout=120)


def ok(*args: str, cwd, capsys=None) -> subprocess.CompletedProcess:
    """A successful command: in a fresh interpreter, or with `capsys` through the same entry point in this
    process (~3 s less a call; the determinism tests keep fresh interpreters)."""
    r = cli(*args, cwd=cwd) if capsys is None else run_here(maze_main, *args, cwd=cwd, capsys=capsys)
    assert r.returncode == 0, r.stderr
    assert r.stderr == ""
    return r


# --------------------------------------------------------------------------- export


@pytest.mark.parametrize("domain,seeds", [("complex", (0, 4)), ("simple_open_forest", (7, 9))])
def test_export_round_trip(tmp_path, domain, seeds, capsys):
    ok(
        "export",
        "--domain",
        domain,
        "--split",
        "train",
        "--first-task",
        str(seeds[0]),
        "--tasks",
        str(seeds[1] - seeds[0]),
        "--out",
        "tasks.jsonl",
        cwd=tmp_path,
        capsys=capsys,
    )
    lines = (tmp_path / "tasks.jsonl").read_text().splitlines()
    assert len(lines) == seeds[1] - seeds[0]
    d = get_domain(domain)
    for seed, line in zip(range(*seeds), lines):
        obj = json.loads(line)
        assert set(obj) == EXPORT_KEYS
        m = d.task(seed)
        assert obj["domain"] == domain and obj["seed"] == seed
        assert obj["walls"] == m.wall_cells()
        assert obj["goal"] == list(m.goal)
        assert obj["complexity"] == m.complexity
        assert obj == m.to_json()
        assert obj["complexity"] >= d.min_complexity
        assert (len(obj["trees"]) > 0) == (d.forest and d.open)


def test_export_is_deterministic(tmp_path):
    args = ("export", "--domain", "complex_open", "--split", "train", "--first-task", "3", "--tasks", "3")
    ok(*args, "--out", "a.jsonl", cwd=tmp_path)
    ok(*args, "--out", "b.jsonl", cwd=tmp_path)
    a, b = (tmp_path / "a.jsonl").read_bytes(), (tmp_path / "b.jsonl").read_bytes()
    assert a == b and len(a) > 0
    assert sorted(os.listdir(tmp_path)) == ["a.jsonl", "b.jsonl"]  # no temporary files left


# --------------------------------------------------------------------------- trace


def replay_check(trace: dict, max_steps: int) -> None:
    """Check a trace against the maze alone: poses follow the movement rules of design §2."""
    maze = trace["maze"]
    blocked = {tuple(c) for c in maze["walls"]} | {tuple(c) for c in maze["trees"]}
    goal = tuple(maze["goal"])
    x, y = maze["start"]
    h = HEADINGS.index(maze["heading"])
    steps = trace["steps"]
    assert 1 <= len(steps) <= max_steps
    for t, st in enumerate(steps):
        assert (st["x"], st["y"], st["heading"]) == (x, y, HEADINGS[h]), f"step {t}"
        assert (x, y) != goal  # the episode ends on arrival
        dx, dy = HEADING_VECTORS[h]
        ahead_blocked = (x + dx, y + dy) in blocked
        assert bool((st["state"] >> 2) & 1 or (st["state"] >> 12) & 1) == ahead_blocked, f"step {t}"
        assert st["action"] in (0, 1, 2)
        if st["action"] == 0:
            h = (h - 1) % 4
        elif st["action"] == 1:
            h = (h + 1) % 4
        elif not ahead_blocked:
            x, y = x + dx, y + dy
    assert trace["final"] == [x, y]
    assert trace["success"] == ((x, y) == goal)
    if not trace["success"]:
        assert len(steps) == max_steps


@pytest.mark.parametrize("domain,seed,max_steps", [("simple", 3, 200), ("simple_open_forest", 5, 150)])
def test_trace_follows_the_rules(tmp_path, domain, seed, max_steps, capsys):
    args = ("trace", "--domain", domain, "--split", "train", "--task", str(seed), "--policy", "random")
    args += ("--policy-seed", "11")
    ok(*args, "--max-steps", str(max_steps), "--out", "t.json", cwd=tmp_path, capsys=capsys)
    trace = json.loads((tmp_path / "t.json").read_text())
    assert {"maze", "steps", "final", "success"} <= set(trace)
    assert trace["maze"] == get_domain(domain).task(seed, max_steps=max_steps).to_json()
    assert all(set(st) == {"x", "y", "heading", "state", "action"} for st in trace["steps"])
    replay_check(trace, max_steps)
    # A random walk uses all three actions.
    assert {st["action"] for st in trace["steps"]} == {0, 1, 2}


def test_trace_success_and_determinism(tmp_path):
    """A long random walk that reaches the goal (simple seed 3, policy seed 0: step 721 of 3000).

    The same policy seed gives the same bytes; another policy seed another walk.
    """
    args = ("trace", "--domain", "simple", "--split", "train", "--task", "3", "--max-steps", "3000")
    ok(*args, "--policy-seed", "0", "--out", "a.json", cwd=tmp_path)
    ok(*args, "--policy-seed", "0", "--out", "b.json", cwd=tmp_path)
    ok(*args, "--policy-seed", "1", "--out", "c.json", cwd=tmp_path)
    assert (tmp_path / "a.json").read_bytes() == (tmp_path / "b.json").read_bytes()
    assert (tmp_path / "a.json").read_bytes() != (tmp_path / "c.json").read_bytes()
    trace = json.loads((tmp_path / "a.json").read_text())
    replay_check(trace, 3000)
    assert trace["success"] and len(trace["steps"]) < 3000
    assert trace["final"] == trace["maze"]["goal"]


# --------------------------------------------------------------------------- render


@pytest.mark.parametrize("domain", ["simple", "complex_open", "simple_open_forest"])
def test_render_png(tmp_path, domain, capsys):
    ok("trace", "--domain", domain, "--task", "1", "--policy-seed", "3", "--out", "t.json", cwd=tmp_path, capsys=capsys)
    ok("render", "--domain", domain, "--task", "1", "--trace", "t.json", "--out", "m.png", cwd=tmp_path, capsys=capsys)
    data = (tmp_path / "m.png").read_bytes()
    assert data[:8] == PNG_MAGIC and len(data) > 5000


def test_render_without_trace(tmp_path):
    ok("render", "--domain", "complex", "--task", "2", "--out", "m.png", cwd=tmp_path)
    assert (tmp_path / "m.png").read_bytes()[:8] == PNG_MAGIC


# --------------------------------------------------------------------------- bad input


@pytest.fixture(scope="module")
def trace_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("trace")
    ok("trace", "--domain", "simple", "--split", "train", "--task", "4", "--out", "t.json", cwd=d)
    (d / "bad.json").write_text("{not json")
    (d / "notrace.json").write_text('{"maze": {"domain": "simple", "seed": 4}}')
    (d / "binary.json").write_bytes(bytes(range(256)))
    return d


T4 = ["--split", "train", "--task", "4"]  # the task of trace_file's trace
BAD = {
    "unknown domain": (["export", "--domain", "mazy", "--tasks", "2"], "mazy"),
    "zero tasks": (["export", "--domain", "simple", "--tasks", "0"], "count 0"),
    "past the split": (["export", "--domain", "simple", "--first-task", "999999", "--tasks", "2"], "go past"),
    "negative first task": (["export", "--domain", "simple", "--first-task", "-3", "--tasks", "5"], "-3"),
    "negative first task =": (["export", "--domain", "simple", "--first-task=-1", "--tasks", "5"], "-1"),
    "non-integer tasks": (["export", "--domain", "simple", "--tasks", "x"], "'x'"),
    "unknown split": (["export", "--domain", "simple", "--split", "val", "--tasks", "1"], "val"),
    "old seed range": (["export", "--domain", "simple", "--tasks", "1", "--seeds", "0:2"], "--seeds"),
    "zero max steps": (["export", "--domain", "simple", "--tasks", "1", "--max-steps", "0"], "max-steps"),
    "negative task": (["trace", "--domain", "simple", "--task", "-3"], "-3"),
    "non-integer task": (["trace", "--domain", "simple", "--task", "1.5"], "1.5"),
    "old maze seed": (["trace", "--domain", "simple", "--task", "1", "--seed", "1"], "--seed"),
    "negative policy seed": (["trace", "--domain", "simple", "--task", "1", "--policy-seed", "-2"], "-2"),
    "unknown policy": (["trace", "--domain", "simple", "--task", "1", "--policy", "greedy"], "greedy"),
    "trace domain unknown": (["trace", "--domain", "bogus", "--task", "1"], "bogus"),
    "render negative task": (["render", "--domain", "simple", "--task", "-1"], "-1"),
    "render missing trace": (["render", "--domain", "simple", *T4, "--trace", "{d}/nope.json"], "nope.json"),
    "render invalid json": (["render", "--domain", "simple", *T4, "--trace", "{d}/bad.json"], "bad.json"),
    "render not a trace": (["render", "--domain", "simple", *T4, "--trace", "{d}/notrace.json"], "notrace.json"),
    "render binary trace": (["render", "--domain", "simple", *T4, "--trace", "{d}/binary.json"], "binary.json"),
    "render trace is a folder": (["render", "--domain", "simple", *T4, "--trace", "{d}"], "cannot be read"),
    "render wrong task": (
        ["render", "--domain", "simple", "--split", "train", "--task", "5", "--trace", "{d}/t.json"],
        "seed 4",
    ),
    "render other split": (["render", "--domain", "simple", "--task", "4", "--trace", "{d}/t.json"], "seed 4"),
    "render wrong domain": (["render", "--domain", "complex", *T4, "--trace", "{d}/t.json"], "complex"),
    "render unknown format": (["render", "--domain", "simple", *T4, "--out", "m.gif"], ".gif"),
    "missing folder": (["export", "--domain", "simple", "--tasks", "2", "--out", "no/such/dir/x.jsonl"], "no/such/dir"),
    "out is a folder": (["export", "--domain", "simple", "--tasks", "2", "--out", "."], "folder"),
    "missing subcommand": ([], "COMMAND"),
    "unknown subcommand": (["explode"], "explode"),
    "missing required flag": (["export", "--domain", "simple"], "--tasks"),
}


# These few run in a fresh interpreter, as users run the command; the rest call the same entry point in this
# process (a new interpreter per case cost ~3 s, mostly importing torch).
FRESH = {"unknown domain", "missing subcommand", "render binary trace"}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_input(tmp_path, trace_file, case, capsys):
    args, needle = BAD[case]
    args = [a.format(d=trace_file) for a in args]
    out = "out.png" if args and args[0] == "render" else "out.json"
    if "--out" not in args and args and args[0] in ("export", "trace", "render") and len(args) > 3:
        args += ["--out", out]
    before = set(os.listdir(trace_file))
    r = cli(*args, cwd=tmp_path) if case in FRESH else run_here(maze_main, *args, cwd=tmp_path, capsys=capsys)
    assert r.returncode == 2, (r.returncode, r.stderr)
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:"), r.stderr
    assert needle in lines[0]
    assert r.stdout == ""
    assert os.listdir(tmp_path) == []  # no output file, no temporary file
    assert set(os.listdir(trace_file)) == before


def test_write_atomic_keeps_old_file_on_failure(tmp_path):
    from torchbc.fileio import write_atomic

    target = tmp_path / "x.txt"
    target.write_text("old")

    def boom(f):
        f.write("partial")
        raise RuntimeError("fail mid-write")

    with pytest.raises(RuntimeError):
        write_atomic(str(target), boom)
    assert target.read_text() == "old"
    assert os.listdir(tmp_path) == ["x.txt"]
    write_atomic(str(target), lambda f: f.write("new"))
    assert target.read_text() == "new"
    assert os.listdir(tmp_path) == ["x.txt"]
