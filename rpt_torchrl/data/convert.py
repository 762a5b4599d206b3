"""Other robot data into our datasets: resampling, resizing, checks, and the one resumable writer.

Every import (a LeRobot directory, :mod:`rpt_torchrl.data.lerobot`; any TorchRL storage,
:func:`from_tensordict`) turns each source episode into rows of our format — camera images
``uint8 [H, W, 3]`` under ``("observation", "image", cam)``, ``("observation", "state")``,
``"action"`` and ``"episode"`` — at the control rate, and hands them to :func:`write_dataset`,
which stores each finished episode as a shard (:mod:`rpt_torchrl.data.shards`, as ``collect``
does), consolidates them and writes ``meta.json`` last. ``meta["origin"]`` records where the
data came from and how it was mapped (the identity a resume must match).

Resampling (:func:`frame_selection`): the kept frames are the source frames nearest to
``k / control_hz``; images, state and action of a kept step all come from the same source frame
except the action, which is the source action of the frame just before the next kept one (the
command that leads to the next kept state: with absolute targets, the target reached there).
"""

from __future__ import annotations

import json
import logging
import os
import pathlib
import shutil
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase

from rpt_torchrl.atomic import write_json_atomic
from rpt_torchrl.data.format import FORMAT_VERSION, META_FILE, read_meta, statistics
from rpt_torchrl.data.shards import consolidate, next_shard, prepare_out, read_shards, write_shard
from rpt_torchrl.errors import DatasetError
from rpt_torchrl.identity import check_identity
from rpt_torchrl.keys import ACTION_KEY, CONTROL_HZ, EPISODE_KEY, IMAGE_KEY, STATE_KEY, image_key

__all__ = ["RESAMPLING_RULE", "check_finite", "frame_selection", "from_tensordict", "resize_frames", "write_dataset"]

logger = logging.getLogger(__name__)

RESAMPLING_RULE = ("kept frames: the source frame nearest to k / control_hz; images and state from that frame; "
                   "action: the source action of the frame before the next kept one")
"""How a source rate becomes the control rate, as ``meta["origin"]["resampling"]["rule"]`` says."""


def frame_selection(num_frames: int, *, fps: float, control_hz: float = CONTROL_HZ) -> tuple[np.ndarray, np.ndarray]:
    """Which source frames make the steps at ``control_hz``, and which source action each step takes.

    Args:
        num_frames: frames of the source episode.

    Keyword Args:
        fps: the source rate (frames per second).
        control_hz: the rate to resample to. Defaults to ``10`` (``keys.CONTROL_HZ``).

    Returns:
        ``(kept, actions)``: source frame indices of the kept steps, and for each step the source
        frame whose action it takes (the frame before the next kept one; for the last step, the
        same distance on, within the episode).

    Raises:
        ValueError: ``control_hz`` is above ``fps`` (frames would repeat).

    Examples:
        >>> kept, actions = frame_selection(8, fps=30, control_hz=10)
        >>> kept.tolist(), actions.tolist()
        ([0, 3, 6], [2, 5, 7])
        >>> [a.tolist() for a in frame_selection(3, fps=10, control_hz=10)]
        [[0, 1, 2], [0, 1, 2]]
    """
    if not fps > 0 or not control_hz > 0:
        raise ValueError(f"fps and control_hz must be positive; got fps={fps}, control_hz={control_hz}.")
    if control_hz > fps * (1 + 1e-9):
        raise ValueError(f"the data is at {fps:g} fps, below the asked control rate of {control_hz:g} Hz: pass "
                         f"--fps {fps:g} (or lower); frames are never repeated.")
    ratio = fps / control_hz
    steps = int(np.floor((num_frames - 1) / ratio + 1e-6)) + 1
    kept = np.minimum(np.round(np.arange(steps) * ratio + 1e-9).astype(np.int64), num_frames - 1)
    kept = np.unique(kept)
    step = max(int(round(ratio)), 1)
    actions = np.append(kept[1:] - 1, min(int(kept[-1]) + step - 1, num_frames - 1))
    return kept, actions


