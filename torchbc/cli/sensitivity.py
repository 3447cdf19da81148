"""The DNN-and-sensor sensitivity study of docs/replication.md, in one resumable command:

    torchbc sensitivity run --out runs/sensitivity [--cells w1_egocentric w5_compass ...]

For every cell (initial weight range W × goal frame F, named `wW_F`) it learns BCs on
Complex (`torchbc train --init-weight W --goal-frame F`) and evaluates fitness, SPIRIT and
SPIRIT+I2S on Complex and Complex Open with those BCs and the same setting, on the
same test tasks in every cell. Every step is a train/evaluate folder under --out
(`wW_F/train_complex`, `wW_F/<target>`), so running the command again continues.
Cells can run in separate processes (`--cells`), which is how two cores are used.

    torchbc sensitivity report --out runs/sensitivity [--legacy results/paper_v1]

writes `sensitivity.md` and `sensitivity.json`: per cell, target and method the solved
fraction with its standard error, and McNemar's exact paired test (same tasks) for
each factor with the other held fixed, and for I2S against SPIRIT within each cell.
`--legacy DIR` adds a reference cell from an evaluation made with the pre-0.2 DNN
(`init_weight` 1, structure first), so the mutation order is compared too.

    torchbc sensitivity settle train|evaluate|run|report --out results/settling ...

is the settling experiment (issue 30; `torchbc.experiment.settling`, docs/replication.md "Settling
the reading"): four cells (0.3's defaults; without hidden biases; 0.2's DNN; compass slices), each
with its own Complex and Simple Forest trainings, evaluated on the same test tasks of complex and
complex_open (fitness, SPIRIT, I2S) and of the two open forests (also xy and action history), the
artefact control under compass sensors, and a table of the paper's claims R1-R7 per cell.
`train` and `evaluate` run in chunks: a larger --runs / --tasks extends what is there.
"""

from __future__ import annotations

import json
import os

import numpy as np

from torchbc.cli.common import Parser, run_main
from torchbc.errors import UsageError, check_int_range
from torchbc.fileio import write_atomic
from torchbc.sensors import GOAL_FRAMES

TARGETS = ("complex", "complex_open")
METHODS = ("fitness", "ns_spirit", "ns_spirit_i2s")
INIT_WEIGHTS = (1, 5)
CELLS = tuple(f"w{w}_{f}" for w in INIT_WEIGHTS for f in GOAL_FRAMES)
LEGACY = "legacy_w1_structure_first"


def parse_cell(name: str) -> tuple[float, str]:
    """(init_weight, goal_frame) of a cell name `wW_F`."""
    w, _, frame = name.partition("_")
    try:
        weight = float(w[1:]) if w.startswith("w") else float("nan")
    except ValueError:
        weight = float("nan")
    if not weight > 0 or frame not in GOAL_FRAMES:
        raise UsageError(f"cell {name!r} is not valid; allowed: wW_F with W > 0 and F in {', '.join(GOAL_FRAMES)}")
    return weight, frame


def run(args) -> int:
    from torchbc.cli.evaluate import main as evaluate_main
    from torchbc.cli.paper import _step
    from torchbc.cli.train import main as train_main

    cells = args.cells or list(CELLS)
    for c in cells:
        parse_cell(c)
    for c in cells:
        w, frame = parse_cell(c)
        setting = ["--init-weight", str(w), "--goal-frame", frame, "--device", args.device]
        bcs = os.path.join(args.out, c, "train_complex")
        _step(train_main, bcs, ["--source", "complex", "--runs", str(args.train_runs), *setting], args)
        for t in TARGETS:
            fresh = ["--target", t, "--bcs", bcs, "--methods", *METHODS, "--tasks", str(args.tasks), *setting]
            _step(evaluate_main, os.path.join(args.out, c, t), fresh, args)
    return report(args.out, None)


def _solved(folder: str) -> dict[str, dict[int, bool]]:
    from torchbc.fileio import read_csv

    out: dict[str, dict[int, bool]] = {}
    cols = ("method", "task_seed", "solved", "evaluations")
    for r in read_csv(os.path.join(folder, "per_task.csv"), cols, "per_task"):
        out.setdefault(r["method"].split("@")[0], {})[int(r["task_seed"])] = r["solved"] == "1"
    return out


def _test(a: dict[int, bool], b: dict[int, bool]) -> dict:
    from torchbc.analysis.curves import mcnemar

    seeds = sorted(set(a) & set(b))
    t = mcnemar(np.array([a[s] for s in seeds]), np.array([b[s] for s in seeds]))
    return {"tasks": len(seeds), **t}


