"""Statistics of a task stream: the trailing-window solved curve and the stream's segments."""

from __future__ import annotations

import numpy as np


def window_curve(solved: np.ndarray, window: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(fraction, stderr, n) at every task index i over tasks max(0, i − window + 1) .. i (a trailing window)."""
    s = np.asarray(solved, dtype=np.float64)
    c = np.concatenate([[0.0], np.cumsum(s)])
    i = np.arange(s.size)
    lo = np.maximum(0, i - window + 1)
    n = i - lo + 1
    p = (c[i + 1] - c[lo]) / n
    return p, np.sqrt(p * (1 - p) / n), n


def segment_edges(tasks: int, segments: int) -> list[tuple[int, int]]:
    """[lo, hi) of each segment: `segments` near-equal consecutive parts (fewer if there are fewer tasks)."""
    k = min(segments, tasks)
    edges = [s * tasks // k for s in range(k + 1)]
    return list(zip(edges[:-1], edges[1:]))
