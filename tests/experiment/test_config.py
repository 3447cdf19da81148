"""TOML -> typed dataclass configs (torchbc.experiment.config): defaults, files, overrides,
one-line errors that name the dotted key, and round trips through dicts, TOML
text and the config hash.
"""

from __future__ import annotations

import json
import os
import tomllib
from dataclasses import dataclass, field
from typing import Literal

import pytest
from cli_helpers import ROOT
from hypothesis import given
from hypothesis import strategies as st

from torchbc.cli.common import saved_settings
from torchbc.errors import UsageError
from torchbc.experiment.checkpoint import result_hash
from torchbc.experiment.config import dump_toml, from_dict, load_config, load_toml, to_dict


@dataclass(frozen=True)
class Search:
    pop_size: int = 250
    k: int = 15
    max_evals: int = 250_000
    mutation_rate: float = 0.1
    method: Literal["novelty", "objective", "random"] = "novelty"
    sizes: tuple[int, ...] = (10, 10)
    pair: tuple[float, str] = (0.5, "a")


@dataclass(frozen=True)
class Inner:
    depth: int = 1


@dataclass(frozen=True)
class Log:
    name: str = "run"
    verbose: bool = False
    every: int | None = None
    tags: list[str] = field(default_factory=list)
    inner: Inner = field(default_factory=Inner)


@dataclass(frozen=True)
class Positive:
    lr: float = 0.1

    def __post_init__(self) -> None:
        if self.lr <= 0:
            raise UsageError(f"lr must be > 0, got {self.lr}")


@dataclass(frozen=True)
class Train:
    runs: int = 1
    seed: int | None = None
    scale: float | None = None
    search: Search = field(default_factory=Search)
    log: Log = field(default_factory=Log)
    opt: Positive = field(default_factory=Positive)


@dataclass
class Required:
    name: str
    n: int = 0


def error(fn, *args) -> str:
    """The message of the UsageError that fn(*args) raises; it must be one line."""
    with pytest.raises(UsageError) as info:
        fn(*args)
    message = str(info.value)
    assert "\n" not in message and "\r" not in message
    return message


def write(tmp_path, text: str, name: str = "c.toml") -> str:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return str(path)


# --- from_dict: defaults and conversions ---------------------------------------


def test_defaults():
    assert from_dict(Train, {}) == Train()
    assert load_config(Train) == Train()
    assert load_config(Train, None, {}) == Train()


def test_values_are_converted_to_annotated_types():
    cfg = from_dict(Train, {"seed": 3, "search": {"sizes": [1, 2, 3], "pair": [1, "b"]}, "log": {"tags": ("x",)}})
    assert cfg.seed == 3
    assert cfg.search.sizes == (1, 2, 3) and isinstance(cfg.search.sizes, tuple)
    assert cfg.search.pair == (1.0, "b") and type(cfg.search.pair[0]) is float
    assert cfg.log.tags == ["x"] and isinstance(cfg.log.tags, list)
    assert cfg.log.inner == Inner() and cfg.search.k == 15  # untouched keys keep defaults


def test_int_is_accepted_as_float():
    cfg = from_dict(Train, {"search": {"mutation_rate": 1}, "scale": 2})
    assert cfg.search.mutation_rate == 1.0 and type(cfg.search.mutation_rate) is float
    assert type(cfg.scale) is float


def test_none_allowed_only_for_optional():
    assert from_dict(Train, {"seed": None, "scale": None, "log": {"every": None}}) == Train()
    assert "'runs' must be an integer" in error(from_dict, Train, {"runs": None})


def test_nested_dataclass_instance_is_accepted():
    assert from_dict(Train, {"search": Search(k=3)}).search.k == 3


