"""DNN controllers (torchbc.core.controllers, design §4): the batched policy against the
plain-Python oracle `reference_action`, and the properties of the mutation operator.
"""

from __future__ import annotations

from functools import cache

import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from reference_controllers import reference_action, reference_mutate

from torchbc.core.controllers import N_SCALAR_DRAWS, DNNConfig, Genomes, init_genomes, mutate
from torchbc.core.policy import DNNPolicy
from torchbc.core.rollout import rollout
from torchbc.core.sim import World
from torchbc.errors import UsageError
from torchbc.maze import get_domain

# Mutation rates well above design §4.5's so that a few rounds give rich topologies.
WILD = dict(p_add_conn=0.6, p_del_conn=0.2, p_add_node=0.35, p_del_node=0.1, p_weight=0.5, weight_step=2.0)

PROPS = settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.too_slow])


# --------------------------------------------------------------------------- helpers


def weight_draws(parents: Genomes) -> int:
    """How many connections a child of `parents` can have (one added, one split into two plus a bias):
    two uniforms are drawn for each."""
    return int(parents.n_connections().max()) + 3 if len(parents) else 3


def draws(gen: torch.Generator, *shape: int) -> torch.Tensor:
    return torch.rand(shape, generator=gen)


def fresh(cfg: DNNConfig, g: int, gen: torch.Generator) -> Genomes:
    return init_genomes(cfg, draws(gen, g, cfg.n_targets * cfg.n_sources))


def mutate_once(cfg: DNNConfig, genomes: Genomes, gen: torch.Generator, width: int | None = None) -> Genomes:
    g = len(genomes)
    c = width if width is not None else weight_draws(genomes)
    return mutate(cfg, genomes, draws(gen, g, N_SCALAR_DRAWS), draws(gen, g, 2, c))


def evolve(cfg: DNNConfig, g: int, rounds: int, seed: int) -> Genomes:
    """g independent lineages of `rounds` mutations each, from random perceptrons."""
    gen = torch.Generator().manual_seed(seed)
    genomes = fresh(cfg, g, gen)
    for _ in range(rounds):
        genomes = mutate_once(cfg, genomes, gen)
    return genomes


def valid_pairs(cfg: DNNConfig, hidden: torch.Tensor) -> torch.Tensor:
    """bool [G, M, N], written independently of the module: targets are live hidden
    neurons or outputs, sources are inputs, the bias or live hidden neurons."""
    g = hidden.shape[0]
    tgt = torch.cat([hidden, torch.ones(g, cfg.n_actions, dtype=torch.bool)], 1)
    src = torch.cat([torch.ones(g, cfg.n_sensors + 1, dtype=torch.bool), hidden], 1)
    return tgt[:, :, None] & src[:, None, :]


def check_invariants(cfg: DNNConfig, gs: Genomes) -> None:
    g = len(gs)
    assert gs.weight.shape == (g, cfg.n_targets, cfg.n_sources)
    assert gs.weight.dtype == torch.float32
    assert gs.mask.shape == gs.weight.shape and gs.mask.dtype == torch.bool
    assert gs.hidden.shape == (g, cfg.max_hidden) and gs.hidden.dtype == torch.bool
    assert not (gs.mask & ~valid_pairs(cfg, gs.hidden)).any(), "a connection touches a missing neuron"
    assert (gs.weight[~gs.mask] == 0).all(), "weight on a missing connection"
    assert (gs.weight.abs() <= cfg.weight_limit).all()
    assert torch.isfinite(gs.weight).all()
    assert (gs.n_hidden() <= cfg.max_hidden).all()


def same(a: Genomes, b: Genomes) -> bool:
    return torch.equal(a.weight, b.weight) and torch.equal(a.mask, b.mask) and torch.equal(a.hidden, b.hidden)


@cache
def world_for(domain: str, n: int) -> World:
    return World.from_mazes(get_domain(domain).tasks(range(n)))


# --------------------------------------------------------------------------- policy vs oracle


