"""Training checkpoints: written atomically, read with a clear error, random state included."""

from __future__ import annotations

import os
import pathlib
import random
from typing import Any

import numpy as np
import torch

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
        kind: expected ``"pretrain"`` or ``"finetune"``; ``None`` accepts either.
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
    """Python, numpy and torch random states (what an exact resume needs)."""
    name, keys, pos, has_gauss, gauss = np.random.get_state()
    return {
        "python": random.getstate(),
        # As a tensor, so that the checkpoint loads with weights_only=True.
        "numpy": [name, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(gauss)],
        "torch": torch.get_rng_state(),
    }


def set_rng_state(state: dict[str, Any]) -> None:
    """Restores what :func:`rng_state` captured."""
    random.setstate(_as_python_state(state["python"]))
    name, keys, pos, has_gauss, gauss = state["numpy"]
    np.random.set_state((name, keys.numpy().astype(np.uint32), pos, has_gauss, gauss))
    torch.set_rng_state(state["torch"])


def _as_python_state(state: Any) -> tuple:
    # torch.load turns tuples into lists; random.setstate wants (version, tuple, gauss).
    version, internal, gauss = state
    return (version, tuple(internal), gauss)
