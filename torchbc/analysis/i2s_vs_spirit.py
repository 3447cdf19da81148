"""Why does novelty search with the I2S-weighted SPIRIT BC perform like plain SPIRIT?

`torchbc analyze i2s-vs-spirit` (torchbc.cli.analyze) runs `study` and writes its
report (JSON, and Markdown beside it). Three measurements:

1. Selection overlap on the same populations. A novelty search is driven with one
   BC (SPIRIT, or I2S λ = 8) on test tasks of the target; at every generation the
   same population and the same archive are scored under every probe BC (SPIRIT,
   I2S λ = 8 / 1 / 10, `i2s_shuffled` -- the λ = 8 weight values permuted over
   the same non-zero features, a control with I2S's concentration but none of its
   S-specific structure -- and the final cell `xy` as a calibration of "a
   different BC"), and we record |top25_driver ∩ top25_probe| / 25 (chance: 0.25), the
   Spearman correlation of the novelty scores and the Pearson correlation of the
   population's pairwise distances. The archive keeps raw SPIRIT features (and
   xy), so every probe sees the same members; the driver's scores are exactly
   those of `run_search` (tests/analysis/test_i2s_vs_spirit.py checks that the instrumented
   search gives the same results). Also where the population's SPIRIT variance
   lies: on features I2S gives weight 0, on I2S's 50 strongest.
2. What I2S up-weights, from the learned weights and the dataset they came from:
   the strongest features decoded, the weight share of the top 20/50/200, how
   often I and S behaviours visit each strong feature, the distinct states an I
   and an S behaviour visit, and how close mean(I) is to 1/3 (the value of an
   unvisited state) -- i.e. whether the weights are S's alone.
3. λ: the same overlaps for I2S refitted with λ = 1 and λ = 10 on the same data.

The searches use the DNN the learned BCs were trained with (read from the source
folder's config.toml by the command line), unless told otherwise.
"""

from __future__ import annotations

import os
import time
from dataclasses import asdict, replace

import numpy as np
import torch
from scipy.stats import rankdata

from torchbc.analysis.features import decode_feature
from torchbc.core.bcs import SpiritBC
from torchbc.core.controllers import DNNConfig
from torchbc.core.distance import pairwise_euclidean
from torchbc.core.novelty import knn_novelty
from torchbc.core.policy import DNNPolicy
from torchbc.core.rollout import rollout
from torchbc.core.scorers import Scorer
from torchbc.core.search import Search, SearchConfig, select_parents
from torchbc.core.sim import World
from torchbc.learners import load_learner, make_learner
from torchbc.learners.dataset import BehaviourSet
from torchbc.learners.weights import mean_abs_pow_deviation
from torchbc.maze import get_domain
from torchbc.rng import run_seed
from torchbc.sensors import ACTION_NAMES, LOCAL_NAMES, N_ACTIONS

EARLY = range(0, 6)  # generations 0-5; "later" is everything after


# ----------------------------------------------------------------------------- probes