@pytest.mark.parametrize(
    "data, expected",
    [
        ({"search": {"k": "fifteen"}}, "config key 'search.k' must be an integer, got 'fifteen' (str)"),
        ({"runs": True}, "config key 'runs' must be an integer, got True (bool)"),  # bool is not int
        ({"runs": 2.0}, "config key 'runs' must be an integer, got 2.0 (float)"),
        ({"search": {"mutation_rate": True}}, "config key 'search.mutation_rate' must be a number, got True (bool)"),
        ({"search": {"mutation_rate": "0.1"}}, "config key 'search.mutation_rate' must be a number"),
        ({"log": {"verbose": 1}}, "config key 'log.verbose' must be a boolean (true or false), got 1 (int)"),
        ({"log": {"name": 3}}, "config key 'log.name' must be a string, got 3 (int)"),
        ({"log": {"every": "x"}}, "config key 'log.every' must be an integer"),
        ({"scale": "big"}, "config key 'scale' must be a number"),
        (
            {"search": {"method": "nov"}},
            "config key 'search.method' must be one of 'novelty', 'objective', 'random', got 'nov' (str)",
        ),
        ({"search": {"sizes": [1, 2, "x"]}}, "config key 'search.sizes[2]' must be an integer, got 'x' (str)"),
        ({"search": {"sizes": 3}}, "config key 'search.sizes' must be a list, got 3 (int)"),
        ({"search": {"sizes": "12"}}, "config key 'search.sizes' must be a list"),
        ({"search": {"pair": [1.0]}}, "config key 'search.pair' must be a list of 2 items"),
        ({"search": {"pair": [1.0, 2]}}, "config key 'search.pair[1]' must be a string"),
        ({"log": {"tags": ["a", False]}}, "config key 'log.tags[1]' must be a string"),
        ({"search": 5}, "config key 'search' must be a table, got 5 (int)"),
        ({"log": {"inner": {"depth": "deep"}}}, "config key 'log.inner.depth' must be an integer"),
        (
            {"search": {"popsize": 3}},
            "unknown key 'search.popsize' in config; allowed: k, max_evals, method, mutation_rate, pair, pop_size, "
            "sizes",
        ),
        ({"sed": 1}, "unknown key 'sed' in config; allowed: log, opt, runs, scale, search, seed"),
        ({"log": {"inner": {"x\ny": 1}}}, "unknown key 'log.inner.x\\ny' in config; allowed: depth"),
    ],
)
def test_bad_values_name_the_key(data, expected):
    assert error(from_dict, Train, data).startswith(expected)


def test_missing_required_key():
    assert error(from_dict, Required, {}) == "missing config key 'name'; it has no default"
    assert "'job.name'" in error(from_dict, Required, {"n": 1}, "job")
    assert from_dict(Required, {"name": "x"}) == Required("x")


def test_top_level_must_be_a_mapping():
    assert error(from_dict, Train, [1, 2]).startswith("config must be a table")


def test_post_init_usage_error_propagates_unchanged():
    assert error(from_dict, Positive, {"lr": -1}) == "lr must be > 0, got -1.0"
    assert error(from_dict, Train, {"opt": {"lr": 0}}) == "lr must be > 0, got 0.0"
    assert from_dict(Train, {"opt": {"lr": 2}}).opt.lr == 2.0


def test_not_a_dataclass_is_a_programming_error():
    with pytest.raises(TypeError):
        from_dict(dict, {})
    with pytest.raises(TypeError):
        to_dict({"a": 1})


# --- files and overrides ---------------------------------------------------------

FILE = """
runs = 4
seed = 7

[search]
k = 20
max_evals = 1000
method = "objective"
sizes = [3, 4, 5]

[log.inner]
depth = 9
"""


def test_load_file(tmp_path):
    cfg = load_config(Train, write(tmp_path, FILE))
    assert cfg.runs == 4 and cfg.seed == 7
    assert cfg.search == Search(k=20, max_evals=1000, method="objective", sizes=(3, 4, 5))
    assert cfg.log == Log(inner=Inner(depth=9))
    assert load_config(Train, tmp_path / "c.toml") == cfg  # PathLike works too


def test_precedence_default_file_override(tmp_path):
    path = write(tmp_path, FILE)
    overrides = {"search.max_evals": 500, "runs": None, "seed": 1, "log.inner.depth": None, "search.pop_size": 10}
    cfg = load_config(Train, path, overrides)
    assert cfg.search.max_evals == 500  # override beats file
    assert cfg.runs == 4 and cfg.log.inner.depth == 9  # None overrides are ignored; file beats default
    assert cfg.seed == 1 and cfg.search.pop_size == 10
    assert cfg.search.k == 20 and cfg.search.mutation_rate == 0.1  # untouched: file, then default


def test_override_a_section_with_a_table_merges(tmp_path):
    cfg = load_config(Train, write(tmp_path, FILE), {"search": {"k": 3}, "log.inner": {"depth": 2}})
    assert cfg.search.k == 3 and cfg.search.max_evals == 1000
    assert cfg.log.inner.depth == 2


def test_override_without_file_does_not_change_defaults():
    assert load_config(Train, None, {"log.name": "x"}).log.name == "x"
    assert Train().log.name == "run"


