"""The generative maze domains of design §1, looked up by the names the CLI uses.

A `Domain` is a frozen description of a generative model of mazes; `Domain.task(seed)`
draws one task from it. The seven domains of the paper are registered by name;
users add their own with `register_domain`.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

from torchbc.errors import UsageError, check_choice, check_int_range
from torchbc.maze.generate import Maze, generate_maze
from torchbc.registry import Registry
from torchbc.sensors import GOAL_FRAMES, n_sensors


@dataclass(frozen=True)
class Domain:
    """A generative model of mazes (design §1).

    Attributes:
        name: the registry key, used on the command line.
        min_complexity: rejection-sample until the BFS start→goal path has at
            least this many moves (0: no minimum). `complex` uses 80.
        open: remove the ring cells bordering the start chamber, so the agent
            can leave the box onto the plane.
        forest: cells outside the box that are not walls hold a tree with
            probability `p_tree`; the agent gets six tree sensors.
        p_tree: tree probability for forest domains.
        size: side of the square maze box, in cells.
        n_walls: internal walls made by recursive division.
        max_attempts: how many rejected mazes before giving up on a seed.
        goal_frame: how the four goal sensors are centred (design §2):
            "egocentric" (front, right, back, left of the agent's heading; the
            default) or "compass" (north, east, south, west, whatever the
            heading). A sensor option only: the mazes are keyed by `name`, so
            `with_goal_frame` gives the same mazes sensed differently.
    """

    name: str
    min_complexity: int = 0
    open: bool = False
    forest: bool = False
    p_tree: float = 0.25
    size: int = 20
    n_walls: int = 5
    max_attempts: int = 100_000
    goal_frame: str = "egocentric"

    def __post_init__(self) -> None:
        check_choice(f"domain {self.name!r} goal_frame", self.goal_frame, GOAL_FRAMES)
        check_int_range(f"domain {self.name!r} size", self.size, 3, 200)
        check_int_range(f"domain {self.name!r} n_walls", self.n_walls, 0, 64)
        check_int_range(f"domain {self.name!r} min_complexity", self.min_complexity, 0, None)
        if not 0.0 <= self.p_tree <= 1.0:
            raise UsageError(f"domain {self.name!r} p_tree={self.p_tree} is out of range; allowed: 0 to 1")

    def with_goal_frame(self, goal_frame: str) -> "Domain":
        """This domain with its goal sensors in `goal_frame` (same name, so the same mazes)."""
        return self if goal_frame == self.goal_frame else replace(self, goal_frame=goal_frame)

    @property
    def n_sensors(self) -> int:
        """Number of binary sensors: 10, or 16 with tree sensors."""
        return n_sensors(self.forest)

    @property
    def n_states(self) -> int:
        """Number of sensor states, 2**n_sensors (1024, or 65536 in forests)."""
        return 1 << self.n_sensors

    def task(self, seed: int, max_steps: int = 200) -> Maze:
        """The task (maze) for `seed`; the same (domain, seed) always gives the same maze."""
        return generate_maze(self, seed, max_steps=max_steps)

    def tasks(self, seeds: "range | list[int]", max_steps: int = 200) -> list[Maze]:
        """The tasks for each seed, in order."""
        return [self.task(s, max_steps=max_steps) for s in seeds]


def _check_domain(name: str, domain: object) -> None:
    if not isinstance(domain, Domain) or domain.name != name:
        raise UsageError(f"domain {name!r}: the entry must be a Domain called {name!r}, got {domain!r}")


DOMAINS: Registry[Domain] = Registry("domain", _check_domain)


def register_domain(domain: Domain, *, replace: bool = False) -> Domain:
    """Add `domain` to the registry under `domain.name` and return it (a taken name is an error unless `replace`)."""
    return DOMAINS.register(getattr(domain, "name", None), domain, replace=replace)


def get_domain(name: "str | Domain") -> Domain:
    """The registered domain called `name` (a `Domain` is returned as is)."""
    return name if isinstance(name, Domain) else DOMAINS.get(name)


for _d in (
    Domain("simple"),
    Domain("complex", min_complexity=80),
    Domain("simple_open", open=True),
    Domain("complex_open", min_complexity=80, open=True),
    Domain("simple_forest", forest=True),
    Domain("simple_open_forest", open=True, forest=True),
    Domain("complex_open_forest", min_complexity=80, open=True, forest=True),
):
    register_domain(_d)

PAPER_SOURCES = {
    "simple": ("complex",),
    "complex": ("complex",),
    "simple_open": ("complex",),
    "complex_open": ("complex",),
    "simple_open_forest": ("simple_forest", "simple_open_forest"),
    "complex_open_forest": ("simple_forest", "simple_open_forest"),
}
"""Which source domains' learned BCs the paper used on each target (design §8)."""