class ProbeScorer(Scorer):
    """Novelty under several BCs of one population and one archive; selection uses the driver's.

    Features told to the search are raw SPIRIT (local layout, D columns) followed by
    the final cell (2 columns). A SPIRIT-based probe m sees `W_m ⊙ spirit`
    (W_m: [R, D], the weights in each run's local layout); the probe "xy" sees the
    last two columns. Records one row per (run, generation, probe).
    """

    name = "probe"
    needs_bc = True

    def __init__(self, weights: dict[str, torch.Tensor], driver: str, keys: list[int]) -> None:
        self.weights = weights  # probe name -> [R, D] (spirit: ones); "xy" has none
        self.driver = driver
        self.keys = list(keys)
        self.gen = 0
        self.rows: list[dict] = []
        self.var_rows: list[dict] = []
        self.top50_threshold = float("inf")

    def keep(self, idx: list[int]) -> None:
        """Runs at positions `idx` go on (the others ended)."""
        t = torch.tensor(idx, dtype=torch.int64)
        self.weights = {m: w[t] for m, w in self.weights.items()}
        self.keys = [self.keys[j] for j in idx]

    def _view(self, m: str, x: torch.Tensor) -> torch.Tensor:
        d = next(iter(self.weights.values())).shape[1]
        return x[..., d:] if m == "xy" else x[..., :d] * self.weights[m][:, None, :]

    def score(self, fitness, features, archive, distance, k):
        n_runs = features.shape[0]
        probes = [*self.weights, "xy"]
        nov, dist = {}, {}
        for m in probes:
            pop = self._view(m, features)
            nov[m] = knn_novelty(pop, self._view(m, archive.features), archive.size, k, pairwise_euclidean)
            dist[m] = pairwise_euclidean(pop, pop)  # [R, P, P]
        top = {m: select_parents(s, 25) for m, s in nov.items()}
        self._variance_shares(features)
        p = features.shape[1]
        iu = torch.triu_indices(p, p, 1)
        for r in range(n_runs):
            a = set(top[self.driver][r].tolist())
            sd = nov[self.driver][r].numpy().astype(np.float64)
            dd = dist[self.driver][r][iu[0], iu[1]].numpy().astype(np.float64)
            for m in probes:
                if m == self.driver:
                    continue
                sm = nov[m][r].numpy().astype(np.float64)
                dm = dist[m][r][iu[0], iu[1]].numpy().astype(np.float64)
                self.rows.append(
                    {
                        "task": self.keys[r],
                        "gen": self.gen,
                        "probe": m,
                        "overlap": len(a & set(top[m][r].tolist())) / 25,
                        "spearman": _corr(rankdata(sd), rankdata(sm)),
                        "dist_pearson": _corr(dd, dm),
                        "archive": int(archive.size[r]),
                        "distinct": int(torch.unique(features[r], dim=0).shape[0]),
                    }
                )
        return nov[self.driver]

    def _variance_shares(self, features: torch.Tensor) -> None:
        """Where the population's SPIRIT variance lies, relative to the I2S weights (λ = 8).

        The sum of squared pairwise distances is P · Σ_k var_k, so the share of a
        feature group in it is its share of the summed per-feature variance.
        """
        if "i2s" not in self.weights:
            return
        d = self.weights["i2s"].shape[1]
        w = self.weights["i2s"]  # scaled to max 1
        var = features[..., :d].to(torch.float64).var(1, unbiased=False)  # [R, D]
        wvar = var * w.to(torch.float64) ** 2
        zero = w == 0
        top50 = w >= self.top50_threshold
        for r in range(features.shape[0]):
            tot, wtot = float(var[r].sum()), float(wvar[r].sum())
            self.var_rows.append(
                {
                    "task": self.keys[r],
                    "gen": self.gen,
                    "spirit_var_on_w0": float(var[r][zero[r]].sum()) / tot if tot > 0 else float("nan"),
                    "spirit_var_on_top50": float(var[r][top50[r]].sum()) / tot if tot > 0 else float("nan"),
                    "i2s_var_on_top50": float(wvar[r][top50[r]].sum()) / wtot if wtot > 0 else float("nan"),
                }
            )


def _corr(a: np.ndarray, b: np.ndarray) -> float:
    if a.std() == 0 or b.std() == 0:
        return float("nan")
    return float(np.corrcoef(a, b)[0, 1])


