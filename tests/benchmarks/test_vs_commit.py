"""benchmarks/vs_commit.py: timing evaluate.py in an old commit's worktree and in the working tree.

The end-to-end test runs the script against HEAD itself (one target, two tasks, a
300-evaluation budget, one run per tree): identical per_task.csv, a positive
speed-up, and the temporary worktree gone afterwards. The other tests use fake
trees (a stub evaluate.py and torchbc) and need no git worktree or torch.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import subprocess
import sys
from argparse import Namespace
from pathlib import Path

import pytest
from cli_helpers import ROOT, one_line_error

SCRIPT = ROOT / "benchmarks" / "vs_commit.py"

_spec = importlib.util.spec_from_file_location("vs_commit", SCRIPT)
vc = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(vc)


def head_commit() -> "str | None":
    if shutil.which("git") is None:
        return None
    r = subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--verify", "--quiet", "HEAD^{commit}"], capture_output=True, text=True
    )
    return r.stdout.strip() if r.returncode == 0 and r.stdout.strip() else None


def worktrees() -> str:
    return subprocess.run(["git", "-C", str(ROOT), "worktree", "list"], capture_output=True, text=True).stdout


def vs_commit(*args: str, cwd: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ)
    return subprocess.run(
        [sys.executable, str(SCRIPT), *args], cwd=cwd, capture_output=True, text=True, timeout=300, env=env
    )


@pytest.mark.skipif(head_commit() is None, reason="not a git checkout with a HEAD commit")
def test_head_against_itself(tmp_path):
    report = tmp_path / "report.json"
    r = vs_commit(
        head_commit(),
        "--target",
        "simple",
        "--tasks",
        "2",
        "--max-evals",
        "300",
        "--method",
        "fitness",
        "--repeats",
        "1",
        "--json",
        str(report),
        cwd=tmp_path,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "per_task.csv identical: yes" in r.stdout, r.stdout
    imported = Path(r.stdout.split("old imports ")[1].splitlines()[0])  # <tmp>/old/torchbc/__init__.py
    old_tree = imported.parents[1]
    assert old_tree.name == "old" and old_tree.parent.name.startswith("vs_commit_"), r.stdout
    assert f"new imports {ROOT / 'torchbc'}" in r.stdout, r.stdout
    (res,) = json.loads(report.read_text())["targets"]
    assert res["target"] == "simple" and res["identical"] is True
    assert res["speedup"] > 0 and res["old_evals_per_s"] > 0 and res["new_evals_per_s"] > 0
    assert res["evaluations"]["old"] == res["evaluations"]["new"] > 0
    assert str(old_tree) not in worktrees() and not old_tree.parent.exists(), worktrees()


@pytest.mark.skipif(shutil.which("git") is None, reason="needs git")
def test_unknown_commit_is_one_line_error(tmp_path):
    for commit in ("no-such-commit-xyz", "0" * 40):
        one_line_error(vs_commit(commit, "--tasks", "1", cwd=tmp_path), "unknown commit")


STUB = """import argparse, os
p = argparse.ArgumentParser()
for f in {flags!r}:
    p.add_argument(f, action="store_true") if f.startswith("--no-") else p.add_argument(f)
p.add_argument("--quiet", action="store_true")
a = p.parse_args()
os.makedirs(a.out)
with open(os.path.join(a.out, "per_task.csv"), "w") as f:
    f.write("method,task_seed,solved,evaluations\\nfitness,1000000,0,{evals}\\n")
"""


def fake_tree(
    path: Path,
    evals: int,
    flags=("--target", "--tasks", "--max-evals", "--methods", "--threads", "--out"),
    package: bool = True,
) -> Path:
    path.mkdir()
    (path / "evaluate.py").write_text(STUB.format(flags=tuple(flags), evals=evals))
    if package:
        (path / "torchbc").mkdir()
        (path / "torchbc" / "__init__.py").write_text("")
    return path


def settings(**kw) -> Namespace:
    base = dict(tasks=1, max_evals=300, method="fitness", threads=1, bcs=None, repeats=2)
    return Namespace(**{**base, **kw})


def test_identical_and_different_outputs(tmp_path):
    trees = {"old": fake_tree(tmp_path / "a", 300), "new": fake_tree(tmp_path / "b", 300)}
    for name, tree in trees.items():
        where, known = vc.probe(name, tree, ["--target", "--quiet", "--threads"])
        assert where.startswith(str(tree.resolve())) and {"--target", "--out", "--quiet"} <= known
    same = vc.measure(settings(), "simple", trees, tmp_path / "t1", {})
    assert same["identical"] and same["evaluations"] == {"old": 300, "new": 300} and same["speedup"] > 0
    assert len(same["old_s"]) == len(same["new_s"]) == 2
    trees["new"] = fake_tree(tmp_path / "c", 299)
    diff = vc.measure(settings(), "simple", trees, tmp_path / "t2", {})
    assert not diff["identical"] and "'fitness,1000000,0,299'" in diff["difference"], diff["difference"]


def test_a_newer_tree_runs_the_dnn_of_a_commit_before_0_2(tmp_path):
    """Against a commit whose evaluate.py has no --init-weight, the new tree gets the legacy DNN flags."""
    base = ("--target", "--tasks", "--max-evals", "--methods", "--threads", "--out")
    old = fake_tree(tmp_path / "a", 300)
    new = fake_tree(tmp_path / "b", 300, flags=(*base, "--init-weight", "--mutation-order", "--no-hidden-bias"))
    assert "--init-weight" not in vc.probe("old", old, ["--target"])[1]
    assert "--init-weight" in vc.probe("new", new, ["--target"])[1]
    cmd = vc.evaluate_cmd(settings(), "simple", new, tmp_path / "o", vc.LEGACY_DNN_FLAGS)
    assert cmd[cmd.index("--init-weight") + 1] == "1" and cmd[cmd.index("--mutation-order") + 1] == "structure_first"
    res = vc.measure(settings(), "simple", {"old": old, "new": new}, tmp_path / "t", {"new": vc.LEGACY_DNN_FLAGS})
    assert res["identical"]


def test_probe_refuses_a_tree_that_imports_another_torchbc_or_lacks_a_flag(tmp_path):
    foreign = fake_tree(tmp_path / "a", 300, package=False)  # `import torchbc` finds the installed one, or none
    with pytest.raises(vc.Failure, match="torchbc|evaluate.py --help failed"):
        vc.probe("old", foreign, ["--target"])
    old = fake_tree(tmp_path / "b", 300, flags=("--target", "--out"))
    with pytest.raises(vc.Failure, match="does not accept --threads"):
        vc.probe("old", old, ["--target", "--threads", "--quiet"])
