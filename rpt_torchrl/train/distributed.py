"""Process-group set-up for ``torchrun``: gloo on CPU, nccl on GPU; a no-op for one process."""

from __future__ import annotations

import dataclasses
import os
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from rpt_torchrl.device import resolve_device


@dataclasses.dataclass(frozen=True)
class DistInfo:
    """Where this process stands: ``rank`` of ``world_size``; rank 0 writes files."""

    rank: int = 0
    world_size: int = 1
    device: torch.device = torch.device("cpu")

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


def init_distributed(device: str | torch.device | None = "auto") -> DistInfo:
    """Joins the process group that ``torchrun`` describes in the environment, if any.

    Without ``torchrun`` (no ``WORLD_SIZE`` > 1) this returns a single-process :class:`DistInfo`.
    The backend is nccl when the device is CUDA, gloo otherwise; under ``torchrun`` each
    process takes the CUDA device of its ``LOCAL_RANK``.

    Args:
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:K``
            (:func:`~rpt_torchrl.device.resolve_device`; ``None`` is ``auto``). Defaults to ``"auto"``.

    Raises:
        ValueError: a device this machine does not have.
    """
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    device = resolve_device(device)
    if world_size <= 1:
        return DistInfo(device=device)
    rank = int(os.environ["RANK"])
    if device.type == "cuda":
        local = int(os.environ.get("LOCAL_RANK", "0"))
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    return DistInfo(rank=rank, world_size=world_size, device=device)


def wrap_ddp(module: nn.Module, info: DistInfo) -> nn.Module:
    """``DistributedDataParallel(module)`` when distributed, else the module itself."""
    if not info.enabled:
        return module
    ids = [info.device.index] if info.device.type == "cuda" else None
    # Buffers (normalization statistics) never change during training: no need to broadcast them.
    return nn.parallel.DistributedDataParallel(module, device_ids=ids, forward_sync_buffers=False)


def unwrap(module: nn.Module) -> nn.Module:
    """The module inside a ``DistributedDataParallel`` wrapper (its state dict has no ``module.`` prefix)."""
    return module.module if isinstance(module, nn.parallel.DistributedDataParallel) else module


def all_gather_objects(obj: Any, info: DistInfo) -> list[Any]:
    """``[obj of rank 0, obj of rank 1, …]`` on every process (``[obj]`` without distribution)."""
    if not info.enabled:
        return [obj]
    out: list[Any] = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def barrier(info: DistInfo) -> None:
    if info.enabled:
        dist.barrier()