def drive(
    domain: str,
    seeds: list[int],
    learners: dict[str, object],
    driver: str,
    generations: int,
    dnn: DNNConfig,
    seed: int,
    mazes=None,
    max_evals: int = 10_000,
) -> tuple[list[dict], dict]:
    """Novelty search on `seeds` driven by `driver` ("spirit" or a key of `learners`) for `generations`.

    Returns the probe rows and {task seed: RunResult} of the runs that ended.
    """
    dom = get_domain(domain)
    cfg = SearchConfig(max_evals=max_evals)
    dnn = replace(dnn, n_sensors=dom.n_sensors)
    mazes = mazes if mazes is not None else dom.tasks(seeds, max_steps=cfg.max_steps)
    world = World.from_mazes(mazes)
    tasks = torch.arange(len(seeds), dtype=torch.int64)
    spirit = SpiritBC()
    ctx = spirit.context(world, tasks)
    weights = {"spirit": torch.ones(len(seeds), ctx.max_local * N_ACTIONS)}
    for name, est in learners.items():
        weights[name] = est.to_bc().context(world, tasks).weights.clone()
    scorer = ProbeScorer(weights, driver, seeds)
    if "i2s" in learners:
        w = np.sort(np.asarray(learners["i2s"].weights_))[::-1]
        scorer.top50_threshold = float(w[49] / w[0])
    search = Search(
        cfg, dnn, scorer, [run_seed(seed, s) for s in seeds], seeds, distance=pairwise_euclidean, device="cpu"
    )
    p = cfg.pop_size
    for gen in range(generations):
        if not search.n_runs:
            break
        genomes = search.ask()
        agent_task = tasks.repeat_interleave(p)
        episodes = rollout(world, agent_task, DNNPolicy(dnn, genomes, world, agent_task), cfg.max_steps)
        fitness = episodes.fitness(world).view(search.n_runs, p)
        feats = spirit.features(episodes, ctx, search.n_runs)
        xy = episodes.final_xy.to(torch.float32).view(search.n_runs, p, 2)
        scorer.gen = gen
        ended = search.tell(episodes, fitness, torch.cat([feats, xy], dim=2))
        if ended:
            keep = [j for j in range(search.n_runs) if j not in set(ended)]
            search.select(keep)
            scorer.keep(keep)
            idx = torch.tensor(keep, dtype=torch.int64)
            tasks, ctx = tasks[idx], ctx.select(idx)
    return scorer.rows + [dict(r, probe="variance") for r in scorer.var_rows], search.results


def summarise(rows: list[dict], generations: int) -> dict:
    """Per probe and generation bin: mean over tasks of the per-task means, ± SE over tasks."""
    bins = {"gen 0-5": lambda g: g in EARLY, f"gen 6-{generations - 1}": lambda g: g >= EARLY.stop}
    out = {}
    for probe in dict.fromkeys(r["probe"] for r in rows):
        out[probe] = {}
        for label, inside in bins.items():
            sel = [r for r in rows if r["probe"] == probe and inside(r["gen"])]
            if not sel:
                continue
            stat = {"n_samples": len(sel), "n_tasks": len({r["task"] for r in sel})}
            for key in [k for k in sel[0] if k not in ("task", "gen", "probe")]:
                per_task = {}
                for r in sel:
                    if np.isfinite(r[key]):
                        per_task.setdefault(r["task"], []).append(r[key])
                means = np.array([np.mean(v) for v in per_task.values()])
                se = float(means.std(ddof=1) / np.sqrt(len(means))) if len(means) > 1 else float("nan")
                stat[key] = {"mean": float(means.mean()) if len(means) else float("nan"), "se": se}
            out[probe][label] = stat
    return out


# ----------------------------------------------------------------------------- features


def state_name(state: int) -> str:
    f = decode_feature(state * N_ACTIONS, 10)
    walls = [n for n, b in zip(LOCAL_NAMES, f["walls"]) if b]
    return f"walls={'+'.join(walls) or 'none'} goal={f['goal']}"