def test_override_errors(tmp_path):
    assert error(load_config, Train, None, {"search.popsize": 5}) == (
        "unknown key 'search.popsize' in overrides; allowed: k, max_evals, method, mutation_rate, pair, pop_size, sizes"
    )
    assert error(load_config, Train, None, {"serach.k": 5}).startswith("unknown key 'serach.k' in overrides; allowed:")
    assert error(load_config, Train, None, {"runs.x": 5}) == "unknown key 'runs.x' in overrides; 'runs' is not a table"
    assert error(load_config, Train, None, {"search.k": "5"}).startswith("config key 'search.k' must be an integer")
    assert error(load_config, Train, None, {"search.k": True}).startswith("config key 'search.k' must be an integer")
    assert error(load_config, Train, write(tmp_path, "search = 3\n"), {"search.k": 1}).startswith(
        "config key 'search' must be a table, got 3 (int)"
    )
    assert "'search.x'" in error(load_config, Train, None, {"search": {"x": 1}})


def test_unknown_or_mistyped_key_in_file(tmp_path):
    assert error(load_config, Train, write(tmp_path, "[search]\npopsize = 3\n")).startswith(
        "unknown key 'search.popsize' in config; allowed:"
    )
    assert error(load_config, Train, write(tmp_path, '[log]\nverbose = "yes"\n')).startswith(
        "config key 'log.verbose' must be a boolean"
    )


def test_load_toml_errors(tmp_path):
    missing = str(tmp_path / "x.toml")
    assert error(load_toml, missing) == f"config file {missing!r} not found"
    assert error(load_toml, str(tmp_path)) == f"config file {str(tmp_path)!r} is a directory, not a TOML file"
    bad = write(tmp_path, "runs = \n[search\n")
    assert error(load_toml, bad).startswith(f"config file {bad!r} is not valid TOML: ")
    (tmp_path / "latin1.toml").write_bytes(b'name = "caf\xe9"\n')
    assert "is not valid TOML: not UTF-8" in error(load_toml, tmp_path / "latin1.toml")
    assert load_toml(write(tmp_path, "a = 1\n[b]\nc = [1, 2]\n")) == {"a": 1, "b": {"c": [1, 2]}}


