"""The Gymnasium extra (torchbc.envs): API conformance, equivalence with torchbc's simulator, errors.

- `MazeEnv` passes Gymnasium's `check_env` (closed and forest domains) with no warning;
- for the same task and actions it visits exactly the poses and sensor states of
  `rollout` in a `World` and of tests/reference_sim.py (hypothesis, several domains);
- `MazeVectorEnv` returns what `SyncVectorEnv` of `MazeEnv`s returns, step by step,
  autoresets and partial resets included, with NumPy or torch output;
- `BCInfo`'s `info["bc"]` equals the BC torchbc computes from `rollout`'s episode;
- bad input gives a `UsageError` naming the value and what is allowed.
"""

from __future__ import annotations

import sys
import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

import reference_sim as ref  # noqa: E402
import torch  # noqa: E402
from cli_helpers import ROOT  # noqa: E402
from gymnasium.utils.env_checker import check_env  # noqa: E402
from gymnasium.vector import AutoresetMode  # noqa: E402
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

import torchbc.envs as envs  # noqa: E402
from torchbc.core.bcs import ActionHistoryBC, XyBC, spirit_vectors  # noqa: E402
from torchbc.core.rollout import rollout  # noqa: E402
from torchbc.core.sim import World  # noqa: E402
from torchbc.envs import ENV_ID, BCInfo, MazeEnv, MazeVectorEnv  # noqa: E402
from torchbc.envs.tasks import TaskCache  # noqa: E402
from torchbc.errors import UsageError  # noqa: E402
from torchbc.experiment.tasks import TRAIN  # noqa: E402
from torchbc.maze import Domain, get_domain  # noqa: E402
from torchbc.sensors import FRONT, TREE_BIT0  # noqa: E402

# 3x3 boxes without internal walls: random actions reach the goal often, so episodes terminate.
TINY = Domain("gym_tiny", size=3, n_walls=0)
TINY_OPEN_FOREST = Domain("gym_tiny_open_forest", size=3, n_walls=0, open=True, forest=True)


def replay_policy(actions: torch.Tensor):
    """A rollout policy playing `actions[agent, t]` at step t (rollout asks once a step)."""
    t = [0]

    def policy(states: torch.Tensor, agents: torch.Tensor) -> torch.Tensor:
        a = actions[agents, t[0]]
        t[0] += 1
        return a

    return policy


def play(env, task_seed: int, actions: list[int]):
    """Run `actions` from a reset on `task_seed` until the episode ends: the (x, y, heading, state) before each action,
    the final info, and the step results."""
    _, info = env.reset(seed=0, options={"task_seed": task_seed})
    before, results = [], []
    for a in actions:
        before.append((info["x"], info["y"], info["heading"], info["state"]))
        obs, r, term, trunc, info = env.step(a)
        results.append((obs, r, term, trunc))
        if term or trunc:
            break
    return before, info, results


def assert_same(a, b, what: str = "") -> None:
    """Equal values, dtypes and dict keys (recursively), as SyncVectorEnv would return them."""
    if isinstance(a, dict):
        assert a.keys() == b.keys(), (what, sorted(a), sorted(b))
        for k in a:
            assert_same(a[k], b[k], f"{what}.{k}")
        return
    if isinstance(a, tuple):
        assert isinstance(b, tuple) and len(a) == len(b), what
        for i, (x, y) in enumerate(zip(a, b)):
            assert_same(x, y, f"{what}[{i}]")
        return
    a, b = np.asarray(a), np.asarray(b)
    assert a.dtype == b.dtype, (what, a.dtype, b.dtype)
    np.testing.assert_array_equal(a, b, err_msg=what)


# ----------------------------------------------------------------- the single env


