"""The task stream (issue 15 §1, design §7.5): novelty search whose learned BC keeps learning, task after task.

Test tasks (the test seed range, in order, disjoint from training) are solved in
waves of `wave` consecutive tasks. On every wave three methods run on the same
tasks, with the same experiment seed, so they pair task by task:

- `stream`: novelty search with the BC learned so far. Without `bcs` it starts
  from scratch: plain SPIRIT until the learner has a BC. With `bcs` (a train.py
  folder) it starts from that folder's learner of the same name, rebuilt as a
  stream: a new learner with the same settings is `partial_fit` on the folder's
  `dataset.npz` (which equals the batch fit: design §7.5), so the waves add to the
  training data instead of replacing it (`partial_fit` on a batch-fitted learner
  would warn and start afresh).
- `spirit`: plain SPIRIT, never learns (the same runs as evaluate.py's `ns_spirit`).
- `frozen`: the `bcs` learner as it is, never updated (only with `bcs`).

After every `update_every` tasks (0: every wave) the stream learner is updated
with `partial_fit` on the I and S of that stretch's `stream` runs, built as
train.py builds its dataset (`BehaviourSet.from_runs`: for every run that
solved its task, the first evaluated behaviour joins I and the successful one
joins S; unsolved runs add nothing). A stretch without a solved run adds
nothing. The learner written at the end has seen every wave (a last, shorter
stretch included); the checkpoint keeps the learner as of the last scheduled
update, so a finished stream can be extended (`--resume --tasks` more) exactly
as if it had run longer from the start.

`run_stream(cfg, out, executor, folder)` does it all; a checkpoint (the one
implementation, `torchbc.experiment.checkpoint`) follows every wave.
"""

from __future__ import annotations

import os
import sys
import time
from typing import Any

import numpy as np

from torchbc.analysis.figures_stream import stream_figure
from torchbc.analysis.streams import segment_edges, window_curve
from torchbc.errors import UsageError
from torchbc.experiment.checkpoint import CHECKPOINT
from torchbc.experiment.stream_config import (  # noqa: F401  (the stream's settings and files, importable from here)
    CONFIG,
    CURVES_HEADER,
    DATASET,
    NOT_RESULTS,
    PER_TASK_HEADER,
    STREAM_HEADER,
    SUMMARY,
    SUMMARY_FORMAT,
    StreamConfig,
    checkpoint,
    default_out,
    result_hash,
)
from torchbc.experiment.stream_learner import (  # noqa: F401
    Start,
    feed,
    learned_bc,
    learner_bytes,
    learner_from_bytes,
    load_start,
    make_stream_learner,
    start_learner,
)
from torchbc.experiment.stream_state import (  # noqa: F401
    StreamState,
    method_arrays,
    wave_rows,
    write_progress_files,
)
from torchbc.experiment.tasks import TEST

# ----------------------------------------------------------------------------- outputs