def check_finite(values: Mapping[str, np.ndarray | torch.Tensor], *, episode: Any, frames: Sequence[int] | None = None,
                 where: Any) -> None:
    """Raises a :class:`DatasetError` naming the episode, frame and feature of the first NaN or inf.

    Args:
        values: ``{feature name: [num_frames, ...] array}``.

    Keyword Args:
        episode: the source's episode id, for the message.
        frames: the source's frame index of each row. Defaults to ``None`` (the row number).
        where: the source (a path), for the message.

    Examples:
        >>> check_finite({"action": np.array([[0.0], [np.nan]])}, episode=4, where="data/")
        Traceback (most recent call last):
        ...
        rpt_torchrl.errors.DatasetError: data/: action is NaN at episode 4, frame 1: fix or drop that episode in the source; nothing was imported from it.
    """
    for name, value in values.items():
        array = np.asarray(value.numpy() if isinstance(value, torch.Tensor) else value, dtype=np.float64)
        bad = ~np.isfinite(array.reshape(array.shape[0], -1)).all(-1)
        if bad.any():
            row = int(np.flatnonzero(bad)[0])
            frame = int(frames[row]) if frames is not None else row
            kind = "NaN" if np.isnan(array[row]).any() else "infinite"
            raise DatasetError(f"{where}: {name} is {kind} at episode {episode}, frame {frame}: fix or drop that "
                               "episode in the source; nothing was imported from it.")


def resize_frames(frames: torch.Tensor, size: int) -> torch.Tensor:
    """``uint8 [n, H, W, 3]`` frames resized to ``[n, size, size, 3]`` (bilinear, antialiased; a no-op at that size).

    The aspect ratio is not kept: a 480 × 640 camera is squeezed to a square, its whole view kept.

    Examples:
        >>> resize_frames(torch.zeros(2, 48, 64, 3, dtype=torch.uint8), 32).shape
        torch.Size([2, 32, 32, 3])
    """
    if frames.shape[1:3] == (size, size):
        return frames.contiguous()
    x = frames.permute(0, 3, 1, 2).float()
    x = torch.nn.functional.interpolate(x, size=(size, size), mode="bilinear", antialias=True, align_corners=False)
    return x.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).contiguous()


def episode_rows(images: Mapping[str, torch.Tensor], state: torch.Tensor, action: torch.Tensor) -> TensorDict:
    """One episode in our row layout (the episode id is set by :func:`write_dataset`)."""
    n = state.shape[0]
    td = TensorDict({STATE_KEY: state.to(torch.float32), ACTION_KEY: action.to(torch.float32),
                     EPISODE_KEY: torch.zeros(n, dtype=torch.int64)}, [n])
    for cam, frames in images.items():
        td.set(image_key(cam), frames)
    return td