@pytest.mark.parametrize("domain", ["complex", "simple_forest"])
def test_check_env_passes_without_warnings(domain: str) -> None:
    env = gym.make(ENV_ID, domain=domain)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any Gymnasium checker warning fails the test
        check_env(env.unwrapped)
    assert env.observation_space == gym.spaces.MultiBinary(get_domain(domain).n_sensors)
    assert env.action_space == gym.spaces.Discrete(3)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    domain=st.sampled_from(["simple", "complex", "simple_forest", TINY, TINY_OPEN_FOREST]),
    task_seed=st.integers(0, 10**6),
    actions=st.lists(st.integers(0, 2), min_size=1, max_size=60),
)
def test_same_poses_and_states_as_rollout_and_reference(domain, task_seed: int, actions: list[int]) -> None:
    max_steps = 60
    env = MazeEnv(domain, max_steps=max_steps)
    before, info, results = play(env, task_seed, actions + [2] * (max_steps - len(actions)))
    maze = get_domain(domain).task(task_seed, max_steps=max_steps)
    oracle = ref.run_episode(maze, lambda t, s: actions[t] if t < len(actions) else 2, max_steps)
    assert [(x, y, h, s) for x, y, h, s, _ in oracle.steps] == before
    assert (info["x"], info["y"], info["heading"]) == (*oracle.final, oracle.final_heading)
    assert results[-1][2] == oracle.success and results[-1][1] == float(oracle.success)
    assert info["fitness"] == pytest.approx(ref.fitness(maze, oracle), abs=0)

    padded = torch.tensor([actions + [2] * (max_steps - len(actions))], dtype=torch.int64)
    ep = rollout(World.from_mazes([maze]), torch.zeros(1, dtype=torch.int64), replay_policy(padded), max_steps)
    n = int(ep.length[0])
    assert ep.states[0, :n].tolist() == [s for *_, s in before]
    assert ep.final_xy[0].tolist() == [info["x"], info["y"]] and int(ep.final_heading[0]) == info["heading"]
    assert bool(ep.success[0]) == results[-1][2] and results[-1][3] == (not ep.success[0] and n == max_steps)
    # The observation is the state's bits, bit 0 first, and `info["state"]` is that integer.
    for obs, *_ in results:
        assert obs.dtype == np.int8 and obs.shape == (maze.n_sensors,)
    assert int(sum(int(b) << i for i, b in enumerate(results[-1][0]))) == info["state"]


@pytest.mark.parametrize(("domain", "task_seed"), [("simple_open_forest", 4), ("complex_open_forest", 0)])
def test_open_forest_walk_blocked_by_trees_like_rollout(domain: str, task_seed: int) -> None:
    """A forward-heavy 200-step walk leaves the box and runs into trees: the same steps as rollout and the oracle."""
    maze = get_domain(domain).task(task_seed)
    actions = np.random.default_rng(task_seed).choice([0, 1, 2, 2, 2, 2], 200).tolist()
    before, info, _ = play(MazeEnv(domain), task_seed, actions)
    tree_ahead = 1 << (TREE_BIT0 + FRONT)
    bumps = sum(1 for (*_, s), a in zip(before, actions) if a == 2 and s & tree_ahead)
    assert bumps >= 3  # the walk does test blocking by trees
    oracle = ref.run_episode(maze, lambda t, s: actions[t], 200)
    assert [(x, y, h, s) for x, y, h, s, _ in oracle.steps] == before
    ep = rollout(World.from_mazes([maze]), torch.zeros(1, dtype=torch.int64), replay_policy(torch.tensor([actions])))
    assert ep.states[0, : len(before)].tolist() == [s for *_, s in before]
    assert ep.final_xy[0].tolist() == [info["x"], info["y"]]


def test_terminates_on_the_goal_with_reward_one() -> None:
    env = MazeEnv(TINY, max_steps=50)
    # From (0, 0) facing north to the goal (2, 2): forward twice, turn right, forward twice.
    _, info, results = play(env, 7, [2, 2, 1, 2, 2])
    assert [r[1:] for r in results] == [(0.0, False, False)] * 4 + [(1.0, True, False)]
    assert (info["x"], info["y"], info["fitness"]) == (2, 2, 0.0)
    assert results[-1][0][6:10].tolist() == [0, 0, 0, 0]  # no goal slice fires on the goal
    with pytest.raises(UsageError, match="episode has ended"):
        env.step(2)


def test_truncates_after_max_steps_and_reports_fitness() -> None:
    env = gym.make(ENV_ID, domain="complex", max_steps=7)
    env.reset(seed=1)
    results = [env.step(0) for _ in range(7)]  # turning on the start cell
    assert [r[2:4] for r in results] == [(False, False)] * 6 + [(False, True)]
    info = results[-1][4]
    assert (info["x"], info["y"], info["heading"]) == (0, 0, 1)
    assert info["fitness"] == -float(np.hypot(19, 19))  # torchbc's fitness: minus the distance to the goal
    assert all(r[4]["fitness"] == info["fitness"] for r in results)  # on every step: the cell's, so far


def test_fitness_is_there_when_gymnasiums_own_time_limit_truncates() -> None:
    env = gym.make(ENV_ID, domain="simple", max_episode_steps=5)
    _, start = env.reset(seed=3)
    out = [env.step(2) for _ in range(5)]  # forward: the agent may move
    assert out[-1][3] and not out[-1][2] and all(not r[3] for r in out[:-1])  # TimeLimit's truncation
    maze = env.unwrapped.maze
    x, y = out[-1][4]["x"], out[-1][4]["y"]
    assert out[-1][4]["fitness"] == -float(np.hypot(x - maze.goal[0], y - maze.goal[1]))