def report(out: str, legacy: "str | None") -> int:
    """Write sensitivity.md / .json from the finished cells under `out` (and a legacy reference)."""
    cells = {c: os.path.join(out, c) for c in CELLS if os.path.isdir(os.path.join(out, c))}
    if legacy:
        cells[LEGACY] = legacy
    data: dict[str, dict] = {}
    for c, folder in cells.items():
        for t in TARGETS:
            if os.path.isfile(os.path.join(folder, t, "summary.json")):
                data.setdefault(c, {})[t] = _solved(os.path.join(folder, t))
    if not data:
        raise UsageError(f"no finished cell under {out!r}; run: torchbc sensitivity run --out {out}")
    rows, tests = [], []
    for t in TARGETS:
        for m in METHODS:
            row = {"target": t, "method": m}
            for c in data:
                v = data[c].get(t, {}).get(m)
                if v:
                    x = np.array(list(v.values()), float)
                    row[c] = {
                        "tasks": x.size,
                        "solved": float(x.mean()),
                        "stderr": float(x.std(ddof=1) / np.sqrt(x.size)),
                    }
            rows.append(row)
            pairs = [(f"w5_{f}", f"w1_{f}", f"init 5 vs 1 ({f})") for f in GOAL_FRAMES]
            pairs += [(f"w{w}_compass", f"w{w}_egocentric", f"compass vs egocentric (init {w})") for w in INIT_WEIGHTS]
            pairs += [("w1_egocentric", LEGACY, "weights first vs structure first (init 1, egocentric)")]
            for a, b, what in pairs:
                va, vb = data.get(a, {}).get(t, {}).get(m), data.get(b, {}).get(t, {}).get(m)
                if va and vb:
                    tests.append({"target": t, "method": m, "comparison": what, "a": a, "b": b, **_test(va, vb)})
        for c in data:
            s, i = data[c].get(t, {}).get("ns_spirit"), data[c].get(t, {}).get("ns_spirit_i2s")
            if s and i:
                tests.append(
                    {
                        "target": t,
                        "method": "ns_spirit_i2s vs ns_spirit",
                        "comparison": f"I2S vs SPIRIT ({c})",
                        "a": c,
                        "b": c,
                        **_test(i, s),
                    }
                )
    lines = ["# Sensitivity study: initial weight range × goal frame", ""]
    names = list(data)
    lines += ["| target | method | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for r in rows:
        cells_md = [
            f"{100 * r[c]['solved']:.1f} ± {100 * r[c]['stderr']:.1f} ({r[c]['tasks']})" if c in r else "–"
            for c in names
        ]
        lines.append(f"| {r['target']} | {r['method']} | " + " | ".join(cells_md) + " |")
    lines += ["", "Solved % ± standard error (tasks). Paired tests (McNemar's exact test, same test tasks):", ""]
    lines += ["| target | method | comparison | difference (pts) | discordant a/b | p |", "|---|---|---|---|---|---|"]
    for x in tests:
        lines.append(
            f"| {x['target']} | {x['method']} | {x['comparison']} | {100 * x['difference']:+.1f} ± "
            f"{100 * x['difference_stderr']:.1f} | {x['only_a']}/{x['only_b']} | {x['p_value']:.2g} |"
        )
    write_atomic(os.path.join(out, "sensitivity.md"), lambda f: f.write("\n".join(lines) + "\n"))
    write_atomic(
        os.path.join(out, "sensitivity.json"),
        lambda f: json.dump({"cells": {c: cells[c] for c in data}, "rows": rows, "tests": tests}, f, indent=1),
    )
    print("\n".join(lines))
    return 0


def build_parser() -> Parser:
    p = Parser(prog="torchbc sensitivity", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    r = sub.add_parser("run", help="train and evaluate the cells (resumable: run again to continue)")
    r.add_argument("--cells", nargs="+", help=f"cells wW_F to run (default all: {' '.join(CELLS)})")
    r.add_argument("--train-runs", type=int, default=1000, help="Complex source runs per cell (default 1000)")
    r.add_argument("--tasks", type=int, default=200, help="test tasks per target (default 200)")
    r.add_argument("--out", default="runs/sensitivity", help="study folder (default runs/sensitivity)")
    r.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:N")
    r.add_argument("--threads", type=int, help="CPU threads for torch (see torchbc train --help)")
    r.add_argument(
        "--workers", type=int, help="worker processes of every step (default: every core; see torchbc train --help)"
    )
    r.add_argument("--ray", metavar="auto|local|ADDRESS|none", help="run the shards on Ray (see torchbc train --help)")
    r.add_argument("--quiet", action="store_true", help="no progress bars")
    c = sub.add_parser("report", help="tables and paired tests from the finished cells")
    c.add_argument("--out", default="runs/sensitivity", help="study folder (default runs/sensitivity)")
    c.add_argument("--legacy", help="an evaluation folder holding complex/ and complex_open/ made with the pre-0.2 DNN")
    _settle_parser(sub)
    return p


def _settle_parser(sub) -> None:
    from torchbc.experiment import settling as st

    s = sub.add_parser("settle", help="the settling experiment (issue 30): train, evaluate, run, report")
    steps = s.add_subparsers(dest="step", required=True, parser_class=Parser)
    helps = {
        "train": "train (or extend) each cell's Complex and Simple Forest sources to --runs / --forest-runs",
        "evaluate": "evaluate (or extend) each cell's targets on --tasks / --forest-tasks test tasks",
        "run": "train, then evaluate, then report",
        "report": "write OUT/table.md and OUT/table.json from what is finished",
    }
    for name, what in helps.items():
        q = steps.add_parser(name, help=what, description=what)
        q.add_argument("--out", default="runs/settling", help="experiment folder (default runs/settling)")
        if name == "report":
            continue
        q.add_argument("--cells", nargs="+", help=f"cells to run (default all: {' '.join(st.CELLS)})")
        q.add_argument(
            "--runs",
            type=int,
            default=st.DEFAULT_RUNS["complex"],
            help="Complex source runs per cell "
            f"(default {st.DEFAULT_RUNS['complex']}); evaluate refuses BCs from fewer",
        )
        q.add_argument(
            "--forest-runs",
            type=int,
            default=st.DEFAULT_RUNS["simple_forest"],
            help=f"Simple Forest source runs per cell (default {st.DEFAULT_RUNS['simple_forest']})",
        )
        if name in ("train", "run"):
            q.add_argument("--sources", nargs="+", help=f"sources to train (default all: {' '.join(st.SOURCES)})")
            q.add_argument(
                "--reuse",
                metavar="DIR",
                help="start a cell's missing training from DIR/<cell>/train_<source> "
                "if that finished training has the cell's settings (e.g. results/sensitivity); learners aside",
            )
        if name in ("evaluate", "run"):
            q.add_argument("--targets", nargs="+", help=f"targets to evaluate (default all: {' '.join(st.TARGETS)})")
            q.add_argument(
                "--tasks",
                type=int,
                default=st.DEFAULT_TASKS["closed"],
                help=f"test tasks of complex and complex_open (default {st.DEFAULT_TASKS['closed']})",
            )
            q.add_argument(
                "--forest-tasks",
                type=int,
                default=st.DEFAULT_TASKS["forest"],
                help=f"test tasks of the forest targets (default {st.DEFAULT_TASKS['forest']})",
            )
            q.add_argument("--max-evals", type=int, help="evaluation budget per test run (default 10,000)")
        q.add_argument("--config", help="a TOML file of settings that train and evaluate both take ([search] ...)")
        q.add_argument("--device", default="cpu", help="torch device: cpu, cuda, cuda:N")
        q.add_argument("--threads", type=int, help="CPU threads for torch (1 per process when several run)")
        q.add_argument("--ray", metavar="auto|local|ADDRESS|none", help="run the shards on Ray (see torchbc train)")
        q.add_argument("--quiet", action="store_true", help="no progress bars")


def _settle(args) -> int:
    from torchbc.experiment import settling as st
    from torchbc.experiment.settling_report import report as settle_report

    if args.step != "report":
        st.check_sizes(args)
        st.parse_cells(args.cells)
    if args.step in ("train", "run"):
        st.parse_subset("source", args.sources, tuple(st.SOURCES))
        st.train_cells(args)
    if args.step in ("evaluate", "run"):
        st.parse_subset("target", args.targets, tuple(st.TARGETS))
        st.evaluate_cells(args)
    if args.step in ("report", "run"):
        settle_report(args.out)
    return 0


def _main(argv: "list[str] | None") -> int:
    args = build_parser().parse_args(argv)
    if args.command == "settle":
        return _settle(args)
    if args.command == "run":
        check_int_range("--tasks", args.tasks, 1, None)
        check_int_range("--train-runs", args.train_runs, 1, None)
        return run(args)
    return report(args.out, args.legacy)


def main(argv: "list[str] | None" = None) -> int:
    return run_main(lambda: _main(argv))