def write_dataset(out: str | os.PathLike, episodes: Sequence[tuple[Any, Callable[[], TensorDictBase]]], *,
                  origin: dict[str, Any], meta: dict[str, Any], command: str | None = None, progress: bool = True,
                  what: str = "import") -> dict[str, Any]:
    """Writes the episodes into the dataset directory ``out``, resumably; returns its ``meta.json``.

    Episode ``i`` of ``episodes`` becomes our episode ``i``. Each is stored as a shard the moment
    it is converted; Ctrl-C keeps the finished ones and the same call again converts only the
    rest. A finished dataset of the same ``origin`` is returned as it is; another ``origin`` is
    refused, naming the fields that differ.

    Args:
        out: the dataset directory.
        episodes: ``(source episode id, thunk)`` per episode; the thunk returns the episode's rows
            (:func:`episode_rows`) and runs only for episodes not stored yet.

    Keyword Args:
        origin: where the data comes from and how it was mapped (``meta["origin"]``; a resume
            must match it).
        meta: the other fields of ``meta.json`` (``task``, ``robot``, ``cameras``, ``image_size``,
            ``control_hz``).
        command: the command line, recorded. Defaults to ``None``.
        progress: show a progress bar. Defaults to ``True``.
        what: the command's name, for messages. Defaults to ``"import"``.

    Raises:
        DatasetError: ``out`` holds another dataset or another import's shards.
        CollectionInterrupted: on Ctrl-C, once the finished episodes are stored.
    """
    from rpt_torchrl.data.collection import CollectionInterrupted

    out = pathlib.Path(out)
    prepare_out(out, command=what)
    partial = out / "partial"
    fix = "use another --out directory, or the settings it was imported with"
    if (out / META_FILE).exists():
        old = read_meta(out)
        check_identity(old.get("origin") or {}, origin, where=out, fields=origin, error=DatasetError, fix=fix)
        logger.info("%s already holds this import; nothing to do.", out)
        shutil.rmtree(partial, ignore_errors=True)  # left by a run killed between meta.json and its cleanup
        return old
    if (partial / "config.json").exists() and read_shards(partial, set())[0]:  # episodes of an unfinished run
        check_identity(json.loads((partial / "config.json").read_text()), origin, where=partial, fields=origin,
                       error=DatasetError, fix=f"rerun with the settings it was started with, or remove {partial} "
                                               "to start over")
    partial.mkdir(exist_ok=True)
    write_json_atomic(partial / "config.json", origin)
    records, _ = read_shards(partial, set())
    done = {r["episode"] for r in records}
    from tqdm.auto import tqdm

    bar = tqdm(total=len(episodes), initial=len(done), unit="ep", disable=not progress, desc=what)
    try:
        index = next_shard(partial)
        for i, (source_id, rows) in enumerate(episodes):
            if i in done:
                continue
            td = rows()
            td.set(EPISODE_KEY, torch.full((td.shape[0],), i, dtype=torch.int64))
            write_shard(partial, index, td, {"episode": i, "source_episode": source_id, "length": td.shape[0],
                                             "stored": True})
            index += 1
            bar.update(1)
    except KeyboardInterrupt:
        kept = len(read_shards(partial, set())[0])
        raise CollectionInterrupted(kept=kept, wanted=len(episodes), out=out) from None
    finally:
        bar.close()
    records, shard_dirs = read_shards(partial, set())
    if not shard_dirs:
        raise DatasetError(f"the source of {out} has no episodes; nothing to store.")
    data_dir, lengths = consolidate(out, shard_dirs, version=0)
    data = TensorDict.load_memmap(data_dir)
    records.sort(key=lambda r: r["episode"])
    full = {
        "format_version": FORMAT_VERSION,
        **meta,
        "num_episodes": len(records),
        "num_steps": sum(lengths),
        "min_episode_length": min(lengths),
        "max_episode_length": max(lengths),
        "success_rate": None,
        "num_attempts": len(records),
        "episodes": [{"episode": r["episode"], "length": r["length"], "source_episode": r["source_episode"]}
                     for r in records],
        "attempts": records,
        "origin": origin,
        "command": command,
        "statistics": {"state": statistics(data.get(STATE_KEY)), "action": statistics(data.get(ACTION_KEY))},
        "data_dir": data_dir.name,
        "data_version": 0,
    }
    write_json_atomic(out / META_FILE, full)
    shutil.rmtree(partial)
    return full


def _flat(data: Any) -> TensorDictBase:
    """The rows of a tensordict or a replay buffer, as one flat ``[N]`` tensordict in storage order."""
    if not isinstance(data, TensorDictBase):
        if not hasattr(data, "storage"):
            raise TypeError(f"from_tensordict takes a TensorDict or a TorchRL replay buffer; got {type(data).__name__}.")
        data = data[:]
    if data.ndim == 0:
        raise ValueError("from_tensordict needs rows (a tensordict with a batch dimension); got batch_size [].")
    return data.reshape(-1)


