"""Typed experiment settings, read from `configs/*.toml` by `train.py` and `evaluate.py`.

Every field has the paper's value as its default (SPEC §3-7), so an empty
config is the paper's setting. Unknown keys and wrong types are errors that
name the key (see `torchbc.experiment.config`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from torchbc.errors import UsageError, check_choice, check_float_range, check_int_range
from torchbc.maze import DOMAINS
from torchbc.core.search import SearchConfig
from torchbc.experiment.tasks import TEST, TRAIN

LEARNER_NAMES = ("i2s", "xs", "autoencoder")


@dataclass(frozen=True)
class SearchSettings:
    """Novelty/objective search settings (SPEC §3-4); see `torchbc.core.search.SearchConfig`."""

    pop_size: int = 100
    n_parents: int = 25
    children_per_parent: int = 4
    max_evals: int = 10_000
    k: int = 15
    archive_p: float = 0.01
    archive_max: int = 1000
    max_steps: int = 200

    def __post_init__(self) -> None:
        self.config("novelty")  # validates every field

    def config(self, method: str) -> SearchConfig:
        return SearchConfig(method=method, **{k: getattr(self, k) for k in self.__dataclass_fields__})


@dataclass(frozen=True)
class WeightSettings:
    """I2S / XS: the exponent λ (SPEC §6: 8 for the headline comparison, [1, 10] accepted)."""

    lam: float = 8.0

    def __post_init__(self) -> None:
        check_float_range("lam", self.lam, 1e-9, 32.0)


@dataclass(frozen=True)
class AutoencoderSettings:
    """The SPIRIT autoencoder (torchbc.learners.SpiritAutoencoder)."""

    code_size: int = 8
    hidden: tuple[int, ...] = (128,)
    epochs: int = 60
    batch_size: int = 128
    lr: float = 1e-3
    weight_decay: float = 0.0
    seed: int = 0

    def __post_init__(self) -> None:
        check_int_range("autoencoder.code_size", self.code_size, 1, 4096)
        for i, h in enumerate(self.hidden):
            check_int_range(f"autoencoder.hidden[{i}]", h, 1, 65536)
        check_int_range("autoencoder.epochs", self.epochs, 1, 100_000)
        check_int_range("autoencoder.batch_size", self.batch_size, 1, 1_000_000)
        check_float_range("autoencoder.lr", self.lr, 1e-12, 10.0)
        check_float_range("autoencoder.weight_decay", self.weight_decay, 0.0, 1e6)
        check_int_range("autoencoder.seed", self.seed, 0, 2**63 - 1)


@dataclass(frozen=True)
class LearnerSettings:
    """Which learners `train.py` fits, and their settings."""

    names: tuple[str, ...] = LEARNER_NAMES
    i2s: WeightSettings = field(default_factory=WeightSettings)
    xs: WeightSettings = field(default_factory=WeightSettings)
    autoencoder: AutoencoderSettings = field(default_factory=AutoencoderSettings)

    def __post_init__(self) -> None:
        if not self.names:
            raise UsageError(f"learners.names is empty; allowed: a list from {', '.join(LEARNER_NAMES)}")
        for n in self.names:
            check_choice("learner", n, LEARNER_NAMES)
        if len(set(self.names)) != len(self.names):
            raise UsageError(f"learners.names {list(self.names)} repeats a learner")

    def params(self, name: str) -> dict:
        if name == "autoencoder":
            a = self.autoencoder
            return {k: getattr(a, k) for k in a.__dataclass_fields__}
        return {"lam": getattr(self, name).lam}


RAY_ADDRESS_FORMS = "none or '' (no Ray), auto, local, HOST:PORT or ray://HOST:PORT"


@dataclass(frozen=True)
class RaySettings:
    """Where shards of runs go (`--ray`); scheduling only, so a resume may change it.

    address: '' or 'none' runs everything in this process; 'auto' joins the Ray cluster
    running on this machine (`ray start --head`); 'local' starts a private Ray
    instance inside this process; HOST:PORT (a head node's GCS address) or
    ray://HOST:PORT (Ray Client) joins that cluster. A shard is one batch of
    `batch_runs` runs. max_in_flight: shards submitted at once (0: twice the
    cluster's CPUs / cpus_per_shard). retries: re-runs of a shard whose worker
    died. gpus_per_shard: GPUs each shard asks for with --device cuda.
    connect_timeout_s: how long to wait for the cluster to accept this process.
    """

    address: str = ""
    max_in_flight: int = 0
    retries: int = 3
    cpus_per_shard: int = 1
    gpus_per_shard: float = 1.0
    connect_timeout_s: float = 60.0

    @property
    def enabled(self) -> bool:
        return self.address not in ("", "none")

    def __post_init__(self) -> None:
        a = self.address
        if a not in ("", "none", "auto", "local"):
            hostport = a[len("ray://"):] if a.startswith("ray://") else a
            host, _, port = hostport.rpartition(":")
            if not host or not port.isdigit() or not 0 < int(port) < 65536 or any(c.isspace() for c in hostport):
                raise UsageError(f"ray address {a!r} is not valid; allowed: {RAY_ADDRESS_FORMS}")
        check_int_range("ray.max_in_flight", self.max_in_flight, 0, 1_000_000)
        check_int_range("ray.retries", self.retries, 0, 100)
        check_int_range("ray.cpus_per_shard", self.cpus_per_shard, 1, 1024)
        check_float_range("ray.gpus_per_shard", self.gpus_per_shard, 1e-3, 64.0)
        check_float_range("ray.connect_timeout_s", self.connect_timeout_s, 0.1, 86400.0)


@dataclass(frozen=True)
class TrainConfig:
    """`train.py`: gather I and S on a source domain and fit the learners.

    source: the source domain. runs: source runs (novelty search with SPIRIT),
    on tasks `first_task` .. `first_task + runs − 1` of the training seed range.
    seed: the experiment seed (each run's random stream is (seed, task seed)).
    batch_runs: runs searched together as one batch; a checkpoint follows each.
    ray: where the batches run (see RaySettings).
    """

    source: str = "complex"
    runs: int = 200
    first_task: int = 0
    seed: int = 0
    batch_runs: int = 64
    search: SearchSettings = field(default_factory=SearchSettings)
    learners: LearnerSettings = field(default_factory=LearnerSettings)
    ray: RaySettings = field(default_factory=RaySettings)

    def __post_init__(self) -> None:
        check_choice("source domain", self.source, tuple(DOMAINS))
        check_int_range("runs", self.runs, 1, len(TRAIN))
        check_int_range("first_task", self.first_task, 0, len(TRAIN) - 1)
        TRAIN.seeds(self.first_task, self.runs)
        check_int_range("seed", self.seed, 0, 2**63 - 1)
        check_int_range("batch_runs", self.batch_runs, 1, 100_000)


# ----------------------------------------------------------------------------- evaluate.py

METHODS = ("fitness", "ns_xy", "ns_action_history", "ns_spirit", "ns_spirit_i2s", "ns_spirit_xs", "ns_autoencoder")
BASELINES = METHODS[:4]
LEARNED = {"ns_spirit_i2s": "i2s", "ns_spirit_xs": "xs", "ns_autoencoder": "autoencoder"}
# SPEC §7: which source domain's learned BCs the paper used on each target.
PAPER_SOURCES = {
    "simple": ("complex",),
    "complex": ("complex",),
    "simple_open": ("complex",),
    "complex_open": ("complex",),
    "simple_open_forest": ("simple_forest", "simple_open_forest"),
    "complex_open_forest": ("simple_forest", "simple_open_forest"),
}


@dataclass(frozen=True)
class EvalConfig:
    """`evaluate.py`: every method on held-out test tasks of one or more targets.

    targets: target domains. methods: which to run (empty: every method the
    given BCs allow). bcs: `train.py` output folders with learned BCs.
    pairing: "compatible" uses every BC folder whose sensors fit a target;
    "paper" only those from the target's sources in SPEC §7.
    tasks / first_test: test tasks `first_test` .. `first_test + tasks − 1` of
    the test seed range (disjoint from training). curve_points: evaluation
    counts at which curves are reported, 0 to the budget.
    """

    targets: tuple[str, ...] = ("simple_open",)
    methods: tuple[str, ...] = ()
    bcs: tuple[str, ...] = ()
    pairing: Literal["compatible", "paper"] = "compatible"
    tasks: int = 100
    first_test: int = 0
    seed: int = 0
    batch_runs: int = 64
    curve_points: int = 101
    search: SearchSettings = field(default_factory=SearchSettings)
    ray: RaySettings = field(default_factory=RaySettings)

    def __post_init__(self) -> None:
        if not self.targets:
            raise UsageError("targets is empty; allowed: a list of domains from " + ", ".join(DOMAINS))
        for t in self.targets:
            check_choice("target domain", t, tuple(DOMAINS))
        if len(set(self.targets)) != len(self.targets):
            raise UsageError(f"targets {list(self.targets)} repeats a domain")
        for m in self.methods:
            check_choice("method", m, METHODS)
        if len(set(self.methods)) != len(self.methods):
            raise UsageError(f"methods {list(self.methods)} repeats a method")
        check_int_range("tasks", self.tasks, 1, len(TEST))
        check_int_range("first_test", self.first_test, 0, len(TEST) - 1)
        TEST.seeds(self.first_test, self.tasks)
        check_int_range("seed", self.seed, 0, 2**63 - 1)
        check_int_range("batch_runs", self.batch_runs, 1, 100_000)
        check_int_range("curve_points", self.curve_points, 2, 100_001)