def test_read_error_is_a_usage_error(tmp_path, monkeypatch):
    path = write(tmp_path, "a = 1\n")

    def refuse(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr("torchbc.experiment.config.open", refuse, raising=False)
    assert error(load_toml, path) == f"cannot read config file {path!r}: Permission denied"


@pytest.mark.skipif(not hasattr(os, "geteuid") or os.geteuid() == 0, reason="root can read any file")
def test_unreadable_file(tmp_path):
    path = write(tmp_path, "a = 1\n")
    os.chmod(path, 0)
    try:
        assert error(load_toml, path).startswith(f"cannot read config file {path!r}: ")
    finally:
        os.chmod(path, 0o600)


# --- writing, hashing and round trips ----------------------------------------------


def test_to_dict_is_plain_and_json_friendly():
    d = to_dict(Train(search=Search(sizes=(1, 2))))
    assert d["search"]["sizes"] == [1, 2] and d["search"]["pair"] == [0.5, "a"]
    assert d["log"]["inner"] == {"depth": 1} and d["seed"] is None
    assert json.loads(json.dumps(d)) == d


def test_dump_toml_layout():
    cfg = Train(runs=2, search=Search(sizes=(1, 2), pair=(0.1, 'q"\\\n\x7f')), log=Log(tags=["a"]))
    assert dump_toml(cfg) == (
        "runs = 2\n"
        "\n[search]\n"
        "pop_size = 250\nk = 15\nmax_evals = 250000\nmutation_rate = 0.1\n"
        'method = "novelty"\nsizes = [1, 2]\npair = [0.1, "q\\"\\\\\\n\\u007f"]\n'
        "\n[log]\n"
        'name = "run"\nverbose = false\ntags = ["a"]\n'
        "\n[log.inner]\n"
        "depth = 1\n"
        "\n[opt]\n"
        "lr = 0.1\n"
    )  # seed, scale and log.every are None: left out
    assert from_dict(Train, tomllib.loads(dump_toml(cfg))) == cfg


def test_dump_toml_floats_are_exact():
    for x in [0.1, 1 / 3, 1e300, 5e-324, -0.0, 1e16, float("inf"), float("-inf")]:
        cfg = Train(search=Search(mutation_rate=x))
        back = from_dict(Train, tomllib.loads(dump_toml(cfg)))
        assert repr(back.search.mutation_rate) == repr(x)


def test_result_hash():
    h = result_hash(Train(), ())
    assert len(h) == 64 and int(h, 16) >= 0
    assert result_hash(Train(), ()) == h
    assert result_hash(Train(search=Search(k=16)), ()) != h
    assert result_hash(Train(scale=1.0), ()) != result_hash(Train(scale=None), ())


def test_the_committed_evaluation_carries_the_hash_of_its_saved_settings():
    # A resume compares the saved settings' hash with the checkpoint's; the committed summary holds it. The
    # distance mode setting (search.distances) is gone: distances have one order (design §3.3).
    from torchbc.experiment import evaluate
    from torchbc.experiment.settings import EvalConfig

    with pytest.raises(UsageError, match="unknown key 'search.distances'"):
        from_dict(EvalConfig, {"search": {"distances": "exact"}})
    folder = os.path.join(ROOT, "results", "paper_v2", "complex")
    with open(os.path.join(folder, "config.toml"), encoding="utf-8") as f:
        assert "distances" not in f.read()
    with open(os.path.join(folder, "summary.json"), encoding="utf-8") as f:
        committed = json.load(f)["result_hash"]
    saved = saved_settings(os.path.join(folder, "config.toml"))  # as a resume reads it
    assert evaluate.result_hash(load_config(EvalConfig, None, None, saved)) == committed


def test_hidden_bias_came_later_and_saved_configs_without_it_mean_false(tmp_path) -> None:
    """dnn.hidden_bias (design §4.4) is new in 0.3: a saved [dnn] without it was made without hidden biases,
    and a saved config without [dnn] with torchbc 0.1's DNN (LEGACY_DNN); at false it is left out of the hash,
    so the 0.2 folders' checkpoints and summaries still match; today's default (true) changes the hash."""
    from torchbc.core.controllers import DNN_0_2, LEGACY_DNN, DNNConfig
    from torchbc.experiment import evaluate
    from torchbc.experiment.checkpoint import result_settings
    from torchbc.experiment.settings import EvalConfig

    on, off = EvalConfig(), EvalConfig(dnn=DNNConfig(hidden_bias=False))
    assert on.dnn.hidden_bias is True
    assert "dnn.hidden_bias" not in result_settings(off, evaluate.NOT_RESULTS)
    assert result_settings(on, evaluate.NOT_RESULTS)["dnn.hidden_bias"] is True
    assert evaluate.result_hash(on) != evaluate.result_hash(off)
    folder = os.path.join(ROOT, "results", "paper_v2", "complex")  # made by 0.2
    with open(os.path.join(folder, "config.toml"), encoding="utf-8") as f:
        assert "[dnn]" in f.read()
    cfg = load_config(EvalConfig, None, None, saved_settings(os.path.join(folder, "config.toml")))
    assert {k: getattr(cfg.dnn, k) for k in DNN_0_2} == DNN_0_2
    (tmp_path / "old.toml").write_text('targets = ["simple"]\n')  # 0.1: no [dnn] at all
    cfg = load_config(EvalConfig, None, None, saved_settings(str(tmp_path / "old.toml")))
    assert {k: getattr(cfg.dnn, k) for k in LEGACY_DNN} == LEGACY_DNN
    (tmp_path / "new.toml").write_text("[dnn]\nhidden_bias = true\ninit_weight = 5.0\n")  # a key given stays
    cfg = load_config(EvalConfig, None, None, saved_settings(str(tmp_path / "new.toml")))
    assert (cfg.dnn.hidden_bias, cfg.dnn.init_weight) == (True, 5.0)


ints = st.integers(-(2**63), 2**63 - 1)
floats = st.floats(allow_nan=False)
searches = st.builds(
    Search,
    pop_size=ints,
    k=ints,
    max_evals=ints,
    mutation_rate=floats,
    method=st.sampled_from(["novelty", "objective", "random"]),
    sizes=st.lists(ints, max_size=4).map(tuple),
    pair=st.tuples(floats, st.text(max_size=10)),
)
logs = st.builds(
    Log,
    name=st.text(max_size=10),
    verbose=st.booleans(),
    every=st.none() | ints,
    tags=st.lists(st.text(max_size=5), max_size=3),
    inner=st.builds(Inner, depth=ints),
)
trains = st.builds(
    Train,
    runs=ints,
    seed=st.none() | ints,
    scale=st.none() | floats,
    search=searches,
    log=logs,
    opt=st.builds(Positive, lr=st.floats(min_value=0, exclude_min=True, allow_infinity=False)),
)


@given(trains)
def test_round_trip_dict(cfg):
    assert from_dict(Train, to_dict(cfg)) == cfg
    assert from_dict(Train, json.loads(json.dumps(to_dict(cfg)))) == cfg


@given(trains)
def test_round_trip_toml(cfg):
    back = from_dict(Train, tomllib.loads(dump_toml(cfg)))
    assert back == cfg
    assert result_hash(back, ()) == result_hash(cfg, ())
