"""What train.py and evaluate.py add to TensorBoard beside their scalars: the figures they
draw (as images) and the run's settings with its headline results (as hparams), so
`tensorboard --logdir runs` shows everything a run wrote.

Figures are rendered with matplotlib's Agg canvas (no pyplot, no window). Settings
are flattened to dotted keys (`search.max_evals`), lists joined with commas.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np


def figure_array(fig: Any) -> np.ndarray:
    """uint8 [H, W, 3]: the RGB pixels of a matplotlib Figure, as savefig would draw it at its dpi."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    return np.asarray(canvas.buffer_rgba())[:, :, :3].copy()


def add_figure(writer: Any, tag: str, fig: Any) -> None:
    """The figure as an image summary (step 0)."""
    writer.add_image(tag, figure_array(fig), 0, dataformats="HWC")


def flatten(settings: Mapping[str, Any], prefix: str = "") -> dict[str, "int | float | str | bool"]:
    """{dotted key: value} of nested settings, with the types TensorBoard's hparams take."""
    out: dict[str, int | float | str | bool] = {}
    for k, v in settings.items():
        key = f"{prefix}{k}"
        if isinstance(v, Mapping):
            out.update(flatten(v, key + "."))
        elif isinstance(v, (list, tuple)):
            out[key] = ", ".join(str(x) for x in v)
        elif v is None:
            out[key] = ""
        elif isinstance(v, (bool, int, float, str)):
            out[key] = v
        else:
            out[key] = str(v)
    return out


def add_hparams(writer: Any, settings: Mapping[str, Any], metrics: Mapping[str, "float | None"]) -> None:
    """The settings (flattened) and the headline metrics as one hparams session in the writer's folder.

    Metrics that are None (e.g. mean evaluations to solve when nothing was solved) are left out.
    """
    hp = flatten(settings)
    m = {k: float(v) for k, v in metrics.items() if v is not None}
    writer.add_hparams(hp, m, run_name=".")  # ".": in the writer's own folder, not a timestamped one