def test_task_seed_option_and_seeded_draws() -> None:
    env = MazeEnv("complex")
    _, info = env.reset(options={"task_seed": 1234})
    want = get_domain("complex").task(1234)
    assert info["task_seed"] == 1234 and env.maze.goal == want.goal
    assert np.array_equal(env.maze.box, want.box) and env.maze.attempt == want.attempt
    # Without the option, the task seed comes from np_random: reproducible by reset(seed=...), in the training range.
    drawn = [env.reset(seed=s)[1]["task_seed"] for s in (5, 6, 5)]
    assert drawn[0] == drawn[2] != drawn[1] and all(d in TRAIN.seeds(0, len(TRAIN)) for d in drawn)
    pool_env = MazeEnv("simple", task_seeds=[11, 12, 13])
    assert {pool_env.reset(seed=s)[1]["task_seed"] for s in range(30)} == {11, 12, 13}


def test_render_modes() -> None:
    env = gym.make(ENV_ID, domain="simple_open_forest", render_mode="rgb_array")
    env.reset(seed=3)
    for a in (2, 2, 1, 2):
        env.step(a)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3 and frame.std() > 0
    text = MazeEnv("simple", render_mode="ansi")
    text.reset(options={"task_seed": 0})
    text.step(2)
    out = text.render()
    lines = out.splitlines()
    assert "simple task 0, step 1/200" in lines[0] and len(lines) == 1 + 22
    assert lines[-3][1] == "^" and lines[-2][1] == "o" and lines[2][-2] == "G"  # agent at (0, 1), start, goal
    assert MazeEnv("simple").render() is None


# ----------------------------------------------------------------- the vector env


def make_pair(n: int, **kwargs):
    vec = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point", **kwargs)
    sync = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="sync", **kwargs)
    return vec, sync


@pytest.mark.parametrize(
    ("domain", "max_steps", "steps"),
    [(TINY, 12, 150), ("complex", 25, 60), ("simple_forest", 20, 50), (TINY_OPEN_FOREST, 15, 60)],
)
def test_vector_env_equals_sync_vector_env(domain, max_steps: int, steps: int) -> None:
    vec, sync = make_pair(5, domain=domain, max_steps=max_steps)
    assert isinstance(vec.unwrapped, MazeVectorEnv) and vec.metadata["autoreset_mode"] == AutoresetMode.NEXT_STEP
    assert vec.observation_space == sync.observation_space and vec.action_space == sync.action_space
    assert_same(vec.reset(seed=9), sync.reset(seed=9), "reset")
    rng = np.random.default_rng(0)
    ended = 0
    for t in range(steps):
        a = rng.integers(0, 3, 5)
        out_v, out_s = vec.step(a), sync.step(a)
        assert_same(out_v, out_s, f"step {t}")
        ended += int((out_v[2] | out_v[3]).sum())
        if t == steps // 2:  # the same task for all, then a partial reset
            opts = {"task_seed": 77}
            assert_same(vec.reset(seed=3, options=opts), sync.reset(seed=3, options=dict(opts)), "task reset")
            mask = np.array([True, False, True, False, False])
            out_v = vec.reset(options={"reset_mask": mask.copy()})
            assert_same(out_v, sync.reset(options={"reset_mask": mask.copy()}), "partial reset")
    assert ended >= 5  # autoresets happened


def test_vector_env_terminations_across_autoresets() -> None:
    vec, sync = make_pair(8, domain=TINY, max_steps=30)
    vec.reset(seed=1), sync.reset(seed=1)
    rng = np.random.default_rng(1)
    terms = 0
    for t in range(120):
        a = rng.integers(0, 3, 8)
        out_v = vec.step(a)
        assert_same(out_v, sync.step(a), f"step {t}")
        terms += int(out_v[2].sum())
        assert set(out_v[1][out_v[2]]) <= {1.0} and not out_v[1][~out_v[2]].any()
    assert terms >= 5


