"""The pyribs integration (torchbc.ribs): controller, measures, archives, refit, the example."""

from __future__ import annotations

import contextlib
import importlib.util
import io
import os

import numpy as np
import pytest
import torch

pytest.importorskip("ribs")

from cli_helpers import ROOT  # noqa: E402

from torchbc.core.bcs import WeightedBC  # noqa: E402
from torchbc.errors import UsageError  # noqa: E402
from torchbc.learners import load_learner  # noqa: E402
from torchbc.ribs import (  # noqa: E402
    AutoencoderCode,
    FeedForwardController,
    MazeTask,
    ProjectedSpirit,
    calibrate_threshold,
    cvt_archive,
    es_emitters,
    measure_ranges,
    novelty_archive,
    refit,
    run,
    scheduler,
)


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    """Batches of 36 controllers: one torch thread is fastest, and much faster on a busy machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


BCS = os.path.join(ROOT, "results", "paper", "train_complex", "bcs")  # the committed BC set
TEST_TASK = 1_000_000  # the first test task of simple: not solved in the first few hundred evaluations


@pytest.fixture(scope="module")
def learned() -> dict:
    return {n: load_learner(os.path.join(BCS, f"{n}.safetensors")) for n in ("i2s", "autoencoder")}


def _novelty_search(task: MazeTask, max_evals: int, seed: int = 0, **kw):
    archive = novelty_archive(task, calibrate_threshold(task, seed=seed), seed=seed)
    sched = scheduler(archive, es_emitters(archive, seed=seed))
    return archive, run(sched, task, max_evals, **kw)


def _direct_scores(sol: np.ndarray, n_sensors: int, hidden: int, state: int) -> np.ndarray:
    """The controller's action scores in one state, written out from its docstring."""
    x = np.array([(state >> i) & 1 for i in range(n_sensors)], dtype=np.float64)
    if hidden == 0:
        w, b = sol[: 3 * n_sensors].reshape(3, n_sensors), sol[3 * n_sensors :]
        return w @ x + b
    o = 0
    w1 = sol[o : o + hidden * n_sensors].reshape(hidden, n_sensors)
    o += hidden * n_sensors
    b1 = sol[o : o + hidden]
    o += hidden
    w2 = sol[o : o + 3 * hidden].reshape(3, hidden)
    o += 3 * hidden
    b2 = sol[o : o + 3]
    return w2 @ np.tanh(w1 @ x + b1) + b2


@pytest.mark.parametrize("n_sensors,hidden", [(10, 8), (10, 0), (16, 4)])
def test_controller_table_equals_direct_per_state_computation(n_sensors: int, hidden: int) -> None:
    ctl = FeedForwardController(n_sensors, hidden)
    want_n = (n_sensors + 1) * 3 if hidden == 0 else (n_sensors + 1) * hidden + (hidden + 1) * 3
    assert ctl.n_params == want_n
    sols = np.random.default_rng(1).normal(0, 2, size=(3, ctl.n_params))
    table = ctl.table(sols).numpy()
    assert table.shape == (3, 1 << n_sensors) and table.dtype == np.int8
    states = range(1 << n_sensors) if n_sensors == 10 else np.random.default_rng(2).integers(0, 1 << 16, 300)
    for i, sol in enumerate(sols):
        for s in states:
            assert table[i, s] == int(np.argmax(_direct_scores(sol, n_sensors, hidden, int(s))))
    # only some columns (what MazeTask computes: the states its maze can produce); the others are 0
    cols = np.unique(np.asarray(list(states))[:50])
    part = ctl.table(sols, torch.from_numpy(cols)).numpy()
    assert np.array_equal(part[:, cols], table[:, cols])
    assert not np.delete(part, cols, axis=1).any()


def test_episodes_follow_the_table_and_objective_is_fitness() -> None:
    task = MazeTask.from_domain("simple", TEST_TASK)
    sols = np.random.default_rng(0).normal(size=(20, task.n_params))
    ev = task.evaluate(sols)
    table = task.controller.table(sols).numpy()
    st, ac = ev.episodes.states.numpy(), ev.episodes.actions.numpy()
    real = st >= 0
    rows = np.nonzero(real)[0]
    assert (ac[real] == table[rows, st[real]]).all()
    assert np.array_equal(ev.objective, ev.episodes.fitness(task.world).numpy().astype(np.float64))
    assert ev.measures.shape == (20, 32) and ev.spirit.shape == (20, task.spirit_dim)


