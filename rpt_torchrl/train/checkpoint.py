"""Training checkpoints: written atomically, read with a clear error, every random state included."""

from __future__ import annotations

import os
import pathlib
from collections.abc import Mapping
from typing import Any

import torch
from torchrl.checkpoint import GlobalRNGState

from rpt_torchrl.atomic import save_torch_atomic as save_atomic  # noqa: F401  -- re-exported
from rpt_torchrl.errors import CheckpointError

CHECKPOINT_FORMAT = "rpt_torchrl.checkpoint"
CHECKPOINT_VERSION = 1
CHECKPOINT_FILE = "checkpoint.pt"


def load_checkpoint(path: str | os.PathLike, *, kind: str | None = None) -> dict[str, Any]:
    """Reads a checkpoint written by our training loops (a run directory or the file itself).

    Args:
        path: ``RUN/`` or ``RUN/checkpoint.pt``.

    Keyword Args:
        kind: expected ``"pretrain"``, ``"finetune"`` or ``"mae"``; ``None`` accepts any. Defaults to ``None``.
    """
    path = pathlib.Path(path)
    if path.is_dir():
        path = path / CHECKPOINT_FILE
    if not path.exists():
        raise CheckpointError(f"{path} does not exist: pass a run directory written by `rpt-torchrl pretrain` "
                              "or `rpt-torchrl finetune` (it holds checkpoint.pt).")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 -- any failure means the file is not ours or is damaged
        raise CheckpointError(f"{path} cannot be read as a checkpoint ({err}).") from err
    if not isinstance(payload, dict) or payload.get("format") != CHECKPOINT_FORMAT:
        raise CheckpointError(f"{path} is not an rpt_torchrl checkpoint (no format={CHECKPOINT_FORMAT!r} field).")
    if payload.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(f"{path} has checkpoint version {payload.get('version')!r}; this rpt_torchrl reads "
                              f"version {CHECKPOINT_VERSION}.")
    if kind is not None and payload.get("kind") != kind:
        raise CheckpointError(f"{path} is a {payload.get('kind')!r} checkpoint, expected {kind!r}.")
    return payload


def rng_state() -> dict[str, Any]:
    """Every random state an exact resume needs: Python, numpy, torch's CPU generator and, once
    CUDA (or XPU, MPS) is in use, every device generator, where the masks are drawn.

    TorchRL's :class:`~torchrl.checkpoint.GlobalRNGState` captures them, numpy's keys as a tensor,
    so the checkpoint loads with ``weights_only=True``.

    Examples:
        >>> {"python", "numpy", "torch_cpu"} <= set(rng_state())  # plus "torch_cuda" once CUDA is in use
        True
    """
    return GlobalRNGState().state_dict()


def set_rng_state(state: Mapping[str, Any], *, where: Any = "the checkpoint") -> None:
    """Restores what :func:`rng_state` captured (also the ``"torch"`` key of checkpoints written before
    device generators were saved).

    Keyword Args:
        where: names the checkpoint in errors. Defaults to ``"the checkpoint"``.

    Raises:
        CheckpointError: the state holds device generators this machine does not have.
    """
    state = dict(state)
    if "torch" in state:  # written by rpt_torchrl before GlobalRNGState: the CPU generator only
        state["torch_cpu"] = state.pop("torch")
    version, internal, gauss = state["python"]  # a list in older checkpoints; random.setstate wants tuples
    state["python"] = (version, tuple(internal), gauss)
    state["numpy"] = tuple(state["numpy"])
    for key, name, module in (("torch_cuda", "CUDA", torch.cuda), ("torch_xpu", "XPU", getattr(torch, "xpu", None))):
        if key in state:
            have = module.device_count() if module is not None and module.is_available() else 0
            if have < len(state[key]):
                raise CheckpointError(f"{where} holds the random state of {len(state[key])} {name} device(s), this "
                                      f"machine has {have}: resume on a machine like the one that wrote it.")
    if "torch_mps" in state and not torch.backends.mps.is_available():
        raise CheckpointError(f"{where} holds the random state of an MPS device, this machine has none: resume on "
                              "a machine like the one that wrote it.")
    GlobalRNGState().load_state_dict(state)