def _images_hwc(value: torch.Tensor, name: str) -> torch.Tensor:
    """``[n, H, W, 3]`` uint8 from ``[n, H, W, 3]`` or ``[n, 3, H, W]``, uint8 or float in [0, 1]."""
    if value.ndim != 4 or 3 not in (value.shape[-1], value.shape[1]):
        raise DatasetError(f"camera {name}: images must be [N, H, W, 3] or [N, 3, H, W]; got {list(value.shape)}: "
                           "map an RGB image key.")
    if value.shape[-1] != 3:
        value = value.permute(0, 2, 3, 1)
    if value.dtype != torch.uint8:
        if value.numel() and float(value.max()) > 1.0:
            raise DatasetError(f"camera {name}: float images go up to {float(value.max()):g}, so they are not in [0, 1]: "
                               "pass them as uint8 (0..255), or divide by 255.")
        value = (value.float() * 255).round().clamp(0, 255).to(torch.uint8)
    return value


def _default_cameras(td: TensorDictBase) -> dict[str, Any]:
    images = td.get(IMAGE_KEY, None)
    if images is None:
        return {}
    if isinstance(images, TensorDictBase):
        return {cam: (*IMAGE_KEY, cam) for cam in images.keys()}
    return {IMAGE_KEY[-1]: IMAGE_KEY}