def test_bad_input_is_a_usage_error(learned: dict) -> None:
    task = MazeTask.from_domain("simple", TEST_TASK)
    with pytest.raises(UsageError, match=r"\[B, 115\]"):
        task.evaluate(np.zeros((4, 7)))
    with pytest.raises(UsageError, match="finite"):
        task.evaluate(np.full((1, 115), np.nan))
    with pytest.raises(UsageError, match="unknown measures 'nope'"):
        MazeTask.from_domain("simple", TEST_TASK, measures="nope")
    with pytest.raises(UsageError, match="forest"):
        MazeTask.from_domain("simple_forest", 0, measures=learned["autoencoder"])
    archive, _ = _novelty_search(task, 36)
    with pytest.raises(UsageError, match="cannot be refitted"):
        refit(archive, task)
    with pytest.raises(UsageError, match="not fitted"):
        MazeTask.from_domain("simple", TEST_TASK, measures=AutoencoderCode()).evaluate(np.zeros((2, 115)))


def test_projection_approximates_weighted_spirit_distance(learned: dict) -> None:
    task = MazeTask.from_domain("simple", TEST_TASK)
    sols = np.random.default_rng(3).normal(size=(60, task.n_params))
    ev = task.evaluate(sols)
    # weighted: projecting w ⊙ SPIRIT (the weighted BC's own features) with the unweighted projection
    weighted = ProjectedSpirit(weights=learned["i2s"])
    wbc = learned["i2s"].to_bc()
    assert isinstance(wbc, WeightedBC)
    wf = wbc.features(ev.episodes, wbc.context(task.world, torch.zeros(1, dtype=torch.int64)), 1)[0]
    plain = ProjectedSpirit().local_matrix(task.ctx)
    got = weighted.from_spirit(ev.spirit, task.ctx)
    assert torch.allclose(got, wf.to(torch.float64) @ plain, atol=1e-6)
    # Johnson–Lindenstrauss: projected distances are the SPIRIT distances up to a factor around 1
    true = torch.cdist(torch.from_numpy(ev.spirit).double(), torch.from_numpy(ev.spirit).double())
    proj = torch.cdist(torch.from_numpy(ev.measures), torch.from_numpy(ev.measures))
    nz = true > 1e-9
    ratio = (proj[nz] / true[nz]).median()
    assert 0.8 < float(ratio) < 1.2
    assert bool((proj[~nz] < 1e-6).all())  # identical behaviours stay identical


def test_autoencoder_code_equals_the_learned_bc(learned: dict) -> None:
    task = MazeTask.from_domain("simple", TEST_TASK, measures=learned["autoencoder"])
    assert task.measure_dim == 8
    ev = task.evaluate(np.random.default_rng(4).normal(size=(40, task.n_params)))
    bc = learned["autoencoder"].to_bc()
    want = bc.features(ev.episodes, bc.context(task.world, torch.zeros(1, dtype=torch.int64)), 1)[0]
    assert np.allclose(ev.measures, want.double().numpy(), atol=1e-5)


def test_tiny_novelty_search_archive_grows_and_is_deterministic() -> None:
    sizes: list[int] = []
    logs, datas = [], []
    for _ in range(2):
        sizes.clear()
        task = MazeTask.from_domain("simple", TEST_TASK)
        archive, log = _novelty_search(task, 36 * 6, on_iteration=lambda i, ev, lg: sizes.append(lg.archive_size))
        logs.append(log)
        datas.append(archive.data())
    assert sizes == sorted(sizes) and sizes[-1] > sizes[0] > 0
    assert logs[0] == logs[1] and logs[0].evaluations == 216 and logs[0].iterations == 6
    for f in ("solution", "objective", "measures", "spirit"):
        assert np.array_equal(datas[0][f], datas[1][f])


def _check_reembedded(archive, task: MazeTask, exact: bool = True) -> None:
    """The archive's measures are the task's map of its stored SPIRIT field.

    Exact for a ProximityArchive (refit adds the batch it computed); otherwise up
    to float32 rounding, as the encoder's matrix product may round a row
    differently in a batch of another size.
    """
    data = archive.data()
    want = task.measure_map.from_spirit(data["spirit"], task.ctx).numpy()
    assert np.array_equal(data["measures"], want) if exact else np.allclose(data["measures"], want, atol=1e-6)


