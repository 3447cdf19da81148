"""The compute device a command names (--device): parsed, and checked to exist on this machine."""

from __future__ import annotations

import torch

from torchbc.errors import UsageError


def parse_device(name: str) -> torch.device:
    """The torch device a --device value names (cpu or cuda[:N]), not yet checked to exist here."""
    try:
        dev = torch.device(name)
    except (RuntimeError, TypeError):
        raise UsageError(f"--device {name!r} is not a device; allowed: cpu, cuda, cuda:N") from None
    if dev.type not in ("cpu", "cuda"):
        raise UsageError(f"--device {name!r} is not supported; allowed: cpu, cuda, cuda:N")
    return dev


def pick_device(name: str) -> torch.device:
    """A torch device the user named, checked to exist here."""
    dev = parse_device(name)
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise UsageError(f"--device {name!r}: CUDA is not available on this machine; allowed: cpu")
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise UsageError(f"--device {name!r}: this machine has {torch.cuda.device_count()} CUDA devices")
    return dev
