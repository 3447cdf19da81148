"""Pictures of maze tasks, like the paper's Figure 3 (matplotlib, Agg canvas).

Walls are dark squares, trees green squares, the box's free cells white and the
open plane around it light grey; the start is a triangle pointing along the
start heading, the goal a star, and a trace's trajectory a line through the
cells it visited. Figures are drawn on their own Agg canvas, without pyplot, so
importing this module never changes matplotlib's global backend.
"""

from __future__ import annotations

import dataclasses
import os
from typing import IO

import numpy as np

from torchbc.errors import UsageError
from torchbc.maze.generate import TREE, WALL, Maze

FORMATS = {".png": "png", ".svg": "svg", ".pdf": "pdf"}
MARGIN = 3  # cells of open plane shown around the box of an open maze
MAX_WINDOW = 4001  # most cells drawn across (a 2000-step walk from the start fits)

_FREE_BOX = (1.0, 1.0, 1.0)
_FREE_PLANE = (0.95, 0.95, 0.95)
_WALL = (0.18, 0.18, 0.2)
_TREE = (0.2, 0.6, 0.25)
_START_MARKERS = ("^", ">", "v", "<")  # N, E, S, W


def check_format(path: str, flag: str = "--out") -> str:
    """The image format named by `path`'s suffix, or a `UsageError` listing the allowed ones."""
    ext = os.path.splitext(path)[1].lower()
    if ext not in FORMATS:
        raise UsageError(f"{flag} {path!r} has suffix {ext or '(none)'!r}; allowed: {', '.join(FORMATS)}")
    return FORMATS[ext]


def trajectory(trace: dict) -> np.ndarray:
    """int64 [n_steps + 1, 2]: the cells of a trace, before each action and at the end."""
    pts = [(st["x"], st["y"]) for st in trace["steps"]] + [tuple(trace["final"])]
    return np.asarray(pts, dtype=np.int64).reshape(-1, 2)


def view_window(maze: Maze, points: "np.ndarray | None" = None, margin: int = MARGIN) -> tuple[int, int, int, int]:
    """(xmin, ymin, xmax, ymax), inclusive, of the cells to draw.

    A closed maze shows the box and its ring. An open maze shows `margin` more
    cells of plane on each side, grown to keep every point of `points`
    ([n, 2] cells) at least one cell from the edge.
    """
    n = maze.size
    b = maze.box
    ring_closed = bool(b[0, :].all() and b[-1, :].all() and b[:, 0].all() and b[:, -1].all())
    m = 0 if ring_closed else margin
    x0, y0, x1, y1 = -1 - m, -1 - m, n + m, n + m
    if points is not None and len(points):
        x0 = min(x0, int(points[:, 0].min()) - 1)
        y0 = min(y0, int(points[:, 1].min()) - 1)
        x1 = max(x1, int(points[:, 0].max()) + 1)
        y1 = max(y1, int(points[:, 1].max()) + 1)
    return x0, y0, x1, y1


def window_cells(maze: Maze, window: tuple[int, int, int, int]) -> np.ndarray:
    """uint8 [H, W] over `window` (row y - ymin): 0 free, 1 wall, 2 tree."""
    x0, y0, x1, y1 = window
    ex0, ey0, ex1, ey1 = maze.extent
    if not (ex0 <= x0 and ey0 <= y0 and x1 <= ex1 and y1 <= ey1):
        # Trees are a hash of (task, x, y), so a wider extent agrees with the narrower one.
        ext = (min(x0, ex0), min(y0, ey0), max(x1, ex1), max(y1, ey1))
        maze = dataclasses.replace(maze, extent=ext)
        ex0, ey0 = ext[:2]
    return maze.grid[y0 - ey0 : y1 - ey0 + 1, x0 - ex0 : x1 - ex0 + 1]


