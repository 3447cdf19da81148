"""torchbc: novelty search with learned behaviour characterizations, in PyTorch."""

__version__ = "0.3.0"
