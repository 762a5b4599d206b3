"""Train/validation splits by episode, and the windows each one yields."""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase

from rpt_torchrl.data.dataset import TrajectoryDataset
from rpt_torchrl.keys import (
    ACTION_IS_PAD_KEY,
    ACTION_KEY,
    CHUNK_KEY,
    CONTEXT_ACTION_KEY,
    CONTEXT_LATENT_KEY,
    CONTEXT_STATE_KEY,
    CONTEXT_VALID_KEY,
    EPISODE_KEY,
    LATENT_KEY,
    STATE_KEY,
)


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


def episode_windows(data: TensorDictBase, ids: torch.Tensor, *, context: int, chunk: int) -> TensorDictBase:
    """Every fine-tuning sample of the given episodes (:func:`context_windows` ending at each of their steps).

    The held-out set of a fine-tuning run: its validation loss and input importance both read it.
    """
    episodes = select_episodes(data, ids)
    return context_windows(episodes, torch.arange(episodes.shape[0]), context=context, chunk=chunk)


def batch_shares(windows: Sequence[int], batch_size: int) -> list[int]:
    """Splits ``batch_size`` windows between groups in proportion to their ``windows``, at least one each.

    Largest remainders, so the shares sum to ``batch_size`` exactly (a mixed-robot batch holds
    every robot in proportion to its data).

    Examples:
        >>> batch_shares([900, 100], 64), batch_shares([1000, 1], 8)
        ([58, 6], [7, 1])
    """
    if len(windows) > batch_size:
        raise ValueError(f"batch_size={batch_size} is smaller than the {len(windows)} groups it must hold: "
                         "use a batch of at least one window per robot.")
    if any(w < 1 for w in windows):
        raise ValueError(f"every group needs at least one window; got {list(windows)}.")
    total = sum(windows)
    exact = [w * batch_size / total for w in windows]
    shares = [max(1, int(e)) for e in exact]
    while sum(shares) > batch_size:  # the minimum of one took windows from the largest
        shares[max(range(len(shares)), key=lambda i: shares[i] - exact[i] if shares[i] > 1 else -1e9)] -= 1
    order = sorted(range(len(shares)), key=lambda i: shares[i] - exact[i])
    for i in order[:batch_size - sum(shares)]:
        shares[i] += 1
    return shares


def steps_per_epoch(windows: int, batch_size: int) -> int:
    return max(1, math.ceil(windows / batch_size))


def context_windows(data: TensorDictBase, rows: torch.Tensor, *, context: int, chunk: int) -> TensorDictBase:
    """Fine-tuning samples ending at the given rows: a context and the action chunk to predict.

    For row ``i`` (step ``t`` of its episode) the context holds steps ``t-T+1 … t`` under
    ``("context", "latent"|"state"|"action"|"valid")`` exactly as
    :class:`~rpt_torchrl.policy.SensorimotorContext` builds them in the env: slots before the
    episode's first step are zeros with ``valid=False``, and step ``t``'s own action is a
    zero placeholder. The target ``("vla_action", "chunk")`` ``[N, chunk, 8]`` holds actions
    ``t … t+chunk-1``, cut at the episode's end and flagged in ``action_is_pad`` — built by
    TorchRL's ``ActionChunkTransform`` from the window and its done state. Every step of an
    episode is a target, including the first ``T-1``.
    """
    from torchrl.envs.transforms import ActionChunkTransform

    episodes = data.get(EPISODE_KEY)
    boundary = torch.ones(len(episodes), dtype=torch.bool)
    boundary[1:] = episodes[1:] != episodes[:-1]
    starts_all = torch.cummax(torch.where(boundary, torch.arange(len(episodes)), 0), 0).values
    last = torch.ones(len(episodes), dtype=torch.bool)
    last[:-1] = episodes[1:] != episodes[:-1]
    ends_all = torch.flip(torch.cummin(torch.flip(torch.where(last, torch.arange(len(episodes)), len(episodes)), [0]), 0).values, [0])
    rows = rows.long()
    start, end = starts_all[rows, None], ends_all[rows, None]
    index = rows[:, None] + torch.arange(-(context - 1), chunk)[None, :]  # [N, T + H - 1]
    window = data.select(LATENT_KEY, STATE_KEY, ACTION_KEY)[index.clamp(start, end).flatten()]
    window = window.reshape(len(rows), index.shape[1])
    window.set(("next", "done"), (index == end)[..., None])
    window = ActionChunkTransform(chunk)(window)
    valid = index[:, :context] >= start
    keep = valid[..., None]
    ctx = window[:, :context]
    actions = torch.where(keep, ctx.get(ACTION_KEY), 0.0)
    actions[:, -1] = 0.0  # the action to choose: never an input
    out = TensorDict({
        CONTEXT_LATENT_KEY: torch.where(keep[..., None], ctx.get(LATENT_KEY), 0.0),
        CONTEXT_STATE_KEY: torch.where(keep, ctx.get(STATE_KEY), 0.0),
        CONTEXT_ACTION_KEY: actions,
        CONTEXT_VALID_KEY: valid,
        CHUNK_KEY: window.get(CHUNK_KEY)[:, context - 1],
        ACTION_IS_PAD_KEY: window.get(ACTION_IS_PAD_KEY)[:, context - 1],
    }, [len(rows)])
    return out
