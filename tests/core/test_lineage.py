"""Lineages (docs/beyond.md): the tracker on hand-made selections, the search's lineages against a reference
built from every generation, bounded memory, no effect on any result, batch independence, and dataset.npz."""

from __future__ import annotations

import os
from dataclasses import fields

import numpy as np
import pytest
from cli_helpers import ROOT

from torchbc.core.lineage import LineageTracker
from torchbc.core.run import Job, run_jobs
from torchbc.core.search import SearchConfig
from torchbc.errors import UsageError
from torchbc.experiment.tasks import TRAIN
from torchbc.learners.dataset import FORMAT_VERSION, LINEAGE_VERSION, BehaviourSet
from torchbc.learners.lineage import LineageSet

CFG = SearchConfig(pop_size=20, n_parents=5, children_per_parent=4, max_evals=3000)
SEEDS = list(TRAIN.seeds(0, 8))


def _beh(v: int, steps: int = 3) -> tuple[np.ndarray, np.ndarray]:
    return np.full((1, steps), v, np.int32), np.full((1, steps), v % 3, np.int8)


# ----------------------------------------------------------------------------- the tracker


def test_tracker_keeps_the_chain_of_each_parent_and_prunes_dead_lineages() -> None:
    t = LineageTracker()
    # generation 0 (clock 0): parents with behaviours 0, 1, 2
    t.advance(0, None, np.array([[0], [1], [2]], np.int32), np.zeros((3, 1), np.int8))
    assert t.n_nodes == 3
    # generation 1 (clock 10): all three new parents descend from slot 1 (behaviour 1); 0 and 2 die out
    t.advance(10, np.array([1, 1, 1]), np.array([[10], [11], [12]], np.int32), np.zeros((3, 1), np.int8))
    assert t.n_nodes == 4  # 10, 11, 12 and their common parent 1
    # generation 2: from slots 0, 0, 2 (behaviours 10, 10, 12); 11 dies
    t.advance(20, np.array([0, 0, 2]), np.array([[20], [21], [22]], np.int32), np.zeros((3, 1), np.int8))
    assert t.n_nodes == 6  # 20 21 22, 10 12, 1
    lin = t.ancestors(2)  # the child of the parent in slot 2 (behaviour 22)
    assert lin.states[:, 0].tolist() == [1, 12, 22] and lin.evals.tolist() == [0, 10, 20]
    assert t.ancestors(0).states[:, 0].tolist() == [1, 10, 20]
    assert t.peak == 6


def test_a_success_in_generation_0_has_an_empty_lineage() -> None:
    lin = LineageTracker().ancestors(0)
    assert len(lin) == 0 and lin.states.shape[0] == 0


def test_the_tracker_keeps_at_most_n_parents_nodes_per_generation() -> None:
    rng = np.random.default_rng(0)
    t, n = LineageTracker(), 5
    for g in range(40):
        slots = None if g == 0 else rng.integers(0, n, n)
        t.advance(g, slots, np.zeros((n, 2), np.int32), np.zeros((n, 2), np.int8))
        assert t.n_nodes <= n * (g + 1)
        # every node kept is an ancestor of a live parent (nothing dead is kept)
        alive = set()
        for node in t.live:
            while node >= 0 and node not in alive:
                alive.add(node)
                node = t._parent[node]
        assert alive == set(t._data)


# ----------------------------------------------------------------------------- the search


def _search(seeds, slots, lineages=True, observe=None):
    jobs = [Job(s, "ns", s) for s in seeds]
    return run_jobs(
        "complex", jobs, {"ns": ("novelty", "spirit")}, slots, CFG, seed=3, lineages=lineages, observe=observe
    )


@pytest.fixture(scope="module")
def traced():
    """Every generation's behaviours and selections of a few runs, and their results with lineages."""
    seen: dict = {}

    def observe(gen) -> None:
        p = gen.search.config.pop_size
        for j, key in enumerate(gen.keys):
            st = gen.episodes.states[j * p : (j + 1) * p].numpy().copy()
            seen.setdefault(key, []).append((st, gen.search.parents[j].numpy().copy()))

    return _search(SEEDS, 4, observe=observe), seen


