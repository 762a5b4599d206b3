"""Loading trajectory datasets as TorchRL replay buffers, and sampling context windows."""

from __future__ import annotations

import os
import pathlib
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDict
from torchrl.data import SliceSampler, TensorDictReplayBuffer, TensorStorage

from rpt_torchrl.data.format import DatasetError, read_meta, statistics
from rpt_torchrl.keys import ACTION_KEY, EPISODE_KEY, STATE_KEY


class TrajectoryDataset(TensorDictReplayBuffer):
    """A replay buffer over stored steps (one row per step), with the dataset's metadata.

    ``.storage[:]`` is the whole dataset (memory-mapped for a single dataset), ``.metadata``
    its ``meta.json`` (for combined datasets, a list of them under ``"sources"``), and
    :meth:`window_sampler` the sampler that yields context windows inside one trajectory.
    Build it with :func:`load_dataset`.
    """

    def __init__(self, *, data: TensorDict, metadata: dict[str, Any], **kwargs) -> None:
        storage = TensorStorage(data, max_size=data.shape[0])
        super().__init__(storage=storage, **kwargs)
        self.metadata = metadata

    def window_sampler(self, context: int, chunk: int = 1, *, num_slices: int | None = None) -> SliceSampler:
        """A ``SliceSampler`` of windows of ``context + chunk - 1`` steps within one episode.

        The window holds ``context`` steps of context and, for the last of them, the
        following ``chunk - 1`` actions that an action chunk needs (``ActionChunkTransform``
        pads chunks that would run past the window). Episodes shorter than the window are
        never sampled; windows never cross episodes.

        Args:
            context: steps of context (``T``).
            chunk: action-chunk length (``1``: no chunk).

        Keyword Args:
            num_slices: windows per batch; ``None`` derives it from the batch size.

        Examples:
            >>> rb = load_dataset("data/pick", batch_size=8 * 31)  # doctest: +SKIP
            >>> rb.set_sampler(rb.window_sampler(16, 16))  # doctest: +SKIP
            >>> rb.sample().shape  # doctest: +SKIP
            torch.Size([8, 31])
        """
        if context < 1 or chunk < 1:
            raise ValueError(f"context and chunk must be >= 1; got context={context}, chunk={chunk}.")
        length = context + chunk - 1
        if length > self.metadata.get("max_episode_length", length):
            raise ValueError(
                f"windows of context + chunk - 1 = {length} steps are longer than every episode "
                f"(longest {self.metadata['max_episode_length']}): use a shorter context or chunk."
            )
        return SliceSampler(
            slice_len=length if num_slices is None else None,
            num_slices=num_slices,
            traj_key=EPISODE_KEY,
            strict_length=True,
            output_layout="batch_time",
        )


def load_dataset(paths: str | os.PathLike | Sequence[str | os.PathLike], *, keys: Sequence | None = None,
                 **kwargs) -> TrajectoryDataset:
    """Opens one dataset (memory-mapped) or several (concatenated) as a replay buffer.

    Several datasets (e.g. pick + bin_pick for pre-training) are concatenated in memory with
    their episode ids offset so that ids stay unique; they must share cameras and keys.

    Args:
        paths: a dataset directory, or a list of them.

    Keyword Args:
        keys: keep only these entries (e.g. latents, state, action and episode: tasks differ
            in their privileged entries, so combining pick with bin_pick needs a selection).
        **kwargs: passed to :class:`~torchrl.data.TensorDictReplayBuffer` (``sampler``,
            ``batch_size``, ``transform``, ...).

    Raises:
        DatasetError: if a directory is not a dataset, is of another format version, or
            misses files; or if combined datasets do not share keys.

    Examples:
        >>> rb = load_dataset("runs/pick")  # doctest: +SKIP
        >>> rb.metadata["task"], len(rb)  # doctest: +SKIP
        ('pick', 5321)
    """
    if isinstance(paths, (str, os.PathLike)):
        paths = [paths]
    paths = [pathlib.Path(p) for p in paths]
    if not paths:
        raise DatasetError("no dataset given: pass at least one directory.")
    metas = [read_meta(p) for p in paths]
    parts = []
    for path, meta in zip(paths, metas):
        try:
            part = TensorDict.load_memmap(path / meta["data_dir"])
            parts.append(part.select(*keys) if keys is not None else part)
        except Exception as err:  # noqa: BLE001 -- any failure here means damaged files
            raise DatasetError(f"{path}: the stored steps cannot be read ({err}); collect the dataset again.") from err
    if len(parts) == 1:
        return TrajectoryDataset(data=parts[0], metadata=metas[0], **kwargs)
    shapes = [{k: p.get(k).shape[1:] for k in p.keys(True, True)} for p in parts]
    if any(s != shapes[0] for s in shapes):
        diff = sorted(str(k) for k in set.union(*map(set, shapes))
                      if len({str(s.get(k)) for s in shapes}) > 1)
        raise DatasetError(f"datasets {[str(p) for p in paths]} do not share keys (differ in {diff}): "
                           "collect them with the same cameras and image size, or select shared entries with keys=[...].")
    offset = 0
    shifted = []
    for part in parts:
        part = part.to_tensordict()
        episodes = part.get(EPISODE_KEY)
        part.set(EPISODE_KEY, episodes + offset)
        offset = int(episodes.max()) + offset + 1
        shifted.append(part)
    data = torch.cat(shifted, 0)
    metadata = {
        "statistics": {
            "state": statistics(data.get(STATE_KEY)),
            "action": statistics(data.get(ACTION_KEY)),
        },
        "sources": metas,
        "task": [m["task"] for m in metas],
        "num_episodes": sum(m["num_episodes"] for m in metas),
        "num_steps": sum(m["num_steps"] for m in metas),
        "min_episode_length": min(m.get("min_episode_length", 0) for m in metas),
        "max_episode_length": max(m.get("max_episode_length", 0) for m in metas),
    }
    return TrajectoryDataset(data=data, metadata=metadata, **kwargs)