@pytest.mark.parametrize("domain", ["complex", "simple_open_forest"])
def test_policy_matches_reference_on_recorded_episodes(domain: str) -> None:
    n_sensors = get_domain(domain).n_sensors
    cfg = DNNConfig(n_sensors=n_sensors, max_hidden=6, **WILD)
    n_tasks, g = 4, 48
    evolved = evolve(cfg, g - 8, rounds=40, seed=11)
    plain = fresh(cfg, 8, torch.Generator().manual_seed(5))  # perceptrons in the same batch
    genomes = Genomes.cat([evolved, plain])
    h, ni = cfg.max_hidden, n_sensors + 1
    # The batch must exercise memory: hidden neurons and recurrent (hidden → hidden) links.
    assert (genomes.n_hidden() > 0).sum() >= g // 3
    assert genomes.mask[:, :h, ni:].flatten(1).any(1).sum() >= 5

    world = world_for(domain, n_tasks)
    task = torch.arange(g) % n_tasks
    ep = rollout(world, task, DNNPolicy(cfg, genomes, world, task), 200)
    checked = 0
    for b in range(g):
        n = int(ep.length[b])
        states = ep.states[b, :n].tolist()
        assert all(s >= 0 for s in states)
        want = reference_action(cfg, genomes[torch.tensor([b])], states)
        got = ep.actions[b, :n].tolist()
        assert got == want, f"genome {b} (hidden {int(genomes.n_hidden()[b])}) diverges"
        checked += n
    assert checked > g * 50


def test_policy_matches_reference_without_hidden_neurons() -> None:
    cfg = DNNConfig(n_sensors=10, max_hidden=4)
    genomes = fresh(cfg, 12, torch.Generator().manual_seed(2))
    world = world_for("complex", 3)
    task = torch.arange(12) % 3
    ep = rollout(world, task, DNNPolicy(cfg, genomes, world, task), 200)
    for b in range(12):
        n = int(ep.length[b])
        states = ep.states[b, :n].tolist()
        assert ep.actions[b, :n].tolist() == reference_action(cfg, genomes[torch.tensor([b])], states)


# --------------------------------------------------------------------------- init genomes


@PROPS
@given(seed=st.integers(0, 2**31), g=st.integers(1, 12), n_sensors=st.sampled_from([10, 16]), h=st.integers(0, 8))
def test_init_genomes_are_full_perceptrons(seed: int, g: int, n_sensors: int, h: int) -> None:
    cfg = DNNConfig(n_sensors=n_sensors, max_hidden=h, init_weight=0.7)
    gs = fresh(cfg, g, torch.Generator().manual_seed(seed))
    check_invariants(cfg, gs)
    expect = torch.zeros(cfg.n_targets, cfg.n_sources, dtype=torch.bool)
    expect[h:, : n_sensors + 1] = True
    assert (gs.mask == expect).all()
    assert not gs.hidden.any()
    assert (gs.n_connections() == cfg.n_actions * (n_sensors + 1)).all()
    assert (gs.weight.abs() <= 0.7).all()


# --------------------------------------------------------------------------- mutation properties


@PROPS
@given(
    seed=st.integers(0, 2**31),
    rounds=st.integers(1, 30),
    h=st.integers(0, 5),
    limit=st.sampled_from([0.5, 2.0, 5.0]),
)
def test_mutation_keeps_invariants(seed: int, rounds: int, h: int, limit: float) -> None:
    cfg = DNNConfig(max_hidden=h, weight_limit=limit, **WILD)
    gen = torch.Generator().manual_seed(seed)
    gs = fresh(cfg, 16, gen)
    gs = Genomes(gs.weight.clamp(-limit, limit), gs.mask, gs.hidden)
    for _ in range(rounds):
        gs = mutate_once(cfg, gs, gen)
        check_invariants(cfg, gs)


def test_mutation_reaches_the_hidden_cap_and_never_passes_it() -> None:
    cfg = DNNConfig(max_hidden=3, p_add_node=0.9, p_add_conn=0.5, p_del_node=0.0)
    gen = torch.Generator().manual_seed(0)
    gs = fresh(cfg, 16, gen)
    for _ in range(15):
        gs = mutate_once(cfg, gs, gen)
        check_invariants(cfg, gs)
    assert (gs.n_hidden() == 3).any()


@PROPS
@given(seed=st.integers(0, 2**31), rounds=st.integers(0, 10))
def test_zero_probabilities_copy_parents(seed: int, rounds: int) -> None:
    wild = DNNConfig(max_hidden=4, **WILD)
    parents = evolve(wild, 10, rounds, seed)
    still = DNNConfig(max_hidden=4, p_add_conn=0, p_del_conn=0, p_add_node=0, p_del_node=0, p_weight=0)
    children = mutate_once(still, parents, torch.Generator().manual_seed(seed + 1))
    assert same(children, parents)