def write_outputs(st: StreamState, out: str, final_learner: Any, final: "dict | None", extra: dict, run: dict) -> dict:
    """Every output of a finished stream; summary.json last (its presence marks a finished stream)."""
    from torchbc.analysis.curves import eval_grid, mcnemar, solved_curve, summary_stats
    from torchbc.experiment.config import to_dict
    from torchbc.fileio import write_atomic, write_csv, write_json
    from torchbc.learners import save_learner
    from torchbc.maze.render import save_figure

    cfg = st.cfg
    tasks = cfg.tasks
    write_progress_files(st, out, tasks, final)
    data = method_arrays(st, tasks)
    segs = segment_edges(tasks, cfg.segments)
    grid = eval_grid(cfg.search.max_evals, cfg.curve_points)
    window = {m: window_curve(s, cfg.window) for m, (s, _) in data.items()}
    seg_curves = {m: [(grid, *solved_curve(s[lo:hi], e[lo:hi], grid)) for lo, hi in segs] for m, (s, e) in data.items()}
    rows = []
    for m, (p, se, n) in window.items():
        rows += [("window", m, "all", i, repr(float(p[i])), repr(float(se[i])), int(n[i])) for i in range(p.size)]
    for m, curves in seg_curves.items():
        for s, (g, p, se) in enumerate(curves):
            n = segs[s][1] - segs[s][0]
            rows += [("evaluations", m, s + 1, int(x), repr(float(a)), repr(float(b)), n) for x, a, b in zip(g, p, se)]
    write_csv(os.path.join(out, "curves.csv"), CURVES_HEADER, rows)
    fig = stream_figure(
        target=cfg.target,
        learner=cfg.learner,
        wave=cfg.wave,
        tasks=tasks,
        window_tasks=cfg.window,
        max_evals=cfg.search.max_evals,
        window=window,
        segs=segs,
        seg_curves=seg_curves,
    )
    write_atomic(os.path.join(out, "stream.png"), lambda f: save_figure(fig, f, "png"), binary=True)
    os.makedirs(os.path.join(out, "bcs"), exist_ok=True)
    learner_file = f"bcs/{cfg.learner}.safetensors"
    if final_learner is not None:
        save_learner(final_learner, os.path.join(out, learner_file), extra=extra)
    st.behaviours().save(os.path.join(out, DATASET))
    methods = {}
    for m, (s, e) in data.items():
        methods[m] = {
            **summary_stats(s, e),
            "segments": [
                {"segment": i + 1, "first_task": lo, "last_task": hi - 1, **summary_stats(s[lo:hi], e[lo:hi])}
                for i, (lo, hi) in enumerate(segs)
            ],
        }
    lo, hi = segs[-1]
    paired = [
        {
            "a": "stream",
            "b": b,
            "overall": mcnemar(data["stream"][0], data[b][0]),
            "last_segment": {
                "first_task": lo,
                "last_task": hi - 1,
                **mcnemar(data["stream"][0][lo:hi], data[b][0][lo:hi]),
            },
        }
        for b in cfg.methods()[1:]
    ]
    last = final or st.history[-1]
    d = st.behaviours()
    seeds = TEST.seeds(cfg.first_test, tasks)
    summary = {
        "format": SUMMARY_FORMAT,
        "version": 1,
        "domain": cfg.target,
        "learner": cfg.learner,
        "tasks": tasks,
        "wave": cfg.wave,
        "waves": len(range(0, tasks, cfg.wave)),
        "update_every": cfg.every,
        "test_seeds": {"range": TEST.name, "first": seeds.start, "last": seeds.stop - 1},
        "window": cfg.window,
        "segments": [{"segment": i + 1, "first_task": a, "last_task": b - 1} for i, (a, b) in enumerate(segs)],
        "methods": methods,
        "paired_tests": paired,
        "stream_learner": {
            "file": learner_file if final_learner is not None else None,
            "updates": sum(1 for h in st.history[1:] + ([final] if final else []) if h["updated"]),
            "seen_I": last["seen_I"],
            "seen_S": last["seen_S"],
            "from_stream_I": d.n_initial,
            "from_stream_S": d.n_success,
            "bc": "learned" if learned_bc(final_learner) is not None else "spirit",
        },
        "start": st.start,
        "settings": to_dict(cfg),
        "result_hash": result_hash(cfg),
        "files": [
            "per_task.csv",
            "stream.csv",
            "curves.csv",
            "stream.png",
            *([learner_file] if final_learner is not None else []),
            DATASET,
            "tb/",
            CONFIG,
            CHECKPOINT,
            SUMMARY,
        ],
        "run": run,
    }
    write_json(os.path.join(out, SUMMARY), summary)
    return summary


# ----------------------------------------------------------------------------- running


