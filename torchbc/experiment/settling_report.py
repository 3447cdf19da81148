"""The settling experiment's tables (torchbc.experiment.settling): `report(out)` writes OUT/table.md and
OUT/table.json from whatever the cells have finished.

- the cells: their settings, training sizes and the evaluations spent;
- solved % of every method on every target in every cell (the same test tasks in every cell);
- one factor at a time: McNemar's exact test on the tasks two cells share (`settling.COMPARISONS`);
- the artefact control under compass sensors on complex_open, with the visits of the Complex
  training data to each goal slice (from its dataset.npz);
- per cell, each paper claim R1-R7 with its paired test (`torchbc.analysis.claims`, on the cell's
  finished targets combined into OUT/<cell>/summary.json). R2 (I2S > XS) and R6 (Simple Forest
  vs Simple Open Forest sources) need methods and a source this experiment does not run; their rows
  say so.

Nothing in the tables depends on timing, so a report of the same finished folders is the same file.
"""

from __future__ import annotations

import json
import os

import numpy as np

from torchbc.analysis.claims import claims
from torchbc.analysis.curves import mcnemar
from torchbc.errors import UsageError
from torchbc.experiment import settling as st
from torchbc.fileio import read_csv, write_atomic
from torchbc.sensors import COMPASS_GOAL_NAMES, GOAL_BIT0, GOAL_NAMES, N_GOAL_SENSORS

CLAIM_IDS = ("R1", "R2", "R3", "R4", "R5", "R6", "R7")
NOT_IN_DESIGN = {
    "R2": "not measured: this experiment runs no ns_spirit_xs",
    "R6": "not measured: this experiment has one forest source (simple_forest)",
}


def _json(path: str) -> dict:
    with open(path, encoding="utf-8") as f:
        return json.load(f)


def _cell_pct(r: dict) -> str:
    return f"{100 * r['solved']:.1f} ± {100 * r['stderr']:.1f} ({r['tasks']})"


def _test_row(x: dict) -> str:
    return (
        f"{100 * x['difference']:+.1f} ± {100 * x['difference_stderr']:.1f} | "
        f"{x['only_a']}/{x['only_b']} | {x['p_value']:.2g}"
    )


def _paired(a: dict[int, bool], b: dict[int, bool]) -> "dict | None":
    seeds = sorted(set(a) & set(b))
    if not seeds:
        return None
    return {"tasks": len(seeds), **mcnemar(np.array([a[s] for s in seeds]), np.array([b[s] for s in seeds]))}


def _solved_by_seed(folder: str) -> dict[str, dict[int, bool]]:
    out: dict[str, dict[int, bool]] = {}
    for r in read_csv(
        os.path.join(folder, "per_task.csv"), ("method", "task_seed", "solved", "evaluations"), "per_task"
    ):
        out.setdefault(r["method"], {})[int(r["task_seed"])] = r["solved"] == "1"
    return out


def goal_slice_visits(train_folder: str) -> dict[str, int]:
    """Steps of the training data (I and S) in each goal slice, named in the training's frame."""
    from torchbc.learners.dataset import BehaviourSet

    data = BehaviourSet.load(os.path.join(train_folder, "dataset.npz"))
    s = data.states[data.states >= 0].astype(np.int64)
    frame = _json(os.path.join(train_folder, st.SUMMARY))["settings"].get("goal_frame", "egocentric")
    names = COMPASS_GOAL_NAMES if frame == "compass" else GOAL_NAMES
    return {names[i]: int(((s >> (GOAL_BIT0 + i)) & 1).sum()) for i in range(N_GOAL_SENSORS)}


