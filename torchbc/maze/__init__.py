"""Generative maze domains (design §1): registry, generation, export and rendering."""

from torchbc.maze.domains import DOMAINS, Domain, get_domain, register_domain
from torchbc.maze.generate import FREE, TREE, WALL, Maze, generate_maze, shortest_path_length

__all__ = [
    "DOMAINS",
    "Domain",
    "get_domain",
    "register_domain",
    "FREE",
    "TREE",
    "WALL",
    "Maze",
    "generate_maze",
    "shortest_path_length",
]
