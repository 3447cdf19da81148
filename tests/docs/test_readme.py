"""The README and docs/ against the code and the committed files.

- The generated blocks (the results table, the benchmark table) equal what
  `python -m torchbc.analysis.readme` makes from the committed files.
- The README's Python snippets run, and print exactly the ```text block that follows each.
- The README's shell commands run: `--help` lines and tiny-budget versions of the tour here,
  the tour as written under `-m slow`. A leading `torchbc` runs as `python -m torchbc`; while
  torchbc/__main__.py is absent those tests skip, and the same commands run through
  `python train.py` / `python evaluate.py` instead.
- Every `torchbc/...py` path, repository path and `torchbc.x.y` name the docs cite exists.
"""

from __future__ import annotations

import importlib
import json
import os
import re
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from cli_helpers import ROOT

from torchbc.analysis import readme

README = ROOT / "README.md"
DOCS = [README, *sorted((ROOT / "docs").glob("*.md"))]
HAS_MAIN = (ROOT / "torchbc" / "__main__.py").exists()
NO_MAIN = "torchbc/__main__.py is absent (the `torchbc` command lands with the cli branch); see the script tests"
SCRIPTS = {"train": ROOT / "train.py", "evaluate": ROOT / "evaluate.py"}

# Paths the docs quote as they were when a committed result was made (commands "as run"); they may
# since have been renamed or removed, or be outputs of a step not yet run.
HISTORICAL = {
    "benchmarks/policy_step.py": "removed with the dense policy it measured against (docs/benchmarks.md)",
    "results/train_complex": "torchbc 0.1's BC set (issue 31: goes); quoted as run",
    "results/train_simple_forest": "torchbc 0.1's BC set; quoted as run",
    "results/train_simple_open_forest": "torchbc 0.1's BC set; quoted as run",
    "results/settling/table.md": "written by `torchbc sensitivity settle report`, not yet run",
}


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop("COLUMNS", None)
    return env


# --- generated blocks -------------------------------------------------------------------------


def test_generated_blocks_are_current():
    assert readme.stale() == [], "run: python -m torchbc.analysis.readme"


def test_check_mode_agrees():
    assert readme.main(["--check"]) == 0


def test_results_table_is_the_committed_table_md():
    assert readme.results_table() == (ROOT / "results/paper/table.md").read_text(encoding="utf-8")


def test_a_changed_figure_makes_the_check_fail(tmp_path):
    """A copy of the files the generator reads: editing a committed number or a source file is caught."""
    for rel in ["README.md", "docs/benchmarks.md", "docs/replication.md", "docs/beyond.md", "results/benchmarks"]:
        src, dst = ROOT / rel, tmp_path / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        (shutil.copytree if src.is_dir() else shutil.copy)(src, dst)
    for rel in ["results/paper/summary.json", "results/paper/claims.md", "results/paper_v2/summary.json",
                "results/paper/train_complex/summary.json", "results/paper/train_simple_forest/summary.json",
                "results/paper/train_simple_open_forest/summary.json", "results/beyond/summary.json",
                "results/beyond/head_to_head.md", "results/beyond/by_budget.md",
                *[f"results/beyond/train_{s}/summary.json" for s in ("complex", "simple_forest",
                                                                    "simple_open_forest")]]:  # fmt: skip
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(ROOT / rel, tmp_path / rel)
    assert readme.stale(str(tmp_path)) == []
    text = (tmp_path / "README.md").read_text(encoding="utf-8")
    cell = re.search(r"\| \d+\.\d ± \d+\.\d \|", text[text.index("<!-- begin results") :]).group(0)
    changed = cell.replace(" ± ", "1 ± ", 1)  # one more digit: a number the table does not hold
    (tmp_path / "README.md").write_text(text.replace(cell, changed, 1), encoding="utf-8")
    assert readme.stale(str(tmp_path)) == ["README.md"]
    assert readme.main(["--check", "--root", str(tmp_path)]) == 1
    assert readme.main(["--root", str(tmp_path)]) == 0 and readme.stale(str(tmp_path)) == []
    bench = tmp_path / "results/benchmarks/06_sim_throughput.json"
    row = json.loads(bench.read_text(encoding="utf-8"))
    bench.write_text(json.dumps({**row, "date": "2027-01-01"}), encoding="utf-8")
    assert readme.stale(str(tmp_path)) == ["docs/benchmarks.md"]


def test_the_results_prose_quotes_the_table():
    """Every "NN.N %" the README's results section writes is a cell of the generated table."""
    section = _section("Results")
    cells = set(re.findall(r"\| (\d+\.\d) ±", section))
    quoted = re.findall(r"(\d+\.\d) %", section.split("<!-- end results -->")[1])
    assert quoted and set(quoted) <= cells, set(quoted) - cells