def _cell_facts(out: str, cell: st.Cell) -> dict:
    """Training sizes and the evaluations spent (from runs.csv and per_task.csv) of one cell's finished steps."""
    facts: dict = {"setting": " ".join(cell.flags()), "what": cell.what, "train": {}, "targets": {}}
    evals = 0
    for src in st.SOURCES:
        f = st.train_folder(out, cell, src)
        if os.path.isfile(os.path.join(f, st.SUMMARY)):
            s = _json(os.path.join(f, st.SUMMARY))
            e = sum(int(r["evaluations"]) for r in read_csv(os.path.join(f, "runs.csv"), _RUNS, "runs"))
            facts["train"][src] = {"runs": s["runs"], "successful_runs": s["successful_runs"], "evaluations": e}
            evals += e
    for t in st.TARGETS:
        f = st.eval_folder(out, cell, t)
        if os.path.isfile(os.path.join(f, st.SUMMARY)):
            rows = read_csv(os.path.join(f, "per_task.csv"), ("method", "task_seed", "solved", "evaluations"), "p")
            e = sum(int(r["evaluations"]) for r in rows)
            facts["targets"][t] = {"tasks": _json(os.path.join(f, st.SUMMARY))["tasks"], "evaluations": e}
            evals += e
    facts["evaluations"] = evals
    return facts


_RUNS = ("task_seed", "solved", "evaluations", "best_fitness")


def _cell_claims(out: str, cell: st.Cell, targets: list[str]) -> list[dict]:
    """R1-R7 for one cell, from its finished targets combined into OUT/<cell>/summary.json."""
    from torchbc.experiment.report import combine

    folder = os.path.join(out, cell.name)
    combine([st.eval_folder(out, cell, t) for t in targets], folder)
    train = os.path.join(st.train_folder(out, cell, "complex"), st.SUMMARY)
    rows = {r.id: r for r in claims(folder, _json(train) if os.path.isfile(train) else None) if r.id}
    table = []
    for i in CLAIM_IDS:
        if i in rows:
            table.append({"id": i, "claim": rows[i].claim, "measured": rows[i].measured, "verdict": rows[i].verdict})
        else:
            why = NOT_IN_DESIGN.get(i, "not measured yet: its targets or training are not finished")
            table.append({"id": i, "claim": "", "measured": "", "verdict": why})
    return table