def from_tensordict(data: Any, out: str | os.PathLike, *, key_map: Mapping[str, Any] | None = None,
                    episode_key: Any = EPISODE_KEY, fps: float = CONTROL_HZ, control_hz: float = CONTROL_HZ,
                    image_size: int | None = None, task: str = "tensordict", robot: str | None = None,
                    progress: bool = False) -> dict[str, Any]:
    """Any TorchRL trajectory storage (a tensordict or a replay buffer) as one of our datasets.

    Rows are grouped into episodes by ``episode_key`` (storage order kept within each), resampled
    from ``fps`` to ``control_hz`` (:func:`frame_selection`), images turned into ``uint8
    [size, size, 3]``, checked for NaN/inf, and written by :func:`write_dataset`: the result opens
    with :func:`~rpt_torchrl.data.load_dataset` and encodes, pre-trains and fine-tunes like a
    collected dataset.

    Args:
        data: a ``TensorDict`` of rows (``[N]``, or ``[workers, T]`` as collectors give), or a
            replay buffer (its rows in storage order).
        out: the dataset directory to write.

    Keyword Args:
        key_map: which entries are ``"cameras"`` (``{name: key}``), ``"state"`` and ``"action"``.
            Defaults to ``None``: the :mod:`torchrl.data.vla` keys — every camera under
            ``("observation", "image")``, ``("observation", "state")``, ``"action"``.
        episode_key: the episode id entry. Defaults to ``"episode"``; when the data lacks it,
            a collector's ``("collector", "traj_ids")`` is used.
        fps: the data's rate. Defaults to ``10``.
        control_hz: the rate to store. Defaults to ``10`` (``keys.CONTROL_HZ``).
        image_size: square side to resize images to. Defaults to ``None`` (kept; they must be square).
        task: the dataset's task name in ``meta.json``. Defaults to ``"tensordict"``.
        robot: the robot's name in ``meta.json``. Defaults to ``None``.
        progress: show a progress bar. Defaults to ``False``.

    Returns:
        the dataset's ``meta.json``; ``meta["origin"]`` records ``kind: "tensordict"``, the key
        map, the episode key and the resampling.

    Raises:
        DatasetError: a mapped key is missing (the message lists the keys there are), images are
            not RGB or not square without ``image_size``, or values are NaN/inf (episode and
            frame named).

    .. note::
        A circular buffer that has wrapped stores rows out of time order: pass the rows in
        time order (e.g. ``rb[:]`` re-ordered) or episodes come out scrambled.

    Examples:
        >>> import tempfile
        >>> td = TensorDict({"observation": {"state": torch.randn(6, 8),
        ...                                  "image": {"hand": torch.zeros(6, 3, 16, 16, dtype=torch.uint8)}},
        ...                  "action": torch.randn(6, 8), "episode": torch.tensor([0, 0, 0, 1, 1, 1])}, [6])
        >>> meta = from_tensordict(td, tempfile.mkdtemp())
        >>> meta["num_episodes"], meta["cameras"], meta["image_size"]
        (2, ['hand'], 16)
    """
    rows = _flat(data)
    keys = set(rows.keys(True, True))
    if episode_key not in keys and episode_key == EPISODE_KEY and ("collector", "traj_ids") in keys:
        episode_key = ("collector", "traj_ids")
    key_map = dict(key_map or {})
    cameras = dict(key_map.get("cameras") or _default_cameras(rows))
    state_key, action_key = key_map.get("state", STATE_KEY), key_map.get("action", ACTION_KEY)
    known = sorted(str(k) for k in keys)
    for name, key in [("episode_key", episode_key), ("state", state_key), ("action", action_key),
                      *((f"camera {c}", k) for c, k in cameras.items())]:
        if rows.get(key, None) is None:
            raise DatasetError(f"from_tensordict: {name} maps to {key!r}, which the data lacks; it has {known}: "
                               "pass key_map={'cameras': {...}, 'state': KEY, 'action': KEY} (or episode_key=KEY).")
    sizes = set()
    for cam, key in cameras.items():
        frames = _images_hwc(rows.get(key)[:1], cam)
        sizes.add(tuple(frames.shape[1:3]))
        if image_size is None and frames.shape[1] != frames.shape[2]:
            raise DatasetError(f"camera {cam}: images are {frames.shape[1]}x{frames.shape[2]}, not square: "
                               "pass image_size=SIDE to resize them.")
    if image_size is None and len(sizes) > 1:
        raise DatasetError(f"cameras {list(cameras)} have different sizes {sorted(sizes)}: pass image_size=SIDE.")
    size = image_size if image_size is not None else (next(iter(sizes))[0] if sizes else None)
    ids = rows.get(episode_key).reshape(rows.shape[0], -1)[:, 0]
    order = list(dict.fromkeys(ids.tolist()))

    def convert(episode: int) -> TensorDictBase:
        part = rows[ids == episode]
        state = part.get(state_key).reshape(part.shape[0], -1).float()
        action = part.get(action_key).reshape(part.shape[0], -1).float()
        check_finite({"state": state, "action": action}, episode=episode, where="from_tensordict")
        kept, acts = frame_selection(part.shape[0], fps=fps, control_hz=control_hz)
        kept_t, acts_t = torch.as_tensor(kept), torch.as_tensor(acts)
        images = {cam: resize_frames(_images_hwc(part.get(key)[kept_t], cam), size) for cam, key in cameras.items()}
        return episode_rows(images, state[kept_t], action[acts_t])

    origin = {
        "kind": "tensordict",
        "key_map": {"cameras": {c: list(k) if isinstance(k, tuple) else k for c, k in cameras.items()},
                    "state": list(state_key) if isinstance(state_key, tuple) else state_key,
                    "action": list(action_key) if isinstance(action_key, tuple) else action_key},
        "episode_key": list(episode_key) if isinstance(episode_key, tuple) else episode_key,
        "resampling": {"source_fps": fps, "control_hz": control_hz, "rule": RESAMPLING_RULE},
        "image_size": size,
        "num_source_episodes": len(order),
        "num_source_rows": rows.shape[0],
    }
    meta = {"task": task, "robot": robot, "cameras": list(cameras), "image_size": size, "control_hz": control_hz}
    return write_dataset(out, [(e, (lambda e=e: convert(e))) for e in order], origin=origin, meta=meta,
                         progress=progress, what="from_tensordict")
