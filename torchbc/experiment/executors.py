"""Where shards run (`make_executor`): this process, worker processes of this machine
(`torchbc.experiment.pool`) or a Ray cluster (`torchbc.experiment.distributed`)."""

from __future__ import annotations

from typing import Any

import torch

from torchbc.errors import UsageError
from torchbc.experiment import shards


def make_executor(settings: Any, device: str, need: Any = None, workers: "int | None" = None) -> Any:
    """Where shards run: the Ray cluster that `settings.address` names, else worker processes of this machine.

    need: the memory estimate of one batch (torchbc.experiment.resources.Estimate): checked
    against this machine's available memory for the workers, or asked of Ray for every shard.
    workers: the worker processes (--workers); None: every core this process may run on, or
    as many as the memory estimate fits. One worker searches in this process. On a GPU one
    process drives it (workers must be 1).
    """
    from torchbc.experiment.devices import pick_device
    from torchbc.experiment.resources import available_mb, check_fits, workers_that_fit

    if settings.enabled:
        if workers is not None:
            raise UsageError(
                f"--workers {workers} runs shards on this machine's cores, --ray on the cluster's "
                "(ray.cpus_per_shard each); give one of the two"
            )
        from torchbc.experiment.distributed import RayExecutor

        return RayExecutor(settings, device, need.total_mb if need is not None else 0.0)
    dev = pick_device(device)
    if dev.type == "cuda":
        if workers not in (None, 1):
            raise UsageError(f"--workers {workers} needs --device cpu; with --device {device} one process drives it")
        if need is not None:  # the runs' tensors live on the GPU: check its free memory (not run on a GPU yet)
            try:
                free = torch.cuda.mem_get_info(dev)[0] / 2**20
            except (RuntimeError, AttributeError):
                free = None
            check_fits(need, free, where=f"the GPU {dev}")
        return shards.LocalExecutor(dev)
    n, note = (workers, "") if workers is not None else (shards.cores(), "")
    if need is not None:
        available = available_mb()
        if workers is None and n > 1:  # the default: as many as fit, at least one
            fit = workers_that_fit(need, available, n)
            if fit < n:
                note = f"{max(1, fit)} of {n} cores: the memory estimate fits no more"
                n = max(1, fit)
        check_fits(need.with_workers(n), available)
    if n == 1:
        return shards.LocalExecutor(dev, note)
    from torchbc.experiment.pool import PoolExecutor

    return PoolExecutor(n, note=note)