def test_benchmark_files_are_complete():
    rows = readme.benchmark_rows()
    assert rows
    for row in rows:
        assert re.fullmatch(r"\d{4}-\d{2}-\d{2}", row["date"]), row
        assert all(isinstance(row[k], str) and row[k].strip() for k in readme.BENCHMARK_FIELDS), row


def test_fill_needs_one_pair_of_markers():
    with pytest.raises(readme.UsageError):
        readme.fill("no markers here", "results", "x")


# --- length and cited names ------------------------------------------------------------------


def test_readme_fits_on_a_few_screens():
    assert len(README.read_text(encoding="utf-8").splitlines()) <= 300


def _cited(pattern: str) -> list[tuple[str, str]]:
    return sorted({(p.name, m) for p in DOCS for m in re.findall(pattern, p.read_text(encoding="utf-8"))})


def test_cited_paths_exist():
    top = "torchbc|tests|benchmarks|configs|examples|results|docs"
    missing = []
    for doc, path in _cited(rf"(?<![\w/.<-])((?:{top})/[\w./<>*{{}}-]*[\w/>*}}])"):
        if any(c in path for c in "<>*{}") or re.fullmatch(r"torchbc/\w+-v\d+", path):  # placeholders, gym ids
            continue
        if any(path == h or path.startswith(h + "/") for h in HISTORICAL):
            continue
        if not (ROOT / path).exists() and not (ROOT / "docs" / path).exists():
            missing.append((doc, path))
    assert missing == []


def _module_prefix(parts: list[str]) -> int:
    for i in range(len(parts), 0, -1):
        p = ROOT.joinpath(*parts[:i])
        if p.with_suffix(".py").exists() or (p / "__init__.py").exists():
            return i
    return 0


def test_cited_module_names_exist():
    """`torchbc.a.b` is a module; `torchbc.a.b.name` names something defined in it (format names in quotes skipped)."""
    missing = []
    for doc, name in _cited(r'(?<![\w/"])(torchbc(?:\.\w+)+)'):
        parts = name.split(".")
        i = _module_prefix(parts)
        if i == 0:
            missing.append((doc, name))
            continue
        if i < len(parts):
            module = ".".join(parts[:i])
            if module.startswith(("torchbc.envs", "torchbc.ribs")):
                pytest.importorskip("gymnasium" if module.startswith("torchbc.envs") else "ribs")
            if not hasattr(importlib.import_module(module), parts[i]):
                missing.append((doc, name))
    assert missing == []


# --- Python snippets -----------------------------------------------------------------------


def _snippets() -> list[tuple[str, str]]:
    text = README.read_text(encoding="utf-8")
    return re.findall(r"```python\n(.*?)```\n\n```text\n(.*?)```", text, re.S)


def test_every_python_snippet_shows_its_output():
    assert len(_snippets()) == len(re.findall(r"```python\n", README.read_text(encoding="utf-8"))) >= 3


@pytest.mark.parametrize("index", range(len(_snippets())))
def test_python_snippet_prints_what_the_readme_shows(index, tmp_path):
    code, shown = _snippets()[index]
    for extra, module in (("gymnasium", "gymnasium"), ("ribs", "ribs")):
        if re.search(
            rf"^\s*(import|from) (torchbc\.{'envs' if extra == 'gymnasium' else 'ribs'}|{module})\b", code, re.M
        ):
            pytest.importorskip(module)
    (tmp_path / "results").symlink_to(ROOT / "results")  # snippets read committed files by relative path
    (tmp_path / "snippet.py").write_text(code, encoding="utf-8")
    r = subprocess.run(
        [sys.executable, "snippet.py"], cwd=tmp_path, env=_env(), capture_output=True, text=True, timeout=600
    )
    assert r.returncode == 0, r.stderr[-3000:]
    assert r.stdout == shown


# --- shell commands ------------------------------------------------------------------------


def _section(title: str) -> str:
    text = README.read_text(encoding="utf-8")
    start = text.index(f"## {title}")
    end = text.find("\n## ", start + 1)
    return text[start : end if end >= 0 else None]


def _commands(text: str) -> list[str]:
    """Every line of a ```bash block that runs `torchbc`, without its comment."""
    out = []
    for block in re.findall(r"```bash\n(.*?)```", text, re.S):
        for line in block.splitlines():
            line = line.split(" #", 1)[0].strip()
            if line.startswith("torchbc"):
                out.append(line)
    return out


