"""Frames of a maze env: an RGB picture (through `torchbc.maze.render`) or a text grid.

The RGB frame is `torchbc.maze.render.render_maze`'s Figure-3-style picture
(walls, trees, start, goal, the trajectory so far) with the agent drawn as a
triangle pointing along its heading; the text frame uses the same window of
cells (`view_window`, `window_cells`), so both show the same part of the plane.
"""

from __future__ import annotations

import numpy as np

from torchbc.maze.generate import TREE, WALL, Maze
from torchbc.maze.render import render_maze, view_window, window_cells
from torchbc.sensors import HEADINGS

_AGENT_MARKERS = ("^", ">", "v", "<")  # N, E, S, W
_AGENT_CHARS = "^>v<"


def _trace(path: "list[tuple[int, int]]", pose: tuple[int, int, int], success: bool) -> dict:
    """A minimal trace object for `render_maze`: the cells visited before each action, and the final one."""
    return {"steps": [{"x": x, "y": y} for x, y in path], "final": list(pose[:2]), "success": success}


def rgb_frame(
    maze: Maze,
    pose: tuple[int, int, int],
    path: "list[tuple[int, int]]",
    title: str,
    success: bool = False,
    size_in: float = 6.0,
    dpi: int = 80,
) -> np.ndarray:
    """uint8 [H, W, 3]: the maze, the cells in `path` then `pose`'s cell as a line, and the agent at `pose`."""
    fig = render_maze(maze, _trace(path, pose, success) if path else None, size_in=size_in, dpi=dpi)
    ax = fig.axes[0]
    x, y, h = pose
    ax.plot(x, y, marker=_AGENT_MARKERS[h], ms=9, color="#1f6fd1", mec="white", mew=0.8, zorder=5)
    ax.set_title(title, fontsize=9)
    canvas = fig.canvas
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[:, :, :3].copy()


def ansi_frame(maze: Maze, pose: tuple[int, int, int], path: "list[tuple[int, int]]", header: str) -> str:
    """A text picture: `#` wall, `T` tree, `.` free box cell, blank open plane, `G` goal, `o` visited, `^>v<` the agent.

    North is up. The first line is `header`.
    """
    x, y, h = pose
    pts = np.asarray(list(path) + [(x, y)], dtype=np.int64).reshape(-1, 2)
    window = view_window(maze, pts)
    x0, y0, x1, y1 = window
    cells = window_cells(maze, window)
    chars = np.full(cells.shape, " ", dtype="<U1")
    ys, xs = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
    chars[(xs >= 0) & (xs < maze.size) & (ys >= 0) & (ys < maze.size)] = "."
    chars[cells == WALL] = "#"
    chars[cells == TREE] = "T"
    for px, py in path:
        chars[py - y0, px - x0] = "o"
    gx, gy = maze.goal
    chars[gy - y0, gx - x0] = "G"
    chars[y - y0, x - x0] = _AGENT_CHARS[h]
    rows = ["".join(r).rstrip() for r in chars[::-1]]
    return "\n".join([header.replace("\n", "; "), *rows]) + "\n"


def frame_title(maze: Maze, steps: int, max_steps: int, pose: tuple[int, int, int]) -> str:
    """Two lines naming the task, the step and the pose (the text frame puts them on one)."""
    x, y, h = pose
    return (
        f"{maze.domain} task {maze.seed}, step {steps}/{max_steps}\n"
        f"agent ({x}, {y}) facing {HEADINGS[h]}, goal ({maze.goal[0]}, {maze.goal[1]})"
    )
