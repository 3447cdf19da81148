"""BC diagnostics: `python -m torchbc.diagnose` (issue 15 §2; docs/diagnostics.md).

Short searches with every BC on held-out test tasks, watched generation by
generation: coverage of the maze, neighbourhood preservation, novelty against
progress, archive uniformity, and (for a task stream) the drift of its BC. The
measures are `torchbc.analysis.diagnostics`, the pipeline
`torchbc.experiment.diagnose`, the command line `torchbc.cli.diagnose`.

    from torchbc.diagnose import DiagnoseConfig, Collector
"""

from __future__ import annotations

from torchbc.experiment.diagnose import Collector, DiagnoseConfig, run_diagnosis

__all__ = ["Collector", "DiagnoseConfig", "run_diagnosis"]
