"""The one device rule: what ``--device auto|cpu|cuda|cuda:K`` means, and how batches get there.

Every stage (MAE pre-training, encoding, pre-training, fine-tuning, evaluation, the pipeline)
resolves its ``device`` argument here, so ``auto`` means the same everywhere: the CUDA device
when there is one, else the CPU. The device is how a run goes, not what it is: it is recorded
in each run's summary, never in the identity that decides whether a run or stage is done.
"""

from __future__ import annotations

import re
from typing import TypeVar

import torch

__all__ = ["DEVICE_CHOICES", "resolve_device", "to_device", "use_bf16"]

DEVICE_CHOICES = "auto, cpu, cuda or cuda:K"
"""What ``--device`` accepts, as error messages and the command line's help name it."""

_CUDA = re.compile(r"cuda(?::(\d+))?")

T = TypeVar("T")


def resolve_device(spec: str | torch.device | None = "auto") -> torch.device:
    """The device a ``--device`` value names, checked against this machine.

    Args:
        spec: ``"auto"`` (a CUDA device when ``torch.cuda.is_available()``, else the CPU),
            ``"cpu"``, ``"cuda"`` (the current CUDA device) or ``"cuda:K"``; a
            :class:`torch.device` of those types is taken as is, after the same check.
            ``None`` means ``"auto"``. Defaults to ``"auto"``.

    Returns:
        The device, with its index for CUDA (``cuda:0``), so that it reads the same in every
        record and compares equal to the device of the tensors placed on it.

    Raises:
        ValueError: an unknown value, or a CUDA device this machine does not have (one line
            naming ``--device``, the value and what to pass instead).

    Examples:
        >>> resolve_device("cpu")
        device(type='cpu')
        >>> resolve_device("auto") == (torch.device("cuda", 0) if torch.cuda.is_available() else torch.device("cpu"))
        True
        >>> resolve_device("gpu")
        Traceback (most recent call last):
        ...
        ValueError: --device gpu: not a device; use auto, cpu, cuda or cuda:K.
    """
    if spec is None or spec == "auto":
        spec = "cuda" if torch.cuda.is_available() else "cpu"
    text = str(spec)
    if text == "cpu":
        return torch.device("cpu")
    match = _CUDA.fullmatch(text)
    if match is None:
        raise ValueError(f"--device {text}: not a device; use {DEVICE_CHOICES}.")
    if not torch.cuda.is_available():
        raise ValueError(f"--device {text}: no CUDA device here (torch.cuda.is_available() is False); "
                         "use --device auto or cpu.")
    count = torch.cuda.device_count()
    index = torch.cuda.current_device() if match.group(1) is None else int(match.group(1))
    if index >= count:
        have = ", ".join(f"cuda:{i}" for i in range(count))
        raise ValueError(f"--device {text}: this machine has {count} CUDA device(s) ({have}); "
                         "use --device auto or cpu.")
    return torch.device("cuda", index)


def to_device(data: T, device: torch.device) -> T:
    """A batch (tensor or TensorDict) on ``device``: through pinned memory, without blocking, to CUDA.

    A copy from pinned host memory runs asynchronously, so the next batch is drawn on the CPU
    while the device still computes; the kernels that read the batch wait for the copy on the
    same stream. To any other device (the CPU: a no-op) it is a plain ``.to(device)``.

    Args:
        data: a CPU tensor or TensorDict.
        device: where it goes (from :func:`resolve_device`).

    Examples:
        >>> to_device(torch.ones(2), torch.device("cpu"))
        tensor([1., 1.])
    """
    if device.type == "cuda":
        return data.pin_memory().to(device, non_blocking=True)
    return data.to(device)


def use_bf16(device: torch.device, bf16: bool | None = None) -> bool:
    """Whether a training run uses bfloat16 autocast: ``bf16`` if given, else on CUDA only.

    On a GPU, bf16 autocast runs the matmuls on the tensor cores; on a CPU it is often slower
    and would change the numbers of runs made before, so the CPU default stays fp32.

    Args:
        device: the run's device.
        bf16: an explicit choice. Defaults to ``None`` (the device's default).

    Examples:
        >>> use_bf16(torch.device("cpu")), use_bf16(torch.device("cpu"), True), use_bf16(torch.device("cuda", 0))
        (False, True, True)
    """
    return device.type == "cuda" if bf16 is None else bool(bf16)