def test_vector_env_torch_output_and_per_env_task_seeds() -> None:
    kw = dict(domain="simple", max_steps=20)
    v_np = MazeVectorEnv(4, **kw)
    v_t = MazeVectorEnv(4, output="torch", **kw)
    opts = {"task_seed": [5, 6, 7, 5]}
    o_np, i_np = v_np.reset(seed=0, options=opts)
    o_t, i_t = v_t.reset(seed=0, options=opts)
    assert i_np["task_seed"].tolist() == [5, 6, 7, 5] and isinstance(o_t, torch.Tensor)
    rng = np.random.default_rng(2)
    for _ in range(45):
        a = rng.integers(0, 3, 4)
        out_np = v_np.step(a)
        out_t = v_t.step(torch.from_numpy(a))
        assert all(isinstance(x, torch.Tensor) for x in out_t[:4])
        for x, y in zip(out_np[:4], out_t[:4]):
            np.testing.assert_array_equal(x, y.numpy())
        assert out_np[4].keys() == out_t[4].keys()
        for k in out_np[4]:
            np.testing.assert_array_equal(out_np[4][k], out_t[4][k].numpy())
    frames = v_np.render()
    assert frames is None
    texts = MazeVectorEnv(2, domain="simple", render_mode="ansi")
    texts.reset(seed=0)
    assert len(texts.render()) == 2 and all("step 0/200" in f for f in texts.render())


# ----------------------------------------------------------------- BCInfo


@pytest.mark.parametrize(("domain", "task_seed", "bc"), [("complex", 3, "spirit"), (TINY, 7, "spirit")])
def test_bc_info_equals_the_bc_of_the_rollout(domain, task_seed: int, bc: str) -> None:
    max_steps = 200
    env = BCInfo(gym.make(ENV_ID, domain=domain, max_steps=max_steps), bc=bc)
    actions = np.random.default_rng(task_seed).integers(0, 3, max_steps)
    env.reset(options={"task_seed": task_seed})
    steps = 0
    for a in actions:
        _, _, term, trunc, info = env.step(int(a))
        steps += 1
        if term or trunc:
            break
        assert "bc" not in info
    maze = get_domain(domain).task(task_seed)
    ep = rollout(
        World.from_mazes([maze]),
        torch.zeros(1, dtype=torch.int64),
        replay_policy(torch.from_numpy(actions)[None]),
        max_steps,
    )
    n_states = 1 << maze.n_sensors
    assert int(ep.length[0]) == steps and bool(ep.success[0]) == term
    np.testing.assert_array_equal(info["bc"], spirit_vectors(ep.states, ep.actions, n_states)[0].numpy())
    last = env.last_episode
    assert torch.equal(last.states, ep.states) and torch.equal(last.actions, ep.actions)
    assert torch.equal(XyBC().features(last, None, 1), XyBC().features(ep, None, 1))
    assert torch.equal(ActionHistoryBC().features(last, None, 1), ActionHistoryBC().features(ep, None, 1))
    if domain is TINY:
        assert term  # this seed's random walk reaches the goal: the terminated case is covered


def test_bc_info_other_bcs_and_callables() -> None:
    for bc, size in (("xy", 2), ("action_history", 9)):
        env = BCInfo(MazeEnv("simple", max_steps=9), bc=bc)
        env.reset(seed=0)
        for _ in range(9):
            *_, info = env.step(2)
        assert info["bc"].shape == (size,) and info["bc"].dtype == np.float32
    env = BCInfo(MazeEnv("simple", max_steps=3), bc=lambda ep: ep.length.float())
    env.reset(seed=0)
    *_, info = env.step(0)
    *_, info = env.step(0)
    *_, info = env.step(0)
    assert info["bc"].tolist() == [3.0]


# ----------------------------------------------------------------- registration, import, cache


def test_registered_and_made_by_module_prefix_without_an_import() -> None:
    spec = gym.spec(ENV_ID)
    assert spec.entry_point == "torchbc.envs.maze_env:MazeEnv"
    assert spec.vector_entry_point == "torchbc.envs.vector:MazeVectorEnv"
    envs.register_envs()  # idempotent
    # As in a fresh interpreter: no registration and torchbc.envs not imported yet.
    del gym.registry[ENV_ID]
    saved = sys.modules.pop("torchbc.envs")
    try:
        env = gym.make("torchbc.envs:torchbc/Maze-v0", domain="simple")
        assert ENV_ID in gym.registry and "torchbc.envs" in sys.modules
        assert env.reset(seed=0)[1]["task_seed"] == MazeEnv("simple").reset(seed=0)[1]["task_seed"]
    finally:
        sys.modules["torchbc.envs"] = saved


def test_the_core_never_imports_gymnasium() -> None:
    """Only torchbc/envs may import gymnasium, so torchbc works without the extra."""
    offenders = [
        str(p.relative_to(ROOT))
        for p in (ROOT / "torchbc").rglob("*.py")
        if "envs" not in p.relative_to(ROOT / "torchbc").parts[:1]
        and any(
            line.lstrip().startswith(("import gymnasium", "from gymnasium"))
            for line in p.read_text(encoding="utf-8").splitlines()
        )
    ]
    assert offenders == []


