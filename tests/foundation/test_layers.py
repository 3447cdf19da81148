"""The layers of torchbc hold: the import-linter contracts of pyproject.toml ([tool.importlinter]),
checked here from the sources (every import statement, also those inside functions or under
TYPE_CHECKING, as import-linter counts them), so the suite holds them where `lint-imports` is not
installed. CI runs `lint-imports` itself as well (.ci/run)."""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import pytest
from cli_helpers import ROOT

PACKAGE = ROOT / "torchbc"


def modules() -> dict[str, Path]:
    out = {}
    for p in sorted(PACKAGE.rglob("*.py")):
        parts = list(p.relative_to(ROOT).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = p
    return out


def import_graph() -> dict[str, set[str]]:
    """module -> the torchbc modules it imports (a `from package import name` of a submodule counts as
    importing that submodule, as grimp resolves it)."""
    mods = modules()

    def known(name: str) -> str:
        while name and name not in mods:
            name = name.rpartition(".")[0]
        return name

    graph: dict[str, set[str]] = {}
    for m, p in mods.items():
        package = m if p.name == "__init__.py" else m.rpartition(".")[0]
        out: set[str] = set()
        for node in ast.walk(ast.parse(p.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                out |= {known(a.name) for a in node.names if a.name.split(".")[0] == "torchbc"}
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:
                    up = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                    base = ".".join(up + ([base] if base else []))
                if base.split(".")[0] != "torchbc":
                    continue
                for a in node.names:
                    full = f"{base}.{a.name}"
                    out.add(full if full in mods else known(base))
        out.discard(m)
        out.discard("")
        graph[m] = out
    return graph


def config() -> dict:
    with open(ROOT / "pyproject.toml", "rb") as f:
        return tomllib.load(f)["tool"]["importlinter"]


def within(module: str, package: str) -> bool:
    return module == package or module.startswith(package + ".")


def edges(contract: dict) -> list[tuple[str, str]]:
    lines = contract.get("ignored_imports", contract.get("ignore_imports", []))
    ignored = {tuple(x.strip() for x in line.split("->")) for line in lines}
    return [(a, b) for a, bs in import_graph().items() for b in sorted(bs) if (a, b) not in ignored]


def contracts(kind: str) -> list[dict]:
    return [c for c in config()["contracts"] if c["type"] == kind]


def test_the_contracts_are_there() -> None:
    assert config()["root_package"] == "torchbc"
    assert contracts("layers") and contracts("acyclic_siblings")


@pytest.mark.parametrize("contract", contracts("layers"), ids=lambda c: c["name"])
def test_no_module_imports_a_layer_above_its_own(contract: dict) -> None:
    """Each layer (top first) imports only the layers below it; siblings joined by `|` import neither
    each other, those joined by `:` may. With every module in a layer, a chain of imports up the
    layers always has one direct import up, so direct imports are what is checked."""
    layers = []
    for i, line in enumerate(contract["layers"]):
        independent = "|" in line
        names = [x.strip() for x in line.replace("|", ":").split(":")]
        for n in names:
            assert n in modules(), f"layer {n!r} is not a module of torchbc"
            layers.append((n, i, independent))

    def layer_of(m: str) -> "tuple[str, int, bool] | None":
        hits = [x for x in layers if within(m, x[0])]
        return max(hits, key=lambda x: len(x[0])) if hits else None

    wrong = []
    for a, b in edges(contract):
        la, lb = layer_of(a), layer_of(b)
        if la is None or lb is None or la[0] == lb[0]:
            continue
        if lb[1] < la[1] or (lb[1] == la[1] and la[2]):
            wrong.append(f"{a} -> {b}")
    assert not wrong, "imports against the layers:\n" + "\n".join(wrong)


def _cycle(nodes: set[str], deps: dict[str, set[str]]) -> "list[str] | None":
    """One dependency cycle among `nodes`, or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(n: str) -> "list[str] | None":
        state[n] = 1
        stack.append(n)
        for d in sorted(deps.get(n, ())):
            if state.get(d) == 1:
                return stack[stack.index(d) :] + [d]
            if d not in state and (found := visit(d)):
                return found
        stack.pop()
        state[n] = 2
        return None

    for n in sorted(nodes):
        if n not in state and (found := visit(n)):
            return found
    return None


@pytest.mark.parametrize("contract", contracts("acyclic_siblings"), ids=lambda c: c["name"])
def test_no_circles_between_siblings(contract: dict) -> None:
    """At every level of the package: the children of a package (each with its descendants) depend
    on each other without a cycle."""
    mods = modules()
    graph_edges = edges(contract)
    found = []
    packages = [
        m for m, p in mods.items() if p.name == "__init__.py" and any(within(m, a) for a in contract["ancestors"])
    ]
    for pkg in packages:
        depth = pkg.count(".")
        children = {".".join(m.split(".")[: depth + 2]) for m in mods if m.startswith(pkg + ".")}

        def child(m: str) -> "str | None":
            c = ".".join(m.split(".")[: depth + 2])
            return c if c in children and m.startswith(pkg + ".") else None

        deps: dict[str, set[str]] = {}
        for a, b in graph_edges:
            ca, cb = child(a), child(b)
            if ca and cb and ca != cb:
                deps.setdefault(ca, set()).add(cb)
        if cycle := _cycle(children, deps):
            found.append(" -> ".join(cycle))
    assert not found, "dependency cycles between siblings:\n" + "\n".join(found)
