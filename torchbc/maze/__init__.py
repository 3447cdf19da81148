"""Generative maze domains (SPEC §1): registry, generation, export and rendering."""

from torchbc.maze.domains import (
    ACTION_FORWARD,
    ACTION_LEFT,
    ACTION_NAMES,
    ACTION_RIGHT,
    DOMAINS,
    HEADING_VECTORS,
    HEADINGS,
    N_ACTIONS,
    Domain,
    get_domain,
    register_domain,
)
from torchbc.maze.generate import FREE, TREE, WALL, Maze, generate_maze, shortest_path_length

__all__ = [
    "ACTION_FORWARD", "ACTION_LEFT", "ACTION_NAMES", "ACTION_RIGHT", "DOMAINS", "HEADINGS",
    "HEADING_VECTORS", "N_ACTIONS", "Domain", "get_domain", "register_domain", "FREE", "TREE",
    "WALL", "Maze", "generate_maze", "shortest_path_length",
]