def render_maze(maze: Maze, trace: "dict | None" = None, margin: int = MARGIN, size_in: float = 6.0, dpi: int = 150):
    """A matplotlib `Figure` (on an Agg canvas) of `maze`, with `trace`'s trajectory if given.

    `trace` is a trace object as written by `torchbc maze trace`
    (its maze is assumed to be `maze`).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.ticker import MaxNLocator

    points = trajectory(trace) if trace is not None else None
    window = view_window(maze, points, margin)
    x0, y0, x1, y1 = window
    if max(x1 - x0, y1 - y0) + 1 > MAX_WINDOW:
        raise UsageError(
            f"the trajectory spans {max(x1 - x0, y1 - y0) + 1} cells; allowed: at most {MAX_WINDOW} cells across"
        )
    cells = window_cells(maze, window)
    h, w = cells.shape

    ys, xs = np.mgrid[y0 : y1 + 1, x0 : x1 + 1]
    in_box = (xs >= 0) & (xs < maze.size) & (ys >= 0) & (ys < maze.size)
    img = np.empty((h, w, 3))
    img[:] = _FREE_PLANE
    img[in_box] = _FREE_BOX
    img[cells == WALL] = _WALL
    img[cells == TREE] = _TREE

    fig = Figure(figsize=(size_in, size_in + 0.6), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = fig.add_axes((0.08, 0.1, 0.88, 0.8))
    ax.imshow(img, origin="lower", extent=(x0 - 0.5, x1 + 0.5, y0 - 0.5, y1 + 0.5), interpolation="nearest")
    ax.set_xlim(x0 - 0.5, x1 + 0.5)
    ax.set_ylim(y0 - 0.5, y1 + 0.5)
    ax.set_aspect("equal")
    ax.tick_params(labelsize=7, length=2)
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.yaxis.set_major_locator(MaxNLocator(integer=True))

    # Marker sizes follow the drawn cell size, within readable bounds.
    cell_pt = size_in * 0.88 * 72 / max(w, h)
    mark = float(np.clip(cell_pt * 0.9, 5.0, 16.0))
    handles = []
    if points is not None:
        lw = float(np.clip(cell_pt * 0.22, 0.7, 2.2))
        ax.plot(points[:, 0], points[:, 1], color="#1f6fd1", lw=lw, alpha=0.8, solid_joinstyle="round", zorder=2)
        ax.plot(*points[-1], marker="o", ms=mark * 0.6, color="#1f6fd1", mec="white", mew=0.5, zorder=3)
        handles += [Line2D([], [], color="#1f6fd1", lw=1.5, marker="o", ms=4, markevery=[1], label="trajectory, end")]
    sx, sy = maze.start
    ax.plot(sx, sy, marker=_START_MARKERS[maze.heading], ms=mark, color="#e03a1e", mec="black", mew=0.5, zorder=4)
    gx, gy = maze.goal
    ax.plot(gx, gy, marker="*", ms=mark * 1.4, color="#ffc61a", mec="black", mew=0.6, zorder=4)
    handles = (
        [
            Line2D(
                [],
                [],
                ls="",
                marker=_START_MARKERS[maze.heading],
                ms=7,
                color="#e03a1e",
                mec="black",
                mew=0.5,
                label="start",
            ),
            Line2D([], [], ls="", marker="*", ms=9, color="#ffc61a", mec="black", mew=0.6, label="goal"),
            Line2D([], [], ls="", marker="s", ms=7, color=_WALL, label="wall"),
        ]
        + ([Line2D([], [], ls="", marker="s", ms=7, color=_TREE, label="tree")] if maze.forest else [])
        + handles
    )
    fig.legend(handles=handles, loc="lower center", ncol=len(handles), frameon=False, fontsize=8)

    title = f"{maze.domain}   seed {maze.seed}   complexity {maze.complexity}"
    if trace is not None:
        n = len(trace["steps"])
        who = f"{trace.get('policy', 'policy')} policy" + (
            f" (seed {trace['policy_seed']})" if "policy_seed" in trace else ""
        )
        title += f"\n{who}: {n} steps, " + ("reached the goal" if trace["success"] else "did not reach the goal")
    ax.set_title(title, fontsize=10)
    return fig


def save_figure(fig, f: "IO[bytes] | str", fmt: str = "png") -> None:
    """Write `fig` to the binary file (or path) `f` in format `fmt`."""
    fig.savefig(f, format=fmt, dpi=fig.dpi)
