"""Train/validation splits by episode, and the windows each one yields."""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from rpt_torchrl.data.dataset import TrajectoryDataset
from rpt_torchrl.keys import EPISODE_KEY


def split_episodes(episodes: torch.Tensor, val_fraction: float, *, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Episode ids for training and for validation: a seeded shuffle, whole episodes each side.

    Examples:
        >>> train, val = split_episodes(torch.arange(10), 0.2, seed=0)
        >>> len(train), len(val), set(train.tolist()) & set(val.tolist())
        (8, 2, set())
    """
    ids = torch.unique(episodes)
    if val_fraction <= 0 or len(ids) < 2:
        return ids, ids[:0]
    order = torch.randperm(len(ids), generator=torch.Generator().manual_seed(seed))
    n_val = min(len(ids) - 1, max(1, round(val_fraction * len(ids))))
    return ids[order[n_val:]].sort().values, ids[order[:n_val]].sort().values


def select_episodes(data: TensorDictBase, ids: torch.Tensor) -> TensorDictBase:
    """The rows of the given episodes (they stay contiguous, in stored order)."""
    keep = torch.isin(data.get(EPISODE_KEY), ids)
    return data[keep]


def episode_lengths(data: TensorDictBase) -> torch.Tensor:
    _, counts = torch.unique_consecutive(data.get(EPISODE_KEY), return_counts=True)
    return counts


def num_windows(data: TensorDictBase, length: int) -> int:
    """How many windows of ``length`` steps lie inside episodes (window starts per epoch)."""
    return int((episode_lengths(data) - length + 1).clamp_min(0).sum())


def window_buffer(data: TensorDictBase, *, context: int, chunk: int = 1, windows_per_batch: int) -> TrajectoryDataset:
    """A replay buffer over ``data`` that samples ``windows_per_batch`` windows ``[B, context + chunk - 1]``."""
    lengths = episode_lengths(data)
    length = context + chunk - 1
    if int(lengths.max()) < length:
        raise ValueError(f"no episode has the {length} steps a window needs (longest {int(lengths.max())}): "
                         "use a shorter context_length or chunk_size.")
    meta = {"max_episode_length": int(lengths.max()), "min_episode_length": int(lengths.min())}
    buffer = TrajectoryDataset(data=data, metadata=meta, batch_size=windows_per_batch * length)
    buffer.set_sampler(buffer.window_sampler(context, chunk))
    return buffer


def tiled_windows(data: TensorDictBase, length: int, *, stride: int | None = None) -> TensorDictBase:
    """Every ``stride``-th window of ``length`` steps of every episode, stacked ``[N, length]``.

    Deterministic (for validation and evaluation), unlike the sampler. ``stride`` defaults to
    ``length`` (non-overlapping windows).
    """
    stride = stride or length
    starts, offset = [], 0
    for n in episode_lengths(data).tolist():
        starts.extend(offset + s for s in range(0, n - length + 1, stride))
        offset += n
    if not starts:
        raise ValueError(f"no episode is {length} steps long: use a shorter window.")
    index = torch.tensor(starts)[:, None] + torch.arange(length)[None, :]
    return data[index.flatten()].reshape(len(starts), length)


def steps_per_epoch(windows: int, batch_size: int) -> int:
    return max(1, math.ceil(windows / batch_size))