@PROPS
@given(seed=st.integers(0, 2**31), rounds=st.integers(0, 12), bias=st.booleans())
def test_add_node_splits_a_connection(seed: int, rounds: int, bias: bool) -> None:
    """src → tgt becomes src → new → tgt, both halves with its weight; with hidden_bias the new neuron also
    gets bias → new, weight (2·u[9] − 1)·init_weight, unless src is the bias (that half is then its bias)."""
    h = 4
    parents = evolve(DNNConfig(max_hidden=h, **WILD), 12, rounds, seed)
    still = dict(p_add_conn=0, p_del_conn=0, p_del_node=0, p_weight=0)
    cfg = DNNConfig(max_hidden=h, p_add_node=1.0, hidden_bias=bias, **still)
    gen = torch.Generator().manual_seed(seed + 7)
    u = draws(gen, len(parents), N_SCALAR_DRAWS)
    children = mutate(cfg, parents, u, draws(gen, len(parents), 2, weight_draws(parents)))
    check_invariants(cfg, children)
    ni, b_in = cfg.n_sensors + 1, cfg.bias_index
    for b in range(len(parents)):
        pm, pw, ph = parents.mask[b], parents.weight[b], parents.hidden[b]
        cm, cw, ch = children.mask[b], children.weight[b], children.hidden[b]
        if bool(ph.all()) or not bool(pm.any()):  # no free slot, or nothing to split
            assert torch.equal(cm, pm) and torch.equal(cw, pw) and torch.equal(ch, ph)
            continue
        assert int(ch.sum()) == int(ph.sum()) + 1
        assert not (ph & ~ch).any()
        (j,) = (ch & ~ph).nonzero()[0].tolist()
        assert j == int((~ph).nonzero()[0])  # the lowest free slot
        removed = (pm & ~cm).nonzero().tolist()
        added = sorted(map(tuple, (cm & ~pm).nonzero().tolist()))
        assert len(removed) == 1
        tgt, src = removed[0]
        w = float(pw[tgt, src])
        want = [(j, src), (tgt, ni + j)] + ([(j, b_in)] if bias and src != b_in else [])
        assert added == sorted(want)
        assert float(cw[j, src]) == w and float(cw[tgt, ni + j]) == w
        if bias and src != b_in:
            assert float(cw[j, b_in]) == float((2 * u[b, 9] - 1) * cfg.init_weight)
        keep = pm & cm
        assert torch.equal(cw[keep], pw[keep])


@PROPS
@given(
    seed=st.integers(0, 2**31),
    rounds=st.integers(0, 10),
    order=st.sampled_from(["weights_first", "structure_first"]),
    bias=st.booleans(),
    h=st.sampled_from([0, 2, 16]),
    n_sensors=st.sampled_from([10, 16]),
    init=st.sampled_from([1.0, 5.0, 7.5]),
)
def test_mutation_equals_the_plain_python_reference(
    seed: int, rounds: int, order: str, bias: bool, h: int, n_sensors: int, init: float
) -> None:
    """Both paths of `mutate` (the compiled CPU kernel, and torch's, which CUDA runs) give the children
    `reference_mutate` reads off design §4.4 / §5.4, bit for bit (uniforms of 0 and just below 1 included)."""
    from torchbc import kernels

    cfg = DNNConfig(n_sensors=n_sensors, max_hidden=h, mutation_order=order, hidden_bias=bias, init_weight=init, **WILD)
    gen = torch.Generator().manual_seed(seed)
    parents = evolve(cfg, 12, rounds, seed)
    g = len(parents)
    u = draws(gen, g, cfg.n_scalar_draws)
    u[draws(gen, g, cfg.n_scalar_draws) < 0.05] = 0.0
    u[draws(gen, g, cfg.n_scalar_draws) < 0.05] = float(1 - 2**-24)
    uw = draws(gen, g, 2, weight_draws(parents) - int(torch.randint(0, 3, (1,), generator=gen)))
    compiled = mutate(cfg, parents, u, uw)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(kernels, "enabled", lambda: False)
        eager = mutate(cfg, parents, u, uw)
    for b in range(g):
        want = reference_mutate(cfg, parents[torch.tensor([b])], u[b].tolist(), uw[b].tolist())
        for got in (compiled, eager):
            one = got[torch.tensor([b])]
            assert torch.equal(one.mask, want.mask) and torch.equal(one.hidden, want.hidden)
            assert torch.equal(one.weight.view(torch.int32), want.weight.view(torch.int32)), f"child {b}"


