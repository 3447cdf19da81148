"""The task stream: `python -m torchbc.stream` (issue 15 §1; docs/incremental.md).

Novelty search on a stream of test tasks whose learned BC is updated with
`partial_fit` after every wave, beside plain SPIRIT and (with --bcs) the
train.py learner kept frozen. The pipeline is `torchbc.experiment.stream`, the
command line `torchbc.cli.stream`.

    from torchbc.stream import StreamConfig, run_stream
"""

from __future__ import annotations

from torchbc.experiment.stream import StreamConfig, load_start, run_stream

__all__ = ["StreamConfig", "load_start", "run_stream"]