def feature_study(data: BehaviourSet, learners: dict[str, object], n_top: int = 20) -> dict:
    """Part 2: the strongest I2S features and who visits them; the S-only reading of the weights."""
    x = data.spirit()  # CSR [N, D]: p - 1/3, only visited states stored
    s, i = data.success, ~data.success
    n_states = data.n_states
    # visits per behaviour and state, and per (state, action)
    st, ac = data.states.astype(np.int64), data.actions.astype(np.int64)
    valid = st >= 0
    rows = np.broadcast_to(np.arange(len(data))[:, None], st.shape)[valid]
    visit = np.zeros((len(data), n_states), dtype=bool)
    visit[rows, st[valid]] = True
    took = np.zeros((len(data), n_states * N_ACTIONS), dtype=bool)
    took[rows, st[valid] * N_ACTIONS + ac[valid]] = True
    distinct = visit.sum(1)
    mean_i = np.asarray(x[i].mean(axis=0)).reshape(-1) + 1 / 3
    mean_s = np.asarray(x[s].mean(axis=0)).reshape(-1) + 1 / 3
    out = {
        "n_I": int(i.sum()),
        "n_S": int(s.sum()),
        "distinct_states": {
            "I_mean": float(distinct[i].mean()),
            "I_median": float(np.median(distinct[i])),
            "S_mean": float(distinct[s].mean()),
            "S_median": float(np.median(distinct[s])),
        },
        "states_visited_by_any": {"I": int(visit[i].any(0).sum()), "S": int(visit[s].any(0).sum())},
    }
    visited_any = np.repeat(visit.any(0), N_ACTIONS)
    dev_i = np.abs(mean_i - 1 / 3)
    out["mean_I_minus_third"] = {
        "features_of_visited_states": int(visited_any.sum()),
        "mean_abs": float(dev_i[visited_any].mean()),
        "median_abs": float(np.median(dev_i[visited_any])),
        "frac_within_0.05": float((dev_i[visited_any] < 0.05).mean()),
    }
    per_lam = {}
    for name, est in learners.items():
        w = np.asarray(est.weights_, dtype=np.float64)
        order = np.argsort(-w, kind="stable")
        total = w.sum()
        lam = float(est.lam)
        # the same formula with mean(I) replaced by 1/3 everywhere: S alone
        w_s = mean_abs_pow_deviation(x[s], np.zeros(x.shape[1]), lam)
        order_s = np.argsort(-w_s, kind="stable")
        nz = w > 0
        entry = {
            "lam": lam,
            "nonzero": int(nz.sum()),
            "share_top20": float(w[order[:20]].sum() / total),
            "share_top50": float(w[order[:50]].sum() / total),
            "share_top200": float(w[order[:200]].sum() / total),
            "s_only": {
                "spearman_nonzero": _corr(rankdata(w[nz]), rankdata(w_s[nz])),
                "top20_overlap": len(set(order[:20]) & set(order_s[:20])),
                "top50_overlap": len(set(order[:50]) & set(order_s[:50])),
                "top200_overlap": len(set(order[:200]) & set(order_s[:200])),
            },
        }
        top = []
        for rank, k in enumerate(order[:n_top]):
            st_k, a_k = divmod(int(k), N_ACTIONS)
            vs, vi = visit[s, st_k], visit[i, st_k]
            top.append(
                {
                    "rank": rank + 1,
                    "feature": int(k),
                    "state": st_k,
                    "sensors": state_name(st_k),
                    "action": ACTION_NAMES[a_k],
                    "weight_share": float(w[k] / total),
                    "S_visit_state": float(vs.mean()),
                    "I_visit_state": float(vi.mean()),
                    "S_took_action": float(took[s, k].mean()),
                    "I_took_action": float(took[i, k].mean()),
                    "mean_S": float(mean_s[k]),
                    "mean_I": float(mean_i[k]),
                }
            )
        entry["top"] = top
        entry["top50_mean_visit"] = {
            "S": float(visit[s][:, order[:50] // N_ACTIONS].mean()),
            "I": float(visit[i][:, order[:50] // N_ACTIONS].mean()),
        }
        per_lam[name] = entry
    out["learners"] = per_lam
    return out


# ----------------------------------------------------------------------------- report


def fmt(stat: dict, key: str) -> str:
    v = stat[key]
    return f"{v['mean']:.3f}±{v['se']:.3f}"


def part1_table(summary: dict) -> list[str]:
    lines = [
        "| domain | driver | probe | gens | n (run·gen) | top-25 overlap | Spearman(novelty) | Pearson(distances) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for domain, per_driver in summary.items():
        for driver, per_probe in per_driver.items():
            for probe, per_bin in per_probe.items():
                if probe == "variance":
                    continue
                for label, st in per_bin.items():
                    lines.append(
                        f"| {domain} | {driver} | {probe} | {label} | {st['n_samples']} | {fmt(st, 'overlap')} | "
                        f"{fmt(st, 'spearman')} | {fmt(st, 'dist_pearson')} |"
                    )
    lines += [
        "",
        "Where the population's SPIRIT variance lies (share of Σ pairwise squared distance):",
        "",
        "| domain | driver | gens | SPIRIT var on I2S-weight-0 features | SPIRIT var on I2S top-50 | "
        "I2S-weighted var on top-50 | distinct behaviours / 100 | archive size |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for domain, per_driver in summary.items():
        for driver, per_probe in per_driver.items():
            probes = [p for p in per_probe if p != "variance"]
            for label, st in per_probe.get("variance", {}).items():
                other = per_probe[probes[0]][label]
                lines.append(
                    f"| {domain} | {driver} | {label} | {fmt(st, 'spirit_var_on_w0')} | "
                    f"{fmt(st, 'spirit_var_on_top50')} | {fmt(st, 'i2s_var_on_top50')} | "
                    f"{other['distinct']['mean']:.1f} | {other['archive']['mean']:.1f} |"
                )
    return lines


def part2_tables(feat: dict) -> list[str]:
    d = feat["distinct_states"]
    m = feat["mean_I_minus_third"]
    lines = [
        f"I = {feat['n_I']}, S = {feat['n_S']} behaviours. Distinct sensor states per behaviour: "
        f"I mean {d['I_mean']:.2f} (median {d['I_median']:.0f}), S mean {d['S_mean']:.2f} "
        f"(median {d['S_median']:.0f}). States visited by any I: {feat['states_visited_by_any']['I']}, "
        f"by any S: {feat['states_visited_by_any']['S']}.",
        "",
        f"|mean(I) − 1/3| over the {m['features_of_visited_states']} features of states visited in the data: "
        f"mean {m['mean_abs']:.4f}, median {m['median_abs']:.4f}, {100 * m['frac_within_0.05']:.1f} % below 0.05.",
        "",
        "| learner | λ | non-zero | top-20 share | top-50 share | top-200 share | "
        "S-only weights: Spearman | top-20/50/200 overlap | top-50 states visited by S / I |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name, e in feat["learners"].items():
        so = e["s_only"]
        lines.append(
            f"| {name} | {e['lam']:g} | {e['nonzero']} | {e['share_top20']:.3f} | {e['share_top50']:.3f} | "
            f"{e['share_top200']:.3f} | {so['spearman_nonzero']:.3f} | "
            f"{so['top20_overlap']}/20, {so['top50_overlap']}/50, {so['top200_overlap']}/200 | "
            f"{e['top50_mean_visit']['S']:.3f} / {e['top50_mean_visit']['I']:.3f} |"
        )
    e = feat["learners"]["i2s"]
    lines += [
        "",
        f"Top {len(e['top'])} features of I2S (λ = {e['lam']:g}):",
        "",
        "| # | state | sensors | action | weight share | S visit state | I visit state | "
        "S took action | I took action | mean S | mean I |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for t in e["top"]:
        lines.append(
            f"| {t['rank']} | {t['state']} | {t['sensors']} | {t['action']} | {t['weight_share']:.4f} | "
            f"{t['S_visit_state']:.3f} | {t['I_visit_state']:.3f} | {t['S_took_action']:.3f} | "
            f"{t['I_took_action']:.3f} | {t['mean_S']:.3f} | {t['mean_I']:.3f} |"
        )
    return lines


def study(
    source: str,
    seeds: list[int],
    domains: list[str],
    drivers: list[str],
    generations: int,
    dnn: DNNConfig,
    dnn_name: str,
    seed: int,
) -> tuple[dict, str]:
    """The three measurements with the learned BCs of train folder `source` on test task `seeds` of each of
    `domains`, every search driven by each of `drivers` for `generations` generations with `dnn` (called
    `dnn_name` in the report) and experiment seed `seed`. Returns (the JSON report, its Markdown text)."""
    t0 = time.perf_counter()
    data = BehaviourSet.load(os.path.join(source, "dataset.npz"))
    i2s = load_learner(os.path.join(source, "bcs", "i2s.safetensors"))
    x, y = data.spirit(), data.success.astype(int)
    learners = {"i2s": i2s}
    for lam in (1.0, 10.0):
        learners[f"i2s_lam{lam:g}"] = make_learner("i2s", lam=lam).fit(x, y)
    # control: the same weight values shuffled over the same non-zero support (nothing S-specific left)
    perm = make_learner("i2s", lam=float(i2s.lam)).fit(x, y)
    nz = np.flatnonzero(perm.weights_ > 0)
    perm.weights_ = perm.weights_.copy()
    perm.weights_[nz] = perm.weights_[np.random.default_rng(seed).permutation(nz)]
    learners["i2s_shuffled"] = perm
    refit8 = make_learner("i2s", lam=float(i2s.lam)).fit(x, y)
    refit_err = float(np.abs(refit8.weights_ - i2s.weights_).max() / i2s.weights_.max())

    summary, solved = {}, {}
    for domain in domains:
        mazes = get_domain(domain).tasks(seeds, max_steps=SearchConfig().max_steps)
        summary[domain], solved[domain] = {}, {}
        for driver in drivers:
            rows, results = drive(domain, seeds, learners, driver, generations, dnn, seed, mazes)
            summary[domain][driver] = summarise(rows, generations)
            solved[domain][driver] = sorted(int(k) for k, r in results.items() if r.solved)
    feat = feature_study(data, {k: v for k, v in learners.items() if k != "i2s_shuffled"})

    settings = {
        "domains": domains,
        "tasks": len(seeds),
        "test_seeds": [seeds[0], seeds[-1]],
        "generations": generations,
        "seed": seed,
        "dnn": dnn_name,
        "dnn_config": asdict(dnn),
        "source": source,
        "i2s_file_lam": float(i2s.lam),
        "i2s_refit_max_rel_diff": refit_err,
        "chance_overlap": 0.25,
        "seconds": round(time.perf_counter() - t0, 1),
    }
    report = {
        "format": "torchbc.i2s_vs_spirit",
        "settings": settings,
        "solved_within_generations": solved,
        "overlap": summary,
        "features": feat,
    }
    lines = [
        f"# I2S vs SPIRIT: selection overlap ({', '.join(domains)}; {len(seeds)} test tasks, "
        f"{generations} generations, dnn={dnn_name}, seed {seed})",
        "",
        "Mean over tasks of per-task means ± SE over tasks; top-25 overlap by chance = 0.25.",
        "",
        *part1_table(summary),
        "",
        "Runs solved within the generations (they leave the sample when solved): "
        + "; ".join(f"{dom} {d}: {len(v)}/{len(seeds)}" for dom, per in solved.items() for d, v in per.items())
        + ".",
        "",
        "## What I2S weights (dataset " + os.path.join(source, "dataset.npz") + ")",
        "",
        *part2_tables(feat),
    ]
    return report, "\n".join(lines) + "\n"