def test_without_hidden_bias_slot_9_is_never_read() -> None:
    """hidden_bias = false needs 9 uniforms per child (torchbc 0.2's draws); a tenth changes nothing."""
    cfg = DNNConfig(max_hidden=4, hidden_bias=False, **WILD)
    assert cfg.n_scalar_draws == N_SCALAR_DRAWS - 1 == 9 and DNNConfig().n_scalar_draws == N_SCALAR_DRAWS
    parents = evolve(cfg, 16, 5, 1)
    gen = torch.Generator().manual_seed(2)
    u, uw = draws(gen, 16, N_SCALAR_DRAWS), draws(gen, 16, 2, weight_draws(parents))
    assert same(mutate(cfg, parents, u[:, :9].contiguous(), uw), mutate(cfg, parents, u, uw))
    with pytest.raises(UsageError, match="10 scalar uniforms"):
        mutate(DNNConfig(max_hidden=4), parents, u[:, :9].contiguous(), uw)


def test_add_node_at_the_cap_does_nothing() -> None:
    h = 2
    gen = torch.Generator().manual_seed(3)
    gs = fresh(DNNConfig(max_hidden=h), 8, gen)
    grow = DNNConfig(max_hidden=h, p_add_conn=0, p_del_conn=0, p_add_node=1.0, p_del_node=0, p_weight=0)
    for _ in range(h):
        gs = mutate_once(grow, gs, gen)
    assert (gs.n_hidden() == h).all()
    again = mutate_once(grow, gs, gen)
    assert same(again, gs)


@PROPS
@given(seed=st.integers(0, 2**31), rounds=st.integers(0, 20))
def test_del_node_removes_a_neuron_and_its_links(seed: int, rounds: int) -> None:
    h = 5
    parents = evolve(DNNConfig(max_hidden=h, **WILD), 12, rounds, seed)
    cfg = DNNConfig(max_hidden=h, p_add_conn=0, p_del_conn=0, p_add_node=0, p_del_node=1.0, p_weight=0)
    children = mutate_once(cfg, parents, torch.Generator().manual_seed(seed + 3))
    check_invariants(cfg, children)
    ni = cfg.n_sensors + 1
    for b in range(len(parents)):
        pm, pw, ph = parents.mask[b], parents.weight[b], parents.hidden[b]
        cm, cw, ch = children.mask[b], children.weight[b], children.hidden[b]
        if not bool(ph.any()):
            assert torch.equal(cm, pm) and torch.equal(cw, pw) and torch.equal(ch, ph)
            continue
        assert int(ch.sum()) == int(ph.sum()) - 1 and not (ch & ~ph).any()
        (j,) = (ph & ~ch).nonzero()[0].tolist()
        assert not cm[j].any() and not cm[:, ni + j].any()
        assert (cw[j] == 0).all() and (cw[:, ni + j] == 0).all()
        expect = pm.clone()
        expect[j, :] = False
        expect[:, ni + j] = False
        assert torch.equal(cm, expect)
        assert torch.equal(cw[cm], pw[cm])


@PROPS
@given(seed=st.integers(0, 2**31), rounds=st.integers(0, 15))
def test_each_child_depends_only_on_its_own_uniforms(seed: int, rounds: int) -> None:
    cfg = DNNConfig(max_hidden=4, **WILD)
    parents = evolve(cfg, 9, rounds, seed)
    gen = torch.Generator().manual_seed(seed ^ 0x5EED)
    g = len(parents)
    width = cfg.n_targets * cfg.n_sources
    u = draws(gen, g, N_SCALAR_DRAWS)
    uw = draws(gen, g, 2, width)
    batch = mutate(cfg, parents, u, uw)
    for b in range(g):
        row = torch.tensor([b])
        one = parents[row]
        alone = mutate(cfg, one, u[row], uw[row])
        assert same(alone, batch[row])
        # Only the first weight_draws(one) columns of the weight uniforms matter.
        c = weight_draws(one)
        narrow = mutate(cfg, one, u[row], uw[row][:, :, :c].contiguous())
        assert same(narrow, batch[row])
    # Reversing the batch permutes the children the same way.
    rev = torch.arange(g - 1, -1, -1)
    flipped = mutate(cfg, parents[rev], u[rev], uw[rev])
    assert same(flipped, batch[rev])


def test_spec_default_rates_are_the_defaults() -> None:
    cfg = DNNConfig()
    assert (cfg.p_add_conn, cfg.p_del_conn, cfg.p_add_node, cfg.p_del_node) == (0.15, 0.05, 0.05, 0.05)
    assert (cfg.p_weight, cfg.weight_step, cfg.weight_limit) == (0.1, 1.0, 5.0)
    # design §4.5: the first author's DNN's reading (U[-1, 1] initial weights, ±5 a clamp), a bias per neuron
    assert (cfg.init_weight, cfg.mutation_order, cfg.hidden_bias) == (1.0, "weights_first", True)


