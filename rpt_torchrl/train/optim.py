"""The one optimizer recipe of every training loop: AdamW parameter groups and the learning-rate schedule.

Pre-training, fine-tuning, in-domain MAE and TD3+BC all build their optimizers here, so the
rule for which parameters decay and the shape of the schedule are written once.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

import torch
from torch import nn

__all__ = ["FUSED_DEVICES", "NO_DECAY_NAMES", "SCHEDULES", "make_optimizer", "make_scheduler", "param_groups", "warmup_cosine"]

NO_DECAY_NAMES = ("pos_embed", "mask_token", "cls_token")
"""Parameters whose name contains one of these never decay (learned embeddings and tokens)."""

SCHEDULES = ("warmup_cosine", "constant")
"""``warmup_cosine``: linear warm-up then cosine decay to 0 (RPT, MAE); ``constant``: the peak throughout (TD3+BC)."""


def warmup_cosine(step: int, *, warmup_steps: int, total_steps: int) -> float:
    """Learning-rate factor: linear from ``1/warmup`` to 1, then cosine down to 0 at ``total_steps``.

    Examples:
        >>> [round(warmup_cosine(s, warmup_steps=2, total_steps=6), 3) for s in range(6)]
        [0.5, 1.0, 1.0, 0.854, 0.5, 0.146]
    """
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
    return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))


def param_groups(named: Iterable[tuple[str, nn.Parameter]], weight_decay: float) -> list[dict[str, Any]]:
    """AdamW groups: decay on weight matrices; none on biases, norms, embeddings and tokens.

    Frozen parameters (``requires_grad=False``) are left out.

    Examples:
        >>> net = nn.Linear(3, 2)
        >>> groups = param_groups(net.named_parameters(), 0.01)
        >>> [(len(g["params"]), g["weight_decay"]) for g in groups]
        [(1, 0.01), (1, 0.0)]
    """
    decay, no_decay = [], []
    for name, param in named:
        if not param.requires_grad:
            continue
        skip = param.dim() < 2 or any(part in name for part in NO_DECAY_NAMES)
        (no_decay if skip else decay).append(param)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


FUSED_DEVICES = ("cpu", "cuda")
"""Devices whose parameters AdamW updates with its fused kernel (one call for all tensors)."""


def make_optimizer(named: Iterable[tuple[str, nn.Parameter]], *, lr: float, weight_decay: float,
                   betas: tuple[float, float] = (0.9, 0.999), fused: bool | None = None) -> torch.optim.AdamW:
    """AdamW over :func:`param_groups` (with ``weight_decay=0`` it is exactly Adam).

    The fused kernel is the same update as the per-tensor loop, rounded differently (about 1e-8
    of a weight after a step), and 3-4x faster on a CPU: the diffusion policy's fine-tuning step
    (4.2M weights in 28 tensors, a light score network) 1.2x faster, RPT's and ACT's 2%, whose steps
    are the transformer (``benchmarks/optimizer.py``). An optimizer keeps its kernel in its state
    dict, so a run resumed from a checkpoint goes on with the kernel it started with.

    Keyword Args:
        lr: the peak learning rate.
        weight_decay: decay of the weight matrices.
        betas: Adam's moment coefficients. Defaults to ``(0.9, 0.999)``.
        fused: ``True``: the fused kernel; ``False``: torch's default, what every run before
            2026-12-24 used (the per-tensor loop on a CPU, ``foreach`` on CUDA). Defaults to ``None``:
            fused where every parameter lives on a device of :data:`FUSED_DEVICES`. A state dict loaded
            afterwards brings its own kernel, whatever this says.

    Examples:
        >>> opt = make_optimizer(nn.Linear(3, 2).named_parameters(), lr=1e-3, weight_decay=0.01, betas=(0.9, 0.95))
        >>> opt.param_groups[0]["betas"], opt.param_groups[1]["weight_decay"], opt.param_groups[0]["fused"]
        ((0.9, 0.95), 0.0, True)
    """
    groups = param_groups(named, weight_decay)
    if fused is None:
        devices = {p.device.type for group in groups for p in group["params"]}
        fused = bool(devices) and devices <= set(FUSED_DEVICES)
    return torch.optim.AdamW(groups, lr=lr, betas=tuple(betas), fused=fused or None)


def make_scheduler(optimizer: torch.optim.Optimizer, *, schedule: str = "warmup_cosine", warmup_steps: int = 0,
                   total_steps: int = 1) -> torch.optim.lr_scheduler.LambdaLR:
    """The per-step learning-rate schedule of :data:`SCHEDULES` (step it after every optimizer step).

    Keyword Args:
        schedule: ``"warmup_cosine"`` or ``"constant"``. Defaults to ``"warmup_cosine"``.
        warmup_steps: linear warm-up length. Defaults to ``0``.
        total_steps: where the cosine reaches 0. Defaults to ``1``.

    Examples:
        >>> opt = make_optimizer(nn.Linear(3, 2).named_parameters(), lr=1.0, weight_decay=0.0)
        >>> sched = make_scheduler(opt, warmup_steps=2, total_steps=4)
        >>> lrs = []
        >>> for _ in range(4):
        ...     lrs.append(round(sched.get_last_lr()[0], 3))
        ...     opt.step()
        ...     sched.step()
        >>> lrs
        [0.5, 1.0, 1.0, 0.5]
    """
    if schedule not in SCHEDULES:
        raise ValueError(f"schedule={schedule!r} is unknown; choose one of {SCHEDULES}.")
    if schedule == "constant":
        return torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: 1.0)
    return torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: warmup_cosine(s, warmup_steps=warmup_steps, total_steps=total_steps))
