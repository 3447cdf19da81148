"""Typed experiment settings, read from `configs/*.toml` by `train.py` and `evaluate.py`.

Each setting is declared once: the search's in `torchbc.core.search.SearchConfig`
(`[search]`), the DNN's in `torchbc.core.controllers.DNNConfig` (`[dnn]`), each
learner's by the learner (`[learners.<name>]`), Ray's and the experiments' here.
Every field has the paper's value as its default (design §4-8), so an empty
config is the paper's setting. Unknown keys and wrong types are errors that
name the key (see `torchbc.experiment.config`).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

from torchbc.core.controllers import DNNConfig
from torchbc.core.search import SearchConfig
from torchbc.errors import UsageError, check_choice, check_float_range, check_int_range
from torchbc.experiment.methods import method_names
from torchbc.experiment.tasks import TEST, TRAIN
from torchbc.learners import LEARNERS
from torchbc.learners.registry import default_learners
from torchbc.maze import DOMAINS, Domain, get_domain
from torchbc.sensors import GOAL_FRAMES
from torchbc.setting import setting


def fit_unused_keys() -> tuple[str, ...]:
    """`<learner>.<setting>` of every registered learner's settings that `fit` never reads (`fit_unused`)."""
    return tuple(f"{n}.{k}" for n, e in LEARNERS.items() for k in e.fit_unused)


@dataclass(frozen=True)
class LearnerSettings:
    """Which learners `train.py` fits (`names`), and each registered learner's settings.

    In a config: `[learners]` with `names = [...]`, and one `[learners.<name>]`
    table per learner whose keys are that learner's settings (declared by the
    learner itself: see `torchbc.learners.registry`).
    """

    names: tuple[str, ...] = setting(
        default_factory=default_learners, help="learners to fit, space- or comma-separated"
    )
    params: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.names:
            raise UsageError(f"learners.names is empty; allowed: a list from {', '.join(LEARNERS)}")
        for n in self.names:
            check_choice("learner", n, tuple(LEARNERS))
        if len(set(self.names)) != len(self.names):
            raise UsageError(f"learners.names {list(self.names)} repeats a learner")
        full = {n: e.settings_class() for n, e in LEARNERS.items()}
        full.update(self.params)
        object.__setattr__(self, "params", full)

    @classmethod
    def from_config(cls, data: Mapping[str, Any], where: str = "learners") -> "LearnerSettings":
        from torchbc.experiment.config import convert, from_dict

        unknown = [k for k in data if k != "names" and k not in LEARNERS]
        if unknown:
            raise UsageError(
                f"unknown key {where + '.' + unknown[0]!r} in config; allowed: names, {', '.join(LEARNERS)}"
            )
        params = {n: from_dict(LEARNERS[n].settings_class, data[n], f"{where}.{n}") for n in LEARNERS if n in data}
        if "names" in data:
            return cls(names=convert(tuple[str, ...], data["names"], f"{where}.names"), params=params)
        return cls(params=params)

    def to_config(self) -> dict[str, Any]:
        from torchbc.experiment.config import to_dict

        return {"names": list(self.names), **{n: to_dict(p) for n, p in self.params.items()}}

    def params_of(self, name: str) -> dict[str, Any]:
        """The constructor arguments of learner `name`."""
        p = self.params[name]
        return {f: getattr(p, f) for f in p.__dataclass_fields__}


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

    address: str = setting(
        "",
        help="run the batches as shards on Ray: auto (the cluster started on this machine with 'ray start "
        "--head'), local (a private Ray instance), a head node's HOST:PORT or ray://HOST:PORT, or none (in this "
        "process). Needs pip install 'torchbc[ray]'. Results equal a run without Ray; a --resume keeps the saved "
        "choice unless given",
    )
    max_in_flight: int = setting(0, help="shards submitted at once (0: twice the cluster's CPUs / cpus_per_shard)")
    retries: int = setting(3, help="re-runs of a shard whose worker died")
    cpus_per_shard: int = setting(1, help="CPUs each shard asks of Ray")
    gpus_per_shard: float = setting(1.0, help="GPUs each shard asks of Ray with --device cuda")
    connect_timeout_s: float = setting(60.0, help="how long to wait for the cluster to accept this process")

    @property
    def enabled(self) -> bool:
        return self.address not in ("", "none")

    def __post_init__(self) -> None:
        a = self.address
        if a not in ("", "none", "auto", "local"):
            hostport = a[len("ray://") :] if a.startswith("ray://") else a
            host, _, port = hostport.rpartition(":")
            if not host or not port.isdigit() or not 0 < int(port) < 65536 or any(c.isspace() for c in hostport):
                raise UsageError(f"ray address {a!r} is not valid; allowed: {RAY_ADDRESS_FORMS}")
        check_int_range("ray.max_in_flight", self.max_in_flight, 0, 1_000_000)
        check_int_range("ray.retries", self.retries, 0, 100)
        check_int_range("ray.cpus_per_shard", self.cpus_per_shard, 1, 1024)
        check_float_range("ray.gpus_per_shard", self.gpus_per_shard, 1e-3, 64.0)
        check_float_range("ray.connect_timeout_s", self.connect_timeout_s, 0.1, 86400.0)