def _argv(line: str, via: str) -> "list[str] | None":
    """`torchbc SUB ARGS` as a command: `python -m torchbc ...` (via "module") or the clone's scripts (via
    "scripts": train and evaluate only; None for the others)."""
    words = shlex.split(line)
    assert words[0] == "torchbc", line
    if via == "module":
        return [sys.executable, "-m", "torchbc", *words[1:]]
    if len(words) > 1 and words[1] in SCRIPTS:
        return [sys.executable, str(SCRIPTS[words[1]]), *words[2:]]
    return None


TOUR = _commands(_section("A five-minute tour"))
HELP = [c for c in TOUR if c.endswith("--help")]
RUNS = [c for c in TOUR if not c.endswith("--help")]
# what shrinks each tour run to a tiny budget (later flags override earlier ones); the same files result
TINY = {"train": ["--runs", "4", "--workers", "1", "--quiet"], "evaluate": ["--tasks", "2", "--max-evals", "300",
        "--workers", "1", "--quiet"]}  # fmt: skip


def test_the_tour_is_what_the_first_command_runs():
    first = _section("Two commands")
    chain = [c.strip() for c in re.findall(r"^python -m pip install -e \. && (.*)$", first, re.M)[0].split("&&")]
    assert chain == RUNS, "the first of the two commands should run the tour's train and evaluate lines"
    assert [c.split()[1] for c in RUNS] == ["train", "evaluate"]


def test_the_second_command_is_what_ci_runs():
    second = re.findall(r"^(python -m pip install -e \"\.\[test.*)$", _section("Two commands"), re.M)
    assert len(second) == 1
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    for part in second[0].split(" && "):
        assert part.strip().replace("python -m pip install", "python -m pip install -q") in ci or part.strip() in ci


def _run(argv: list[str], cwd: Path, timeout: int = 900) -> subprocess.CompletedProcess:
    r = subprocess.run(argv, cwd=cwd, env=_env(), capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, f"{argv}\n{r.stdout[-2000:]}\n{r.stderr[-3000:]}"
    return r


@pytest.mark.parametrize("line", HELP)
def test_help_lines(line, tmp_path):
    if not HAS_MAIN:
        pytest.skip(NO_MAIN)
    assert "usage:" in _run(_argv(line, "module"), tmp_path).stdout


@pytest.mark.parametrize("line", [c for c in HELP if _argv(c, "scripts")])
def test_help_lines_through_the_scripts(line, tmp_path):
    assert "usage:" in _run(_argv(line, "scripts"), tmp_path).stdout


def _tour(via: str, tmp_path: Path, tiny: bool) -> None:
    for line in RUNS:
        argv = _argv(line, via)
        _run(argv + (TINY[line.split()[1]] if tiny else []), tmp_path)
    assert (tmp_path / "runs/train_complex/bcs/i2s.safetensors").exists()
    summary = json.loads((tmp_path / "runs/evaluate_simple_open/summary.json").read_text(encoding="utf-8"))
    assert "ns_spirit_i2s" in summary["methods"]  # evaluate found the training's BCs by itself


def test_tour_tiny(tmp_path):
    if not HAS_MAIN:
        pytest.skip(NO_MAIN)
    _tour("module", tmp_path, tiny=True)


def test_tour_tiny_through_the_scripts(tmp_path):
    _tour("scripts", tmp_path, tiny=True)


@pytest.mark.slow
def test_tour_as_written(tmp_path):
    _tour("module" if HAS_MAIN else "scripts", tmp_path, tiny=False)


def test_cited_kernel_names_exist():
    """`kernels.name` (design §3.3's shorthand) is a kernel submodule or something one of them defines."""
    import pkgutil

    kernels = importlib.import_module("torchbc.kernels")
    subs = [importlib.import_module(f"torchbc.kernels.{m.name}") for m in pkgutil.iter_modules(kernels.__path__)]
    names = {m.__name__.rsplit(".", 1)[1] for m in subs}
    missing = [
        (doc, name)
        for doc, name in _cited(r"(?<![\w.])kernels\.(\w+)")
        if name not in names and not any(hasattr(m, name) for m in [kernels, *subs])
    ]
    assert missing == []


def test_the_docs_figures_are_the_results_figures(tmp_path):
    """docs/figures/*.png are byte copies of the committed results' figures: a changed result is caught and
    the generator copies it again."""
    assert readme.stale_figures() == []
    for dst, src in readme.FIGURES.items():
        for rel in (dst, src):
            (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(ROOT / rel, tmp_path / rel)
    src = tmp_path / readme.FIGURES["docs/figures/figure6.png"]
    src.write_bytes(src.read_bytes() + b"\0")
    assert readme.stale_figures(str(tmp_path)) == ["docs/figures/figure6.png"]