def test_refit_reembeds_every_archive_entry() -> None:
    task = MazeTask.from_domain("simple", TEST_TASK, measures=AutoencoderCode(epochs=5, hidden=(16,)))
    task.fit_measures(np.random.default_rng(5).normal(size=(100, task.n_params)))
    archive, log = _novelty_search(task, 36 * 5)
    before = archive.data()
    thr = float(archive.novelty_threshold)
    report = refit(archive, task)
    after = archive.data()
    assert report.entries_before == report.entries_after == len(archive) == len(before["index"]) > 36
    for f in ("solution", "objective", "spirit"):  # the same entries, in the same order
        assert np.array_equal(after[f], before[f])
    assert not np.allclose(after["measures"], before["measures"])
    _check_reembedded(archive, task)
    assert report.scale == pytest.approx(report.knn_after / report.knn_before)
    assert float(archive.novelty_threshold) == pytest.approx(thr * report.scale)
    # refitting inside the loop keeps the search going on the re-embedded archive
    log2 = run(scheduler(archive, es_emitters(archive, seed=1)), task, 36 * 4, refit_every=2)
    assert len(log2.refits) == 2 and all(r.entries_before == r.entries_after for r in log2.refits)
    _check_reembedded(archive, task)


def test_refit_on_a_cvt_archive_keeps_one_entry_per_cell(learned: dict) -> None:
    task = MazeTask.from_domain("simple", TEST_TASK, measures=AutoencoderCode(learned["autoencoder"], epochs=5))
    sample = task.evaluate(np.random.default_rng(6).normal(size=(100, task.n_params)))
    archive = cvt_archive(task, measure_ranges(sample.measures), cells=32, samples=2000)
    run(scheduler(archive, es_emitters(archive, ranker="2imp")), task, 36 * 4)
    n = len(archive)
    report = refit(archive, task)
    assert report.entries_before == n and 0 < report.entries_after <= n and report.threshold_after is None
    _check_reembedded(archive, task, exact=False)


def test_learned_bc_beats_random_measures(learned: dict) -> None:
    """The same 6 test tasks, budget, emitters and seeds; only the measures differ.

    Settings are the package defaults, fixed before this test was first run;
    score: (tasks solved, mean best objective), compared lexicographically.
    """
    scores = {}
    for name, measures in (("learned", learned["autoencoder"]), ("random", "random")):
        logs = [
            _novelty_search(MazeTask.from_domain("simple", s, measures=measures), 2000)[1]
            for s in range(TEST_TASK, TEST_TASK + 6)
        ]
        scores[name] = (sum(g.solved for g in logs), float(np.mean([g.best_objective for g in logs])))
    assert scores["learned"] > scores["random"], scores


def _example():
    spec = importlib.util.spec_from_file_location("ribs_novelty", os.path.join(ROOT, "examples", "ribs_novelty.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_example_runs_tiny() -> None:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert _example().main(["--tasks", "1", "--max-evals", "72", "--bcs", os.path.dirname(BCS)]) == 0
    lines = out.getvalue().splitlines()
    assert len(lines) == 6 and all("archive" in line and "simple#1000000" in line for line in lines)
    names = [line.split()[1] for line in lines]
    assert names == ["ns_spirit", "ns_spirit_i2s", "ns_autoencoder", "ribs:autoencoder_online", "ribs:random",
                     "ribs:map_elites"]  # fmt: skip
    from torchbc.experiment.methods import method_names

    assert set(names[:3]) <= set(method_names())  # the names torchbc evaluate --methods takes


@pytest.mark.parametrize(
    "argv,needle",
    [
        (["--tasks", "0"], "--tasks=0 is out of range"),
        (["--max-evals", "-5"], "--max-evals=-5 is out of range"),
        (["--methods", "ns_i2s"], "unknown method 'ns_i2s'; known: fitness"),
        (["--methods", "fitness"], "not a novelty-search method here"),
        (["--methods", "ns_spirit_seen_goals"], "has no learned seen_goals"),
        (["--domain", "simple_forest"], "16 sensors"),
        (["--bcs", "nowhere"], "--bcs 'nowhere' is not a folder"),
        (["--first-task", "999999", "--tasks", "2"], "go past the test range"),
    ],
)
def test_example_bad_input_is_one_line(capsys, argv, needle) -> None:
    bcs = [] if "--bcs" in argv else ["--bcs", os.path.dirname(BCS)]
    assert _example().main([*argv, *bcs]) == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.splitlines()) == 1 and err.startswith("error: ") and needle in err, err