@dataclass(frozen=True)
class RunSettings:
    """What every command that runs searches shares.

    seed: the experiment seed (each run's random stream is (seed, task seed)).
    batch_runs: runs searched together as one batch; a checkpoint follows each.
    goal_frame: the goal sensors of every domain the command runs (design §2):
        "egocentric" (front/right/back/left) or "compass" (N/E/S/W); the mazes
        are the same in both.
    search, dnn: the search's and the controllers' settings ([search], [dnn]).
    ray: where the batches run (see RaySettings).
    """

    seed: int = setting(0, help="experiment seed: each run's random stream comes from (seed, task seed)")
    batch_runs: int = setting(
        64, results=False, help="runs searched together (runs are batch-independent); a checkpoint follows each batch"
    )
    goal_frame: Literal["egocentric", "compass"] = setting(
        "egocentric",
        help="goal sensors centred on the heading (egocentric: front/right/back/left) or on north (compass: "
        "N/E/S/W); the mazes are the same. Learned BCs must come from the same frame",
    )
    search: SearchConfig = setting(default_factory=SearchConfig, help="the search's settings ([search])")
    dnn: DNNConfig = setting(default_factory=DNNConfig, help="the controllers' settings ([dnn])")
    ray: RaySettings = setting(
        default_factory=RaySettings, results=False, help="where the batches run (never changes a result)"
    )

    def __post_init__(self) -> None:
        check_int_range("seed", self.seed, 0, 2**63 - 1)
        check_int_range("batch_runs", self.batch_runs, 1, 100_000)
        check_choice("goal_frame", self.goal_frame, GOAL_FRAMES)

    def domain(self, name: str) -> Domain:
        """The registered domain `name`, sensed in this run's goal frame."""
        return get_domain(name).with_goal_frame(self.goal_frame)


@dataclass(frozen=True)
class TrainConfig(RunSettings):
    """`train.py`: gather I and S on a source domain and fit the learners (and RunSettings).

    source: the source domain. runs: source runs (novelty search with SPIRIT),
    on tasks `first_task` .. `first_task + runs − 1` of the training seed range.
    learners: which learners to fit, and their settings.
    """

    source: str = setting("complex", help="source domain")
    runs: int = setting(
        200,
        results=False,  # source run i always uses training task first_task + i: finished runs are a prefix
        help="number of source runs",
    )
    first_task: int = setting(0, help="offset of the first source task in the training seed range")
    learners: LearnerSettings = setting(
        default_factory=LearnerSettings,
        help="which learners to fit, and their settings ([learners])",
        not_results=fit_unused_keys,  # the learners' settings that `fit` never reads (design 7.5)
    )

    def __post_init__(self) -> None:
        super().__post_init__()
        check_choice("source domain", self.source, tuple(DOMAINS))
        check_int_range("runs", self.runs, 1, len(TRAIN))
        check_int_range("first_task", self.first_task, 0, len(TRAIN) - 1)
        TRAIN.seeds(self.first_task, self.runs)


# ----------------------------------------------------------------------------- evaluate.py


@dataclass(frozen=True)
class EvalConfig(RunSettings):
    """`evaluate.py`: every method on held-out test tasks of one or more targets (and RunSettings).

    targets: target domains. methods: which to run (empty: every method the
    given BCs allow). bcs: `train.py` output folders with learned BCs.
    pairing: "compatible" uses every BC folder whose sensors fit a target;
    "paper" only those from the target's sources in design §8.
    tasks / first_test: test tasks `first_test` .. `first_test + tasks − 1` of
    the test seed range (disjoint from training). curve_points: evaluation
    counts at which curves are reported, 0 to the budget.
    """

    targets: tuple[str, ...] = setting(("simple_open",), help="target domain(s)")
    methods: tuple[str, ...] = setting(
        (), help="methods, space- or comma-separated (default: all that the given BCs allow)"
    )
    bcs: tuple[str, ...] = setting(
        (),
        help="torchbc train output folder(s) holding learned BCs (default: the finished ones among "
        "runs/train_<source> for the paper's sources of each target, where torchbc train --source writes)",
    )
    pairing: Literal["compatible", "paper"] = setting(
        "compatible",
        help="which BC folders serve a target: every one whose sensors fit (compatible) or only the target's "
        "sources in design §8 (paper)",
    )
    tasks: int = setting(
        100,
        results=False,  # test task i never changes: a longer evaluation extends a shorter one
        help="test tasks to run on (the paper used 5,000)",
    )
    first_test: int = setting(0, help="offset of the first task in the test seed range")
    curve_points: int = setting(101, help="evaluation counts at which the curves are reported, 0 to the budget")

    def __post_init__(self) -> None:
        super().__post_init__()
        if not self.targets:
            raise UsageError("targets is empty; allowed: a list of domains from " + ", ".join(DOMAINS))
        for t in self.targets:
            check_choice("target domain", t, tuple(DOMAINS))
        if len(set(self.targets)) != len(self.targets):
            raise UsageError(f"targets {list(self.targets)} repeats a domain")
        for m in self.methods:
            check_choice("method", m, method_names())
        if len(set(self.methods)) != len(self.methods):
            raise UsageError(f"methods {list(self.methods)} repeats a method")
        check_int_range("tasks", self.tasks, 1, len(TEST))
        check_int_range("first_test", self.first_test, 0, len(TEST) - 1)
        TEST.seeds(self.first_test, self.tasks)
        check_int_range("curve_points", self.curve_points, 2, 100_001)
