"""Gymnasium vector env throughput: torchbc's native `MazeVectorEnv` against `SyncVectorEnv` of `MazeEnv`s.

Both are made by `gymnasium.make_vec("torchbc/Maze-v0", ...)` with the same
arguments (`vectorization_mode="vector_entry_point"` and `"sync"`), reset with
the same seed and stepped with the same uniformly random actions, side by side
in this one process; steps/s counts sub-env steps (num_envs per call), only the
`step` calls are timed, and the runs are checked to return the same data.

Two settings:

- **pool** (the headline): tasks drawn from `--tasks` training seeds whose
  tables are built first (`torchbc.envs.preload`, timed apart), like RL on a
  fixed set of levels; resets then cost a table copy.
- **fresh**: the default `task_seeds` (a million training seeds) with the
  task cache emptied before each run, so every episode builds a new maze;
  maze generation (milliseconds per `complex` maze) then dominates both.

Each setting is repeated `--repeats` times, the two envs alternating, and the
best rate of each is kept (this machine is shared with other work).

    python benchmarks/gym_vector.py [--domain complex] [--num-envs 256] [--steps 1000] [--tasks 500]

Last line: gym_vector steps_per_s vector=<pool> sync=<pool> ratio=<vector/sync>
"""

from __future__ import annotations

import argparse
import time

import gymnasium as gym
import numpy as np
import torch

import torchbc.envs
from torchbc.envs import ENV_ID, TASK_CACHE
from torchbc.maze import get_domain


def run(env, actions: np.ndarray, seed: int) -> tuple[float, float, tuple]:
    """(steps/s of wall-clock time, steps/s of process CPU time, a checksum of everything returned)."""
    env.reset(seed=seed)
    wall = cpu = 0.0
    obs_sum = reward_sum = terms = truncs = state_sum = 0
    for a in actions:
        c0, t0 = time.process_time(), time.perf_counter()
        obs, reward, term, trunc, info = env.step(a)
        wall += time.perf_counter() - t0
        cpu += time.process_time() - c0
        obs_sum += int(obs.sum())
        reward_sum += float(reward.sum())
        terms += int(term.sum())
        truncs += int(trunc.sum())
        state_sum += int(info["state"].sum())
    n = actions.size
    return n / wall, n / max(cpu, 1e-9), (obs_sum, reward_sum, terms, truncs, state_sum)


def compare(label: str, kwargs: dict, actions: np.ndarray, repeats: int, seed: int, fresh: bool) -> tuple:
    n = actions.shape[1]
    vec = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="vector_entry_point", **kwargs)
    sync = gym.make_vec(ENV_ID, num_envs=n, vectorization_mode="sync", **kwargs)
    best = {"vector": (0.0, 0.0), "sync": (0.0, 0.0)}
    sums = {}
    for _ in range(repeats):
        for name, env in (("vector", vec), ("sync", sync)):
            if fresh:
                TASK_CACHE.clear()
            wall, cpu, check = run(env, actions, seed)
            if check != sums.setdefault("first", check):
                raise SystemExit(f"{label}: {name} returned other data ({check}) than the first run ({sums['first']})")
            best[name] = (max(best[name][0], wall), max(best[name][1], cpu))
    (vw, vc), (sw, sc) = best["vector"], best["sync"]
    print(
        f"{label:<6} vector {vw:>12,.0f} steps/s ({vc:>12,.0f} per CPU s)   sync {sw:>10,.0f} steps/s "
        f"({sc:>10,.0f} per CPU s)   ratio {vw / sw:6.1f}x (CPU {vc / sc:.1f}x)   "
        f"terminated {sums['first'][2]}, truncated {sums['first'][3]}"
    )
    return vw, sw


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--domain", default="complex")
    p.add_argument("--num-envs", type=int, default=256)
    p.add_argument("--steps", type=int, default=1000, help="timed vector steps per run (pool setting)")
    p.add_argument("--fresh-steps", type=int, default=300, help="timed vector steps of the fresh setting (0: skip)")
    p.add_argument("--tasks", type=int, default=500, help="task seeds in the pool setting")
    p.add_argument("--max-steps", type=int, default=200)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    domain = get_domain(args.domain)
    rng = np.random.default_rng(args.seed)
    print(
        f"gymnasium {gym.__version__}, torch {torch.__version__}, {args.threads} thread(s); domain {domain.name}, "
        f"{args.num_envs} envs, max_steps {args.max_steps}, NEXT_STEP autoreset, uniformly random actions"
    )

    pool = range(args.tasks)
    t0 = time.perf_counter()
    torchbc.envs.preload(domain, pool, args.max_steps)
    print(f"preload: {args.tasks} tasks' tables built in {time.perf_counter() - t0:.1f} s (not timed below)")
    actions = rng.integers(0, 3, (args.steps, args.num_envs))
    kwargs = dict(domain=domain.name, max_steps=args.max_steps, task_seeds=pool)
    vw, sw = compare("pool", kwargs, actions, args.repeats, args.seed, fresh=False)
    if args.fresh_steps:
        fresh = rng.integers(0, 3, (args.fresh_steps, args.num_envs))
        compare("fresh", dict(domain=domain.name, max_steps=args.max_steps), fresh, 1, args.seed, fresh=True)
    print(f"gym_vector steps_per_s vector={vw:.0f} sync={sw:.0f} ratio={vw / sw:.1f}")


if __name__ == "__main__":
    main()
