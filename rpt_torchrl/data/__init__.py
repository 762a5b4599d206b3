"""Trajectory datasets: resumable expert collection, imports (LeRobot, any TorchRL storage), the format, buffers."""

import importlib
from typing import Any

from rpt_torchrl.data.convert import from_tensordict
from rpt_torchrl.data.dataset import TrajectoryDataset, load_dataset
from rpt_torchrl.data.episodes import EpisodeSeeder
from rpt_torchrl.data.format import FORMAT_VERSION, DatasetError, read_meta

__all__ = [
    "CollectConfig",
    "collect",
    "collection_env",
    "from_tensordict",
    "TrajectoryDataset",
    "load_dataset",
    "EpisodeSeeder",
    "FORMAT_VERSION",
    "DatasetError",
    "read_meta",
]

_COLLECTION_NAMES = frozenset({"CollectConfig", "collect", "collection_env"})


def __getattr__(name: str) -> Any:
    # Collection loads the envs, the renderer and the expert (Pinocchio): seconds of import that
    # `pretrain` and `finetune`, which read datasets and never step an env, should not pay.
    if name in _COLLECTION_NAMES:
        return getattr(importlib.import_module("rpt_torchrl.data.collection"), name)
    raise AttributeError(f"module 'rpt_torchrl.data' has no attribute {name!r}")
