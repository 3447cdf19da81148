"""The learner registry: every BC learner by the name train.py, evaluate.py and configs use.

An entry says which scikit-learn transformer learns the BC, which of its
constructor parameters are settings (the `[learners.<name>]` table of a config:
their types and defaults come from the constructor's signature, their allowed
ranges from its `_parameter_constraints`, so they are declared once, in the
learner), and which `evaluate.py` method searches with the learned BC.

A learner class provides, besides scikit-learn's `fit`/`transform`:

- `to_bc()`: the `torchbc.core.bcs.BC` the search uses;
- `state_tensors() -> (tensors, fitted)`: its fitted state as named tensors and
  JSON-able facts (what `save_learner` writes), and `load_state(tensors, fitted)`,
  the inverse, which raises ValueError on anything that does not fit;
- optionally `fit_summary() -> dict` (facts for train.py's summary) and
  `check_settings()` (checks beyond `_parameter_constraints`).

Register a new one with `register_learner(MyLearner, name="mine", method="ns_mine")`, or by
reference, `register_learner("mypackage.mine:MyLearner", ...)`: the class is then imported the
first time it is needed (fitting, loading, its settings), so a run that never uses a learner
never imports it, nor scikit-learn (≈ 1 s of a CLI's start-up, measured; design §3.3).
"""

from __future__ import annotations

import dataclasses
import inspect
from dataclasses import dataclass
from functools import cached_property
from typing import Any, get_type_hints

from torchbc.errors import UsageError
from torchbc.registry import Registry, load_reference

RUNTIME_PARAMS = ("device", "log_dir", "progress")
"""Constructor parameters that say where and how a learner runs, never what it learns."""


@dataclass(frozen=True)
class LearnerEntry:
    """One registered learner (see the module docstring)."""

    name: str
    source: "type | str"  # the class, or "module:QualName", imported on first use (`cls`)
    method: str
    declared: "tuple[str, ...] | None" = None  # the settings; None: every non-runtime constructor parameter
    default: bool = True
    fit_unused: tuple[str, ...] = ()  # settings that `fit` never reads (only `partial_fit` does): never a result of it

    @cached_property
    def cls(self) -> type:
        """The learner class (imported here the first time when registered by reference)."""
        return _resolve(self.source)

    @cached_property
    def settings(self) -> tuple[str, ...]:
        """The constructor parameters that are settings (`[learners.<name>]` keys)."""
        if self.declared is not None:
            return self.declared
        params = inspect.signature(self.cls.__init__).parameters
        return tuple(p for p in params if p != "self" and p not in RUNTIME_PARAMS)

    @cached_property
    def settings_class(self) -> type:
        """A frozen dataclass of the settings, with the constructor's types and defaults; it checks its values."""
        sig = inspect.signature(self.cls.__init__)
        hints = get_type_hints(self.cls.__init__)
        fields = [(n, hints.get(n, Any), dataclasses.field(default=sig.parameters[n].default)) for n in self.settings]
        entry = self

        def post_init(obj: Any) -> None:
            entry.make(**{n: getattr(obj, n) for n in entry.settings})

        return dataclasses.make_dataclass(
            f"{self.cls.__name__}Settings",
            fields,
            frozen=True,
            namespace={"__post_init__": post_init, "__doc__": f"Settings of the {self.name!r} learner."},
        )

    def make(self, **params: Any) -> Any:
        """A new, unfitted learner with `params`; a bad name or value is a UsageError naming it."""
        est = self.cls()
        allowed = est.get_params()
        bad = sorted(set(params) - set(allowed))
        if bad:
            raise UsageError(
                f"unknown setting {bad[0]!r} for learner {self.name!r}; allowed: {', '.join(sorted(allowed))}"
            )
        est.set_params(**params)
        try:
            est._validate_params()
            if hasattr(est, "check_settings"):
                est.check_settings()
        except (ValueError, TypeError) as e:
            raise UsageError(f"learner {self.name!r}: {str(e).splitlines()[0]}") from None
        return est


LEARNERS: Registry[LearnerEntry] = Registry("learner")
"""The learners by name; an entry registered by reference imports its class on first use (`LearnerEntry.cls`),
so the registry can list names and methods without importing any learner (nor scikit-learn)."""


def _resolve(source: "type | str") -> type:
    return load_reference(source) if isinstance(source, str) else source


def register_learner(
    cls: "type | str",
    *,
    name: str,
    method: str,
    settings: "tuple[str, ...] | None" = None,
    default: bool = False,
    replace: bool = False,
    fit_unused: tuple[str, ...] = (),
) -> LearnerEntry:
    """Add a learner class, or a "module:QualName" reference to one, to the registry; `settings` defaults
    to every non-runtime constructor parameter."""
    if isinstance(cls, str) and (cls.count(":") != 1 or not all(cls.split(":"))):
        raise UsageError(f"learner {name!r}: reference {cls!r} is not of the form 'package.module:ClassName'")
    declared = None if settings is None else tuple(settings)
    entry = LearnerEntry(
        name=name, source=cls, method=method, declared=declared, default=default, fit_unused=tuple(fit_unused)
    )
    LEARNERS.register(name, entry, replace=replace)
    return entry


def get_learner(name: str) -> LearnerEntry:
    """The registered learner called `name`; UsageError listing the known ones otherwise."""
    return LEARNERS.get(name)


def learner_name(est: Any) -> str:
    """The registry name of a learner instance."""
    for entry in LEARNERS.values():
        if type(est) is entry.cls:
            return entry.name
    raise UsageError(f"{type(est).__name__} is not a registered learner; known: {', '.join(LEARNERS)}")


def make_learner(name: str, **params: Any) -> Any:
    """A new, unfitted learner of the registered `name` with `params` (unknown ones are an error)."""
    return get_learner(name).make(**params)


def default_learners() -> tuple[str, ...]:
    """The learners train.py fits when none are named."""
    return tuple(n for n, e in LEARNERS.items() if e.default)