def report(out: str) -> dict:
    """Write OUT/table.md and OUT/table.json from the finished steps of every cell under `out`."""
    solved: dict[str, dict[str, dict[str, dict[int, bool]]]] = {}  # cell -> target -> label -> seed -> solved
    for cell in st.CELLS.values():
        for t in st.TARGETS:
            f = st.eval_folder(out, cell, t)
            if os.path.isfile(os.path.join(f, st.SUMMARY)):
                solved.setdefault(cell.name, {})[t] = _solved_by_seed(f)
    if not solved:
        raise UsageError(f"no finished evaluation under {out!r}; run: torchbc sensitivity settle run --out {out}")
    cells = [c for c in st.CELLS.values() if c.name in solved]
    facts = {c.name: _cell_facts(out, c) for c in cells}
    lines = ["# The settling experiment: which reading of the paper's DNN and goal sensors", ""]
    lines += [
        "| cell | setting | complex runs (solved) | simple_forest runs (solved) | evaluations |",
        "|---|---|---|---|---|",
    ]
    for c in cells:
        tr = facts[c.name]["train"]
        size = [f"{tr[s]['runs']} ({tr[s]['successful_runs']})" if s in tr else "–" for s in st.SOURCES]
        lines.append(
            f"| {c.name} ({c.what}) | `{facts[c.name]['setting']}` | {size[0]} | {size[1]} | "
            f"{facts[c.name]['evaluations']:,} |"
        )

    results = []
    lines += [
        "",
        "Solved % ± standard error (test tasks); every cell ran the same test tasks (seeds 1,000,000 on).",
        "",
    ]
    lines += ["| target | method | " + " | ".join(c.name for c in cells) + " |", "|---|---|" + "---|" * len(cells)]
    for t in st.TARGETS:
        labels = sorted({m for c in cells for m in solved[c.name].get(t, {})}, key=_order)
        for m in labels:
            row = {"target": t, "method": m}
            for c in cells:
                v = solved[c.name].get(t, {}).get(m)
                if v:
                    x = np.array(list(v.values()), float)
                    se = float(np.sqrt(x.mean() * (1 - x.mean()) / x.size))
                    row[c.name] = {"tasks": int(x.size), "solved": float(x.mean()), "stderr": se}
            results.append(row)
            shown = [_cell_pct(row[c.name]) if c.name in row else "–" for c in cells]
            lines.append(f"| {t} | {m} | " + " | ".join(shown) + " |")

    tests = []
    lines += ["", "One factor at a time (McNemar's exact test on the tasks both cells ran):", ""]
    lines += ["| target | method | comparison | a − b (pts) | discordant a/b | p |", "|---|---|---|---|---|---|"]
    for a, b, what in st.COMPARISONS:
        for t in st.TARGETS:
            for m in sorted(set(solved.get(a, {}).get(t, {})) & set(solved.get(b, {}).get(t, {})), key=_order):
                x = _paired(solved[a][t][m], solved[b][t][m])
                if x:
                    tests.append({"target": t, "method": m, "comparison": what, "a": a, "b": b, **x})
                    lines.append(f"| {t} | {m} | {what}: {a} − {b} | {_test_row(x)} |")

    if not tests:
        lines.append("| – | – | no two cells of a comparison have finished the same target | | | |")
    control = _control(out, solved, lines)
    per_cell = {}
    for c in cells:
        targets = [t for t in st.TARGETS if t in solved[c.name]]
        per_cell[c.name] = _cell_claims(out, c, targets)
        lines += ["", f"## Claims under {c.name} ({c.what})", ""]
        lines += ["| id | claim (design §10.2) | measured (paired tests) | verdict |", "|---|---|---|---|"]
        lines += [f"| {r['id']} | {r['claim']} | {r['measured']} | {r['verdict']} |" for r in per_cell[c.name]]
    text = "\n".join(lines) + "\n"
    data = {"cells": facts, "results": results, "tests": tests, "control": control, "claims": per_cell}
    write_atomic(os.path.join(out, "table.md"), lambda f: f.write(text))
    write_atomic(os.path.join(out, "table.json"), lambda f: json.dump(data, f, indent=1, sort_keys=True))
    print(text, end="")
    return data


def _order(label: str) -> tuple[int, str]:
    known = (*st.FOREST_METHODS, *st.CONTROL.values())
    m = label.split("@")[0]
    return (known.index(m) if m in known else len(known), label)


def _control(out: str, solved: dict, lines: list[str]) -> list[dict]:
    """The artefact control's paired tests (and the training's goal-slice visits), appended to `lines`."""
    rows = []
    for (cell, t), m in st.CONTROL.items():
        have = solved.get(cell, {}).get(t, {})
        if m not in have:
            continue
        visits = goal_slice_visits(st.train_folder(out, st.CELLS[cell], "complex"))
        lines += ["", f"## The artefact control ({cell}, {t})", ""]
        lines.append(
            f"{m}: SPIRIT with weight 0 on every feature of a state whose goal slice the {cell} Complex "
            f"training data (I and S, its dataset.npz) never visited, 1 elsewhere; no learning. Steps of that "
            "data in each slice: " + ", ".join(f"{k} {v:,}" for k, v in visits.items()) + "."
        )
        lines += ["", "| comparison | a − b (pts) | discordant a/b | p |", "|---|---|---|---|"]
        for a, b in ((m, "ns_spirit"), ("ns_spirit_i2s", m), ("ns_spirit_i2s", "ns_spirit")):
            if a in have and b in have:
                x = _paired(have[a], have[b])
                rows.append({"cell": cell, "target": t, "a": a, "b": b, "visits": visits, **x})
                lines.append(f"| {a} − {b} | {_test_row(x)} |")
    return rows