def run_stream(
    cfg: StreamConfig,
    out: str,
    executor: Any,
    start: "Start | None" = None,
    resume: bool = False,
    quiet: bool = False,
    overwrite: bool = False,
) -> int:
    """The whole stream once its settings are resolved and its --bcs folder checked (`load_start`)."""
    from torch.utils.tensorboard import SummaryWriter

    from torchbc.experiment.progress import SearchProgress
    from torchbc.experiment.runfolder import finish, peak_rss_mb, prepare_out, versions, write_config
    from torchbc.experiment.shards import Shard, blocks, log
    from torchbc.learners.dataset import BehaviourSet

    device = executor.local_device
    prepare_out(out, resume, CONFIG, overwrite)
    ckpt = checkpoint(cfg, out)
    hashes = start.hashes if start else None
    if resume and ckpt.exists():
        st = StreamState.load(ckpt, cfg, device)
        if st.done > cfg.tasks:
            raise UsageError(
                f"--resume --tasks {cfg.tasks}: {out!r} has already done {st.done} tasks, and its learner has "
                f"seen them; allowed: --tasks {st.done} or more"
            )
        if hashes is not None and (st.start or {}).get("sha256") != hashes:
            raise UsageError(
                f"--bcs {cfg.bcs!r} has changed since this stream started in {out!r}; start again in another --out"
            )
        if st.done == cfg.tasks and os.path.isfile(os.path.join(out, SUMMARY)):
            print(f"{out}: stream already finished (summary.json exists); nothing to do")
            finish(out)
            return 0
    else:
        st = StreamState(cfg)
        if start is not None:
            st.learner, st.start = start_learner(cfg, start, device)
            st.history = [
                {
                    "tasks": 0,
                    "seen_I": st.start["size_I"],
                    "seen_S": st.start["size_S"],
                    "updated": True,
                    "bc": "learned" if learned_bc(st.learner) is not None else "spirit",
                }
            ]
        else:
            st.history = [{"tasks": 0, "seen_I": 0, "seen_S": 0, "updated": False, "bc": "spirit"}]
    write_config(out, cfg)  # tasks may have changed
    try:
        os.unlink(os.path.join(out, SUMMARY))  # a longer stream: not finished again until its summary is written
    except OSError:
        pass
    frozen = start.learner.to_bc() if start is not None else None
    extra = {"source": cfg.target, "stream": True, "bcs": cfg.bcs or None}
    methods = cfg.methods()
    domain = cfg.domain(cfg.target)
    # the first wave not complete: a partial last wave of a shorter stream is completed (its update comes after)
    first_open = st.done if st.done == cfg.tasks else (st.done // cfg.wave) * cfg.wave
    if not quiet:
        print(
            f"stream: {cfg.tasks} {cfg.target!r} test tasks ({TEST.name}[{cfg.first_test}:"
            f"{cfg.first_test + cfg.tasks}]) in waves of {cfg.wave}, learner {cfg.learner} "
            f"({'from ' + cfg.bcs if cfg.bcs else 'from scratch'}), updated every {cfg.every} tasks; "
            f"methods {', '.join(methods)}; {st.done} tasks already done",
            file=sys.stderr,
        )
    log(executor, quiet)
    remaining = (cfg.tasks - st.done) * len(methods)
    bar = SearchProgress(
        remaining,
        cfg.search.max_evals,
        f"stream {cfg.target}",
        quiet,
        runs_before=len(st.rows),
        solved_before=sum(s for s, _ in st.rows.values()),
    )
    writer = SummaryWriter(os.path.join(out, "tb"), purge_step=first_open + 1)
    t_last = time.perf_counter()
    try:
        for lo in range(first_open, cfg.tasks, cfg.wave):
            hi = min(lo + cfg.wave, cfg.tasks)
            w = lo // cfg.wave
            todo = [i for i in range(lo, hi) if ("stream", i) not in st.rows]
            if not todo:
                continue
            bc = learned_bc(st.learner)
            specs = [("stream", "novelty", bc if bc is not None else "spirit"), ("spirit", "novelty", "spirit")]
            if frozen is not None:
                specs.append(("frozen", "novelty", frozen))
            # the wave's tasks in blocks, one per worker (or a multiple): the learner updates after the whole wave
            shards = [
                Shard(
                    k,
                    domain,
                    tuple((m, cfg.seed_of(i)) for m in methods for i in todo[r.start : r.stop]),
                    tuple(specs),
                    cfg.search,
                    cfg.seed,
                    cfg.dnn,
                    slots=cfg.batch_runs,
                    tag=w,
                )
                for k, r in enumerate(blocks(len(todo), len(todo), executor.parallel))
            ]
            stream_runs = []
            for sh, runs in executor.map(shards, progress=bar.callback):
                bar.shard_done(sh, runs)
                for label, r in runs:
                    st.rows[(label, r.task_seed - cfg.seed_of(0))] = (bool(r.solved), int(r.evaluations))
                    if label == "stream":
                        stream_runs.append(r)
            stream_runs.sort(key=lambda r: r.task_seed)
            st.parts.append(BehaviourSet.from_runs(cfg.target, stream_runs))
            if hi % cfg.every == 0:
                st.update(hi, extra, device)
            now = time.perf_counter()
            st.elapsed += now - t_last
            t_last = now
            # TensorBoard first, then the checkpoint: a kill between the two leaves points past the
            # checkpoint, which the resume's purge_step drops
            for m in methods:
                wave_solved = [st.rows[(m, i)][0] for i in range(lo, hi)]
                writer.add_scalar(f"solved/{m}", float(np.mean(wave_solved)), hi)
                recent = [st.rows[(m, i)][0] for i in range(max(0, hi - cfg.window), hi)]
                writer.add_scalar(f"window/{m}", float(np.mean(recent)), hi)
            writer.add_scalar("learner/seen_I", st.history[-1]["seen_I"], hi)
            writer.add_scalar("learner/seen_S", st.history[-1]["seen_S"], hi)
            writer.flush()
            st.save(ckpt, extra)
            write_progress_files(st, out, cfg.tasks)
            if not quiet:
                msg = f"wave {w + 1}/{len(range(0, cfg.tasks, cfg.wave))} (tasks {lo}-{hi - 1}): " + ", ".join(
                    f"{m} {sum(st.rows[(m, i)][0] for i in range(lo, hi))}/{hi - lo}" for m in methods
                )
                msg += f"; learner has seen |I| = {st.history[-1]['seen_I']}, |S| = {st.history[-1]['seen_S']}"
                if bar.enabled:
                    bar.bar.write(msg, file=sys.stderr)
                else:
                    print(msg, file=sys.stderr)
    finally:
        bar.close()
        writer.close()
    if not quiet:
        print(bar.summary(), file=sys.stderr)
    # the learner written out has seen every wave: the stretch after the last scheduled update too
    final_learner, final = st.learner, None
    if st.fed < cfg.tasks:
        chunk = st.between(st.fed, cfg.tasks)
        final_learner = learner_from_bytes(learner_bytes(st.learner, extra), device, "the stream learner")
        if len(chunk):
            if final_learner is None:
                final_learner = make_stream_learner(cfg, device)
            feed(final_learner, chunk)
        final = {
            "tasks": cfg.tasks,
            "seen_I": st.history[-1]["seen_I"] + chunk.n_initial,
            "seen_S": st.history[-1]["seen_S"] + chunk.n_success,
            "updated": len(chunk) > 0,
            "bc": "learned" if learned_bc(final_learner) is not None else "spirit",
        }
    run = {
        "search_s": round(st.elapsed, 2),
        "device": str(device),
        "ran_on": executor.description,
        "peak_rss_mb": peak_rss_mb(),
        "versions": versions(),
    }
    s = write_outputs(st, out, final_learner, final, extra, run)
    m = s["methods"]
    print(
        f"{cfg.tasks} tasks: "
        + ", ".join(f"{k} {100 * v['solved_fraction']:.1f} ± {100 * v['stderr']:.1f} %" for k, v in m.items())
        + f" solved; learner has seen |I| = {s['stream_learner']['seen_I']}, |S| = {s['stream_learner']['seen_S']}"
        f" -> {out}"
    )
    finish(out)
    return 0
