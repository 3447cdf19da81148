"""BCs that change during a run (docs/beyond.md): the staged BC and its archive, the schedule and stepping-stone
learners on hand-made data with known answers, their files, and end to end through train.py and evaluate.py."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import numpy as np
import pytest
import torch
from cli_helpers import ROOT

from torchbc.core.bcs import WeightedBC
from torchbc.core.novelty import Archive
from torchbc.core.run import Job, run_jobs
from torchbc.core.search import SearchConfig
from torchbc.core.sim import World
from torchbc.core.staged import StagedBC
from torchbc.errors import UsageError
from torchbc.learners import I2S, XS, load_learner, make_learner, save_learner
from torchbc.learners.stepping import anchor_rows
from torchbc.maze import get_domain

CFG = SearchConfig(pop_size=20, n_parents=5, children_per_parent=4, max_evals=2000)


# ----------------------------------------------------------------------------- the staged BC


def test_stage_is_the_last_stage_begun() -> None:
    bc = StagedBC(torch.ones(3, 4), [0, 100, 250])
    assert [bc.stage(e) for e in (0, 99, 100, 249, 250, 10**6)] == [0, 0, 1, 1, 2, 2]
    with pytest.raises(UsageError, match="increasing"):
        StagedBC(torch.ones(2, 4), [0, 0])
    with pytest.raises(UsageError, match="increasing"):
        StagedBC(torch.ones(2, 4), [10, 20])


def _world(seeds=(1, 2)):
    dom = get_domain("complex")
    return World.from_mazes(dom.tasks(list(seeds), max_steps=CFG.max_steps))


def test_restage_re_embeds_the_archives_whose_stage_changed() -> None:
    world = _world()
    n = get_domain("complex").n_states * 3
    gen = torch.Generator().manual_seed(0)
    w = torch.rand(2, n, generator=gen)
    bc = StagedBC(w, [0, 40])
    ctx = bc.context(world, torch.tensor([0, 1]))
    d = ctx.weights.shape[2]
    raw = torch.rand(2, 6, d, generator=gen)
    arc = Archive(2, 2 * d, max_size=10)
    arc.add(torch.cat([raw * ctx.weights[0][:, None], raw], 2), torch.zeros(2, 6), torch.zeros(2, 6), p_add=1.0)
    # run 0 goes from 20 to 40 evaluations (stage 0 -> 1), run 1 from 0 to 20 (stays in stage 0)
    ctx = bc.restage(ctx, [40, 20], 20, arc)
    assert ctx.stage.tolist() == [1, 0]
    torch.testing.assert_close(arc.features[0, :6, :d], raw[0] * ctx.weights[1, 0], rtol=0, atol=0)
    torch.testing.assert_close(arc.features[1, :6, :d], raw[1] * ctx.weights[0, 1], rtol=0, atol=0)
    torch.testing.assert_close(arc.features[:, :6, d:], raw, rtol=0, atol=0)


def _run(bc, seeds, slots):
    jobs = [Job(s, "ns", s) for s in seeds]
    return run_jobs("complex", jobs, {"ns": ("novelty", bc)}, slots, CFG, seed=1)


def _same(a, b) -> None:
    for key in a:
        for f in fields(a[key]):
            x, y = getattr(a[key], f.name), getattr(b[key], f.name)
            if isinstance(x, np.ndarray):
                np.testing.assert_array_equal(x, y)
            elif f.name in ("first", "success"):
                assert (x is None) == (y is None)
                if x is not None:
                    np.testing.assert_array_equal(x.states, y.states)
            else:
                assert x == y, (key, f.name)


def test_a_staged_bc_of_one_stage_searches_as_the_weighted_bc() -> None:
    n = get_domain("complex").n_states * 3
    w = torch.rand(n, generator=torch.Generator().manual_seed(1))
    seeds = [5, 6, 7]
    _same(_run(StagedBC(w[None], [0]), seeds, 3), _run(WeightedBC("spirit", w), seeds, 3))


def test_a_staged_search_does_not_depend_on_the_batch() -> None:
    n = get_domain("complex").n_states * 3
    g = torch.Generator().manual_seed(2)
    bc = StagedBC(torch.rand(3, n, generator=g), [0, 200, 500])  # runs switch at different generations
    seeds = [5, 6, 7, 8]
    a = _run(bc, seeds, 4)
    _same(a, _run(bc, list(reversed(seeds)), 1))
    _same(a, _run(bc, seeds, 3))
    # and the stages matter: a different second stage gives another search
    other = StagedBC(torch.stack([bc.stages[0], bc.stages[0], bc.stages[0]]), [0, 200, 500])
    b = _run(other, seeds, 4)
    assert any(not np.array_equal(a[s].n_connections, b[s].n_connections) for s in seeds)


# ----------------------------------------------------------------------------- learners: known answers


def _i_s():
    x = np.array([[0.0, 0.0, 1.0], [0.5, 0.0, 0.0], [1.0, 2.0, 0.0], [3.0, 0.0, 1.0], [2.0, 2.0, 2.0]])
    y = np.array([0, 0, 1, 1, 1])
    return x, y


def _scaled(w):
    return w / w.max()


@pytest.mark.parametrize("n_stages", [2, 3, 5])
def test_the_schedule_goes_from_i2s_to_xs(n_stages: int) -> None:
    x, y = _i_s()
    est = make_learner("schedule", lam=2.0, switch_evals=4000, n_stages=n_stages).fit(x, y)
    wi = _scaled(I2S(lam=2.0).fit(x, y).weights_)
    wx = _scaled(XS(lam=2.0).fit(x, y).weights_)
    np.testing.assert_array_equal(est.stage_weights_[0], wi)
    np.testing.assert_array_equal(est.stage_weights_[-1], wx)
    for k in range(n_stages):
        a = k / (n_stages - 1)
        np.testing.assert_allclose(est.stage_weights_[k], (1 - a) * wi + a * wx, rtol=1e-15)
    assert est.stage_starts_.tolist() == [k * 4000 // (n_stages - 1) for k in range(n_stages)]
    assert est.stage(3999) == n_stages - 2 and est.stage(4000) == n_stages - 1
    # I2S by hand: mean(I) = (0.25, 0, 0.5); w = mean over S of (s − mean I)²
    np.testing.assert_allclose(
        I2S(lam=2.0).fit(x, y).weights_,
        np.mean((x[2:] - np.array([0.25, 0.0, 0.5])) ** 2, axis=0),
        rtol=1e-15,
    )


def test_schedule_settings_are_checked() -> None:
    with pytest.raises(UsageError, match="switch_evals"):
        make_learner("schedule", switch_evals=2, n_stages=5)
    with pytest.raises(UsageError):
        make_learner("schedule", n_stages=1)


def _lineages():
    """Two lineages of 3 behaviours (clocks 0, 10, 20) and one of 2, over 2 features."""
    rows = [
        ([0, 0], 0, 1),
        ([1, 0], 10, 1),
        ([1, 1], 20, 1),
        ([0, 0], 0, 2),
        ([3, 0], 10, 2),
        ([3, 2], 20, 2),
        ([5, 5], 0, 3),
        ([9, 9], 10, 3),
    ]
    x = np.array([r[0] for r in rows], float)
    return x, np.array([r[1] for r in rows]), np.array([r[2] for r in rows])


def test_anchor_rows_round_half_up_in_integers() -> None:
    assert anchor_rows(2, 2) == [0, 1, 2]
    assert anchor_rows(10, 3) == [0, 3, 7, 10]  # 3.33 -> 3, 6.67 -> 7
    assert anchor_rows(3, 2) == [0, 2, 3]  # 1.5 -> 2
    assert anchor_rows(5, 1) == [0, 5]


@pytest.mark.parametrize("lam, w0, w1", [(1.0, [2, 0], [1, 1.5]), (2.0, [5, 0], [1, 2.5])])
def test_stepping_stones_on_hand_made_lineages(lam, w0, w1) -> None:
    x, clock, groups = _lineages()
    est = make_learner("stepping", lam=lam, n_stages=2, toward="next").fit(x, clock, groups)
    # stage 0: centre mean(a0) = (0, 0); next stones (1, 0), (3, 0). stage 1: centre (2, 0); next (1, 1), (3, 2)
    np.testing.assert_allclose(est.stage_weights_, np.array([w0, w1], float), rtol=1e-15)
    assert est.stage_starts_.tolist() == [0, 10]
    assert (est.n_lineages_, est.n_short_) == (2, 1)  # the 2-behaviour lineage is shorter than K


def test_stepping_stones_toward_the_success() -> None:
    x, clock, groups = _lineages()
    est = make_learner("stepping", lam=1.0, n_stages=2, toward="success").fit(x, clock, groups)
    # stage 0: centre (0, 0), successes (1, 1), (3, 2); stage 1 (the last) is the same as toward="next"
    np.testing.assert_allclose(est.stage_weights_, np.array([[2, 1.5], [1, 1.5]]), rtol=1e-15)
    assert est.stage_labels_ == ["stones 0→2 of 2", "stones 1→2 of 2"]
    with pytest.raises(UsageError):
        make_learner("stepping", toward="elsewhere")


def test_one_stepping_stage_is_i2s_from_the_generation_0_ancestors() -> None:
    x, clock, groups = _lineages()
    est = make_learner("stepping", lam=8.0, n_stages=1).fit(x, clock, groups)
    first, last = [0, 3, 6], [2, 5, 7]
    ref = I2S(lam=8.0).fit(np.concatenate([x[first], x[last]]), np.array([0, 0, 0, 1, 1, 1])).weights_
    np.testing.assert_array_equal(est.stage_weights_[0], ref)


def test_stepping_needs_groups_and_ordered_lineages() -> None:
    x, clock, groups = _lineages()
    with pytest.raises(ValueError, match="groups"):
        make_learner("stepping").fit(x, clock)
    with pytest.raises(ValueError, match="increasing clock"):
        make_learner("stepping").fit(x, clock[::-1].copy(), groups)
    with pytest.raises(ValueError, match="nothing to learn"):
        make_learner("stepping", n_stages=5).fit(x, clock, groups)


@pytest.mark.parametrize("name", ["schedule", "stepping"])
def test_staged_learners_round_trip_through_safetensors(name, tmp_path) -> None:
    if name == "schedule":
        est = make_learner(name, lam=2.0, switch_evals=300, n_stages=3).fit(*_i_s())
    else:
        x, clock, groups = _lineages()
        est = make_learner(name, lam=2.0, n_stages=2).fit(x, clock, groups)
    save_learner(est, tmp_path / "bc.safetensors")
    back = load_learner(tmp_path / "bc.safetensors")
    np.testing.assert_array_equal(back.stage_weights_, est.stage_weights_)
    np.testing.assert_array_equal(back.stage_starts_, est.stage_starts_)
    assert back.stage_labels_ == est.stage_labels_ and back.fit_summary() == est.fit_summary()
    bc = back.to_bc()
    assert isinstance(bc, StagedBC) and list(bc.starts) == est.stage_starts_.tolist()
    torch.testing.assert_close(bc.stages.max(1).values, torch.ones(bc.n_stages))
    np.testing.assert_array_equal(back.transform(np.ones((1, est.n_features_in_)), stage=1)[0], est.stage_weights_[1])
    with open(tmp_path / "bc.safetensors", "rb") as f:
        assert b"pickle" not in f.read(200)


def test_the_staged_learners_log_their_stages_to_tensorboard(tmp_path) -> None:
    est = make_learner("schedule", switch_evals=100)
    est.set_params(log_dir=str(tmp_path / "tb"))
    est.fit(*_i_s())
    assert any(p.name.startswith("events.out.tfevents") for p in (tmp_path / "tb").iterdir())


# ----------------------------------------------------------------------------- end to end


def run(script: str, *args: str, cwd: Path) -> subprocess.CompletedProcess:
    cmd = [sys.executable, *([str(ROOT / script)] if script.endswith(".py") else ["-m", script]), *args]
    env = {**os.environ, "PYTHONPATH": str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    r = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=900, env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    return r


TRAIN = ["--source", "complex", "--runs", "6", "--batch-runs", "2", "--learners", "i2s,schedule,stepping", "--quiet"]
FILES = ("runs.csv", "dataset.npz", "bcs/i2s.safetensors", "bcs/schedule.safetensors", "bcs/stepping.safetensors")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    work = tmp_path_factory.mktemp("staged")
    run("train.py", *TRAIN, "--workers", "1", "--out", "t1", cwd=work)
    return work


def test_train_records_lineages_and_fits_the_staged_learners(trained) -> None:
    out = trained / "t1"
    z = np.load(out / "dataset.npz", allow_pickle=False)
    assert '"version": 2' in str(z["header"]) and len(z["lineage_evals"]) > 0
    s = json.loads((out / "summary.json").read_text())
    assert s["learners"]["stepping"]["n_lineages"] + s["learners"]["stepping"]["n_short"] == s["successful_runs"]
    assert (out / "figure_stepping.png").stat().st_size > 0 and (out / "figure_schedule.png").stat().st_size > 0
    assert any((out / "tb" / "stepping").iterdir())


def test_train_with_two_workers_and_resumed_writes_the_same_files(trained) -> None:
    run("train.py", *TRAIN, "--workers", "2", "--out", "t2", cwd=trained)
    a = TRAIN[: TRAIN.index("--runs") + 1] + ["3"] + TRAIN[TRAIN.index("--runs") + 2 :]
    run("train.py", *a, "--workers", "1", "--out", "t3", cwd=trained)
    run("train.py", "--out", "t3", "--resume", "--runs", "6", "--workers", "2", "--quiet", cwd=trained)
    for other in ("t2", "t3"):
        for f in FILES:
            assert (trained / "t1" / f).read_bytes() == (trained / other / f).read_bytes(), (other, f)


def test_default_trainings_record_no_lineages(tmp_path) -> None:
    from torchbc.experiment.settings import LearnerSettings, TrainConfig
    from torchbc.experiment.train import records_lineages

    assert not records_lineages(TrainConfig())
    assert records_lineages(TrainConfig(learners=LearnerSettings(names=("i2s", "stepping"))))


def test_evaluate_runs_the_staged_methods(trained) -> None:
    args = ["--target", "complex", "--bcs", "t1", "--methods", "ns_spirit_schedule,ns_spirit_stepping"]
    args += ["--tasks", "2", "--max-evals", "600", "--quiet", "--workers", "1"]
    run("evaluate.py", *args, "--out", "e1", cwd=trained)
    rows = (trained / "e1" / "per_task.csv").read_text().splitlines()
    assert len(rows) == 1 + 2 * 2 and "ns_spirit_stepping" in rows[-1]


def test_the_beyond_runner_is_one_resumable_command(trained) -> None:
    args = ["run", "--targets", "complex", "--tasks", "2", "--train-runs", "4", "--max-evals", "500"]
    args += ["--out", "hh", "--quiet", "--workers", "1"]
    r = run("torchbc", "beyond", *args, cwd=trained)
    assert "ns_spirit_stepping" in r.stdout and "ns_spirit_schedule" in r.stdout
    per_task = (trained / "hh" / "complex" / "per_task.csv").read_bytes()
    r = run("torchbc", "beyond", *args, cwd=trained)  # finished: nothing is redone
    assert (trained / "hh" / "complex" / "per_task.csv").read_bytes() == per_task
    args[args.index("--tasks") + 1] = "3"
    run("torchbc", "beyond", *args, cwd=trained)  # more tasks extend the evaluation
    assert len((trained / "hh" / "complex" / "per_task.csv").read_text().splitlines()) == 1 + 3 * 4
    by_budget = (trained / "hh" / "by_budget.md").read_text()
    assert "| ≤ 500 |" in by_budget and by_budget.count("| complex |") == 4  # the full budget; a row per method


def test_train_through_ray_writes_the_same_lineages(trained) -> None:
    pytest.importorskip("ray", reason="Ray is not installed (pip install 'torchbc[ray]')")
    sys.path.insert(0, str(ROOT / "tests"))
    from ray_cluster import LoopbackCluster

    cluster = LoopbackCluster(cpus=2)
    try:
        cmd = [sys.executable, str(ROOT / "train.py"), *TRAIN, "--out", "t_ray", "--ray", cluster.address]
        r = subprocess.run(cmd, cwd=trained, env=cluster.env, capture_output=True, text=True, timeout=900)
        assert r.returncode == 0, r.stderr[-3000:]
    finally:
        cluster.stop()
    assert "Ray cluster" in json.loads((trained / "t_ray" / "summary.json").read_text())["ran_on"]
    for f in FILES:
        assert (trained / "t1" / f).read_bytes() == (trained / "t_ray" / f).read_bytes(), f


def test_the_head_to_head_tests_pair_the_tasks_and_holm_correct_across_targets(tmp_path) -> None:
    from torchbc.analysis.beyond import head_to_head, markdown

    def write(folder: Path, solved: dict) -> None:
        folder.mkdir()
        lines = ["method,task_seed,solved,evaluations"]
        for m, v in solved.items():
            lines += [f"{m},{1000 + i},{int(s)},{500 if s else 1000}" for i, s in enumerate(v)]
        (folder / "per_task.csv").write_text("\n".join(lines) + "\n")

    a = [1] * 10 + [0] * 10
    write(tmp_path / "complex", {"ns_spirit": a, "ns_spirit_i2s": a, "ns_spirit_stepping": [1] * 20})
    write(
        tmp_path / "forest",
        {"ns_spirit": a, "ns_spirit_i2s@s1": [0] * 20, "ns_spirit_stepping@s1": [1] * 20},
    )
    rows = head_to_head({"complex": str(tmp_path / "complex"), "forest": str(tmp_path / "forest")})
    got = {(r.target, r.method, r.reference): r for r in rows}
    r = got[("complex", "ns_spirit_stepping", "ns_spirit_i2s")]
    assert (r.tasks, r.only_method, r.only_reference, r.solved) == (20, 10, 0, 1.0)
    f = got[("forest", "ns_spirit_stepping@s1", "ns_spirit_i2s@s1")]  # the same source's I2S
    assert (f.only_method, f.only_reference) == (20, 0)
    assert f.p_value < r.p_value and f.p_holm == pytest.approx(2 * f.p_value) and r.p_holm == pytest.approx(r.p_value)
    assert got[("forest", "ns_spirit_stepping@s1", "ns_spirit")].only_method == 10
    assert "| complex | ns_spirit_stepping | ns_spirit_i2s | 20 |" in markdown(rows)


def test_by_budget_counts_the_tasks_solved_within_each_budget(tmp_path) -> None:
    from torchbc.analysis.beyond import by_budget

    (tmp_path / "t").mkdir()
    rows = ["method,task_seed,solved,evaluations"]
    rows += [f"ns_spirit_i2s,{t},1,{e}" for t, e in ((1, 100), (2, 1000), (3, 10000), (4, 10000))]
    rows += [f"ns_spirit_stepping,{t},{int(e < 10000)},{e}" for t, e in ((4, 100), (3, 100), (2, 100), (1, 10000))]
    (tmp_path / "t" / "per_task.csv").write_text("\n".join(rows) + "\n")
    lines = by_budget({"t": str(tmp_path / "t")}, (99, 100, 1000, 10000)).splitlines()
    assert lines[2] == "| t | ns_spirit_i2s | 0.0 | 25.0 | 50.0 | 100.0 |"
    # tasks in seed order whatever the row order; an unsolved run never counts; the difference is paired
    # (within 100: 3 tasks only stepping solves, 1 only I2S: exact binomial p = 2 · 5/16)
    assert lines[3] == (
        "| t | ns_spirit_stepping | 0.0 (+0.0, p = 1) | 75.0 (+50.0, p = 0.62) | "
        "75.0 (+25.0, p = 1) | 75.0 (-25.0, p = 1) |"
    )