# --------------------------------------------------------------------------- config checks


@pytest.mark.parametrize(
    "bad",
    [
        dict(n_sensors=0),
        dict(n_sensors=31),
        dict(n_sensors=10.0),
        dict(n_sensors=True),
        dict(n_actions=1),
        dict(max_hidden=-1),
        dict(max_hidden=1000),
        dict(max_hidden="4"),
        dict(p_add_conn=1.5),
        dict(p_del_conn=-0.1),
        dict(p_add_node=float("nan")),
        dict(p_del_node=2),
        dict(p_weight=-1e-9),
        dict(weight_step=-1.0),
        dict(weight_limit=-0.5),
        dict(init_weight=float("nan")),
        dict(init_weight="x"),
        dict(hidden_bias=1),
        dict(hidden_bias="yes"),
    ],
)
def test_dnn_config_rejects_bad_values(bad: dict) -> None:
    with pytest.raises(UsageError):
        DNNConfig(**bad)


def _dense_perturb(cfg: DNNConfig, weight: torch.Tensor, mask: torch.Tensor, u_weight: torch.Tensor) -> torch.Tensor:
    """The weight perturbation written over the whole matrix: the reference for the sparse one."""
    rank = (mask.cumsum(1, dtype=torch.int64) - 1).clamp(0, u_weight.shape[2] - 1)
    hit = mask & (torch.gather(u_weight[:, 0], 1, rank) < cfg.p_weight)
    step = (2 * torch.gather(u_weight[:, 1], 1, rank) - 1) * cfg.weight_step
    weight = torch.where(hit, weight + step, weight)
    return torch.where(mask, weight.clamp(-cfg.weight_limit, cfg.weight_limit), 0.0)


@PROPS
@given(seed=st.integers(0, 2**31 - 1), h=st.integers(0, 6), rounds=st.integers(0, 12))
def test_sparse_weight_perturbation_equals_the_dense_one(seed: int, h: int, rounds: int) -> None:
    from torchbc.core.controllers import _perturb

    gen = torch.Generator().manual_seed(seed)
    cfg = DNNConfig(max_hidden=h, **WILD)
    genomes = fresh(cfg, 24, gen)
    for _ in range(rounds):
        genomes = mutate_once(cfg, genomes, gen)
    g, c = len(genomes), cfg.n_targets * cfg.n_sources
    weight, mask = genomes.weight.reshape(g, -1), genomes.mask.reshape(g, -1)
    u_weight = draws(gen, g, 2, c)
    want = _dense_perturb(cfg, weight, mask, u_weight)
    got = _perturb(cfg, weight, mask, u_weight)
    assert torch.equal(got, want) and torch.equal(torch.signbit(got), torch.signbit(want))


@pytest.mark.parametrize("order", ["weights_first", "structure_first"])
def test_mutation_orders(order: str) -> None:
    """weights_first (nn2) never perturbs a connection added in the same mutation; without weight
    perturbations both orders give the same children."""
    gen = torch.Generator().manual_seed(5)
    base = DNNConfig(
        max_hidden=4,
        p_add_conn=1.0,
        p_del_conn=0.0,
        p_add_node=0.0,
        p_del_node=0.0,
        p_weight=1.0,
        weight_step=0.5,
        mutation_order=order,
    )
    parents = evolve(DNNConfig(max_hidden=4, **WILD), 64, 6, 5)  # with hidden neurons: room for new links
    u, uw = draws(gen, 64, N_SCALAR_DRAWS), draws(gen, 64, 2, base.n_targets * base.n_sources)
    child = mutate(base, parents, u, uw)
    added = child.mask & ~parents.mask
    assert added.any()
    new_w = child.weight[added]
    init = ((2 * u[:, 2] - 1) * base.init_weight)[added.flatten(1).any(1)]
    if order == "weights_first":
        assert torch.equal(new_w, init)  # as drawn, not perturbed
    else:
        assert not torch.equal(new_w, init)
    still = {**{f: getattr(base, f) for f in base.__dataclass_fields__}, "p_weight": 0.0}
    a = mutate(DNNConfig(**{**still, "mutation_order": "weights_first"}), parents, u, uw)
    b = mutate(DNNConfig(**{**still, "mutation_order": "structure_first"}), parents, u, uw)
    assert torch.equal(a.weight, b.weight) and torch.equal(a.mask, b.mask)
