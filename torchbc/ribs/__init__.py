"""pyribs integration (the optional `ribs` extra: `pip install 'torchbc[ribs]'`, ribs >= 0.12).

Searches torchbc's maze tasks with pyribs' archives, emitters and schedulers,
with torchbc's simulator and BCs as the objective and measures:

- `FeedForwardController` (`controller`): a fixed-topology net whose weights
  are the flat solution vector pyribs' emitters search, tabulated into a
  `TablePolicy` over every sensor state;
- `MazeTask` (`task`): a maze as an objective/measure function, storing each
  behaviour's SPIRIT vector in the archive's `spirit` extra field;
- measure maps (`measures`): SPIRIT or I2S/XS-weighted SPIRIT through a fixed
  random projection (`ProjectedSpirit`), the autoencoder's code
  (`AutoencoderCode`), a small BC such as `xy` (`BCMeasures`), random (`RandomMeasures`);
- archives and `refit` (`archive`): ProximityArchive / CVTArchive for a task,
  threshold calibration, and refitting a learned BC on the archive with the
  archive re-embedded in place;
- `es_emitters`, `scheduler`, `run` (`run`): CMA-ES emitters and the ask/tell
  loop with torchbc's evaluation count.

Nothing in torchbc outside this package imports pyribs; importing this package
does not either (the archive and emitter helpers import it when called).
"""

from __future__ import annotations

from torchbc.ribs.archive import (
    RefitReport,
    calibrate_threshold,
    cvt_archive,
    mean_knn_distance,
    measure_ranges,
    novelty_archive,
    refit,
    require_ribs,
)
from torchbc.ribs.controller import FeedForwardController
from torchbc.ribs.measures import (
    AutoencoderCode,
    BCMeasures,
    MeasureMap,
    ProjectedSpirit,
    RandomMeasures,
    measures_for,
)
from torchbc.ribs.run import RunLog, es_emitters, run, scheduler
from torchbc.ribs.task import SPIRIT_FIELD, Evaluation, MazeTask

__all__ = [
    "SPIRIT_FIELD",
    "AutoencoderCode",
    "BCMeasures",
    "Evaluation",
    "FeedForwardController",
    "MazeTask",
    "MeasureMap",
    "ProjectedSpirit",
    "RandomMeasures",
    "RefitReport",
    "RunLog",
    "calibrate_threshold",
    "cvt_archive",
    "es_emitters",
    "mean_knn_distance",
    "measure_ranges",
    "measures_for",
    "novelty_archive",
    "refit",
    "require_ribs",
    "run",
    "scheduler",
]