def test_task_cache_is_bounded() -> None:
    cache = TaskCache(max_bytes=3 * 8_000)
    d = get_domain("simple")
    for s in range(6):
        cache.get(d, s, 200)
    assert 1 <= len(cache) <= 3 and cache.misses == 6
    cache.get(d, 5, 200)
    assert cache.hits == 1


# ----------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    ("make", "match"),
    [
        (lambda: MazeEnv("nope"), r"unknown domain 'nope'; known: simple, complex"),
        (lambda: gym.make(ENV_ID, domain="nope"), r"unknown domain 'nope'"),
        (lambda: gym.make(ENV_ID), r"domain= is required, e.g. .*; known: simple, complex"),
        (lambda: MazeVectorEnv(2), r"domain= is required"),
        (lambda: MazeEnv(domain=3), r"domain must be a domain name or a Domain, got 3"),
        (lambda: MazeEnv("simple", render_mode="human"), r"unknown render_mode 'human'; known: rgb_array, ansi"),
        (lambda: MazeEnv("simple", max_steps=0), r"max_steps=0 is out of range; allowed: 1 to 1000"),
        (lambda: MazeEnv("simple", task_seeds=[]), r"task_seeds is empty"),
        (lambda: MazeEnv("simple", task_seeds=[3, -1]), r"task_seeds entry=-1 is out of range"),
        (lambda: MazeVectorEnv(0, domain="simple"), r"num_envs=0 is out of range"),
        (lambda: MazeVectorEnv(2, domain="simple", output="jax"), r"unknown output 'jax'; known: numpy, torch"),
        (lambda: MazeVectorEnv(2, domain="nope"), r"unknown domain 'nope'"),
    ],
)
def test_bad_construction(make, match: str) -> None:
    with pytest.raises(UsageError, match=match):
        make()


def test_bad_render_mode_through_make() -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # gymnasium warns first that the mode is not declared
        with pytest.raises(UsageError, match=r"unknown render_mode 'rgb'; known: rgb_array, ansi"):
            gym.make(ENV_ID, domain="simple", render_mode="rgb")


@pytest.mark.parametrize(
    ("options", "match"),
    [
        ({"task_seed": -1}, r"task_seed=-1 is out of range; allowed: 0 to 9223372036854775807"),
        ({"task_seed": "7"}, r"task_seed must be an integer in 0 to \d+, got '7'"),
        ({"task_seed": 1.5}, r"got 1.5"),
        ({"task_seed": True}, r"got True"),
        ({"maze": 3}, r"unknown reset option 'maze'; known: task_seed"),
    ],
)
def test_bad_reset_options(options: dict, match: str) -> None:
    with pytest.raises(UsageError, match=match):
        MazeEnv("simple").reset(options=options)
    with pytest.raises(UsageError, match=match.replace("known: task_seed", "known: task_seed, reset_mask")):
        MazeVectorEnv(2, domain="simple").reset(options=options)


def test_bad_steps() -> None:
    env = MazeEnv("simple")
    with pytest.raises(UsageError, match="before reset"):
        env.step(0)
    env.reset(seed=0)
    for bad in (3, -1, 1.0, "2", None):
        with pytest.raises(UsageError, match=r"action must be 0 \(left\), 1 \(right\) or 2 \(forward\), got"):
            env.step(bad)
    env.step(np.int64(2))
    vec = MazeVectorEnv(3, domain="simple")
    with pytest.raises(UsageError, match="before reset"):
        vec.step(np.zeros(3, dtype=np.int64))
    vec.reset(seed=0)
    for bad in (np.array([0, 1]), np.array([0, 1, 3]), np.array([0.0, 1.0, 2.0]), torch.tensor([0, 1, 5])):
        with pytest.raises(UsageError, match=r"actions must be 3 integers, each 0 \(left\), 1 \(right\) or 2"):
            vec.step(bad)
    with pytest.raises(UsageError, match="reset_mask"):
        vec.reset(options={"reset_mask": np.zeros(3, dtype=bool)})
    with pytest.raises(UsageError, match=r"must be one task seed or 3, got 2"):
        vec.reset(options={"task_seed": [1, 2]})
    with pytest.raises(UsageError, match=r"seed must be None, an int or a list of 3 seeds"):
        vec.reset(seed=[1, 2])
    with pytest.raises(UsageError, match=r"BCInfo wraps a torchbc MazeEnv"):
        BCInfo(gym.make("CartPole-v1"))
    with pytest.raises(UsageError, match=r"unknown episode BC 'nope'; known: spirit, xy, action_history"):
        BCInfo(MazeEnv("simple"), bc="nope")