def test_lineages_are_the_parent_chains_of_the_successful_individuals(traced) -> None:
    results, seen = traced
    p, cpp = CFG.pop_size, CFG.children_per_parent
    checked = 0
    for key, r in results.items():
        if not r.solved:
            assert r.lineage is None
            continue
        g, i = divmod(r.evaluations - 1, p)
        gens = seen[key]
        np.testing.assert_array_equal(gens[g][0][i], r.success.states)
        idx, chain = i, []
        for h in range(g - 1, -1, -1):
            idx = int(gens[h][1][idx // cpp])  # the parent: selection slot idx // cpp of generation h
            chain.append(gens[h][0][idx])
        chain.reverse()
        assert len(r.lineage) == g and r.lineage.evals.tolist() == [h * p for h in range(g)]
        if g:
            np.testing.assert_array_equal(r.lineage.states, np.stack(chain))
            checked += 1
    assert checked >= 2, "too few runs with a lineage to check"


def test_recording_lineages_changes_no_result(traced) -> None:
    with_lin, _ = traced
    without = _search(SEEDS, 4, lineages=False)
    for key, r in without.items():
        s = with_lin[key]
        for f in fields(r):
            if f.name in ("lineage", "ancestors_peak"):
                continue
            a, b = getattr(r, f.name), getattr(s, f.name)
            if isinstance(a, np.ndarray):
                np.testing.assert_array_equal(a, b)
            elif f.name in ("first", "success") and a is not None:
                np.testing.assert_array_equal(a.states, b.states)
                np.testing.assert_array_equal(a.actions, b.actions)
            else:
                assert a == b, f.name
        assert r.lineage is None and r.ancestors_peak == 0


def test_lineages_do_not_depend_on_the_batch(traced) -> None:
    a, _ = traced
    b = _search(list(reversed(SEEDS)), 3)
    for key in SEEDS:
        assert a[key].ancestors_peak == b[key].ancestors_peak
        if a[key].solved:
            np.testing.assert_array_equal(a[key].lineage.states, b[key].lineage.states)
            np.testing.assert_array_equal(a[key].lineage.actions, b[key].lineage.actions)
            np.testing.assert_array_equal(a[key].lineage.evals, b[key].lineage.evals)


def test_the_ancestors_kept_stay_within_the_bound(traced) -> None:
    results, _ = traced
    for r in results.values():
        gens = -(-r.evaluations // CFG.pop_size)
        assert 0 < r.ancestors_peak <= CFG.n_parents * gens


# ----------------------------------------------------------------------------- dataset.npz


def _with_lineages(traced) -> BehaviourSet:
    results, _ = traced
    return BehaviourSet.from_runs("complex", [results[s] for s in SEEDS])


def test_a_dataset_with_lineages_round_trips(traced, tmp_path) -> None:
    data = _with_lineages(traced)
    assert data.lineages is not None and len(data.lineages) > 0
    data.save(tmp_path / "d.npz")
    z = np.load(tmp_path / "d.npz", allow_pickle=False)
    assert '"version": 2' in str(z["header"])
    back = BehaviourSet.load(tmp_path / "d.npz")
    for k, v in data.lineages.arrays().items():
        np.testing.assert_array_equal(getattr(back.lineages, k.removeprefix("lineage_")), v)
    for k in ("states", "actions", "success", "task_seed"):
        np.testing.assert_array_equal(getattr(back, k), getattr(data, k))
    assert LINEAGE_VERSION == FORMAT_VERSION + 1


def test_a_dataset_without_lineages_is_written_as_before(tmp_path) -> None:
    old = ROOT / "tests" / "golden" / "files" / "train_complex" / "dataset.npz"
    data = BehaviourSet.load(old)
    assert data.lineages is None
    data.save(tmp_path / "d.npz")
    assert (tmp_path / "d.npz").read_bytes() == old.read_bytes()


@pytest.mark.parametrize("path", ["results/train_complex/dataset.npz", "results/paper_v2/train_complex/dataset.npz"])
def test_the_committed_datasets_still_load(path) -> None:
    if not os.path.isfile(ROOT / path):
        pytest.skip(f"{path} is not in this checkout")
    data = BehaviourSet.load(ROOT / path)
    assert data.lineages is None and data.n_success > 0


def test_take_and_concat_keep_the_lineages_of_the_runs_kept(traced) -> None:
    data = _with_lineages(traced)
    solved = [int(s) for s in data.task_seed[data.success]]
    keep = np.isin(data.task_seed, solved[:2])
    part = data.take(keep)
    assert sorted(part.lineages.runs.tolist()) == solved[:2]
    rest = data.take(~keep)
    both = BehaviourSet.concat("complex", [part, rest])
    assert sorted(both.lineages.runs.tolist()) == sorted(solved)
    assert len(both.lineages) == len(data.lineages)
    # mixing a part without lineages gives none rather than lineages for some runs only
    bare = BehaviourSet(rest.domain, rest.states, rest.actions, rest.success, rest.task_seed)
    assert BehaviourSet.concat("complex", [part, bare]).lineages is None


def test_lineages_that_do_not_match_the_s_rows_are_refused(traced) -> None:
    data = _with_lineages(traced)
    lin = data.lineages
    m = np.isin(lin.task_seed, lin.runs[1:])
    wrong = LineageSet(lin.runs[1:], lin.task_seed[m], lin.evals[m], lin.states[m], lin.actions[m])
    with pytest.raises(UsageError, match="cover exactly"):
        BehaviourSet(data.domain, data.states, data.actions, data.success, data.task_seed, wrong)


def test_progress_checkpoints_keep_the_lineages(traced, tmp_path) -> None:
    from torchbc.experiment.settings import TrainConfig
    from torchbc.experiment.train import Progress, checkpoint

    results, _ = traced
    cfg = TrainConfig(source="complex", runs=len(SEEDS))
    prog = Progress(cfg)
    prog.add([results[s] for s in SEEDS[4:]])  # shards finishing out of order
    prog.add([results[s] for s in SEEDS[:4]])
    ck = checkpoint(cfg, str(tmp_path))
    prog.save(ck)
    back = Progress.load(ck, cfg).behaviours()
    ref = BehaviourSet.from_runs("complex", [results[s] for s in sorted(SEEDS)])
    for k, v in ref.lineages.arrays().items():
        np.testing.assert_array_equal(back.lineages.arrays()[k], v)
