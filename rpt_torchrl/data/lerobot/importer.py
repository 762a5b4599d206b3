"""``rpt-torchrl import --lerobot DIR``: a LeRobot dataset on disk as one of our datasets."""

from __future__ import annotations

import dataclasses
import os
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch

from rpt_torchrl.data.convert import RESAMPLING_RULE, check_finite, episode_rows, frame_selection, resize_frames, \
    write_dataset
from rpt_torchrl.data.format import DEFAULT_IMAGE_SIZE
from rpt_torchrl.data.lerobot.recipes import RECIPES, Recipe
from rpt_torchrl.data.lerobot.source import IMAGE_DTYPES, LeRobotSource
from rpt_torchrl.errors import DatasetError
from rpt_torchrl.keys import CAMERAS, CONTROL_HZ

__all__ = ["DEFAULT_ACTION", "DEFAULT_STATE", "IMAGE_PREFIX", "LeRobotImportConfig", "import_lerobot"]

IMAGE_PREFIX = "observation.images."
"""LeRobot's camera feature prefix: ``observation.images.hand`` becomes our camera ``hand``."""
DEFAULT_STATE = ("observation.state",)
DEFAULT_ACTION = ("action",)


def _names(value: str | Sequence[str] | None) -> tuple[str, ...] | None:
    if value is None:
        return None
    if isinstance(value, str):
        value = value.split(",")
    return tuple(v.strip() for v in value if v.strip()) or None


def camera_name(feature: str) -> str:
    """Our name for a camera feature: ``observation.images.hand`` → ``hand``.

    Examples:
        >>> camera_name("observation.images.wrist"), camera_name("top.rgb")
        ('wrist', 'top_rgb')
    """
    name = feature[len(IMAGE_PREFIX):] if feature.startswith(IMAGE_PREFIX) else feature
    return name.replace(".", "_")


@dataclasses.dataclass
class LeRobotImportConfig:
    """What ``rpt-torchrl import --lerobot`` reads and how it maps it onto our rows.

    Attributes:
        cameras: ``{our name: feature}``, or features (``"observation.images.hand"`` → ``hand``)
            or ``"NAME=FEATURE"`` strings. ``None``: the recipe's, else every ``video`` / ``image``
            feature (ours, ``hand``/``left``/``right``, first in that order).
        state: features concatenated into the state. ``None``: the recipe's, else
            ``observation.state``.
        action: features concatenated into the action. ``None``: the recipe's, else ``action``.
        fps: the control rate to store (the data is resampled to it). Defaults to 10 Hz.
        image_size: square side of the stored images. Defaults to ``collect``'s.
        recipe: a named mapping (:data:`~rpt_torchrl.data.lerobot.recipes.RECIPES`), e.g.
            ``berkeley_rpt``. Defaults to ``None`` (the features as they are).
        max_episodes: import only the first N episodes. Defaults to ``None`` (all).

    Examples:
        >>> LeRobotImportConfig(cameras=["observation.images.top", "hand=observation.images.wrist"]).cameras
        {'top': 'observation.images.top', 'hand': 'observation.images.wrist'}
    """

    cameras: Mapping[str, str] | Sequence[str] | str | None = None
    state: Sequence[str] | str | None = None
    action: Sequence[str] | str | None = None
    fps: float = CONTROL_HZ
    image_size: int = DEFAULT_IMAGE_SIZE
    recipe: str | None = None
    max_episodes: int | None = None

    def __post_init__(self) -> None:
        if self.cameras is not None and not isinstance(self.cameras, Mapping):
            pairs = {}
            for item in _names(self.cameras) or ():
                name, _, feature = item.rpartition("=")
                pairs[name or camera_name(feature)] = feature
            self.cameras = pairs or None
        elif self.cameras is not None:
            self.cameras = dict(self.cameras)
        self.state, self.action = _names(self.state), _names(self.action)
        if self.recipe is not None and self.recipe not in RECIPES:
            raise ValueError(f"recipe must be one of {sorted(RECIPES)}; got {self.recipe!r}.")
        if isinstance(self.image_size, bool) or not isinstance(self.image_size, int) or self.image_size < 8:
            raise ValueError(f"image_size must be an int >= 8 (pixels); got {self.image_size!r}.")
        if not isinstance(self.fps, (int, float)) or isinstance(self.fps, bool) or not self.fps > 0:
            raise ValueError(f"fps must be a positive number (the control rate in Hz); got {self.fps!r}.")
        if self.max_episodes is not None and (not isinstance(self.max_episodes, int) or self.max_episodes < 1):
            raise ValueError(f"max_episodes must be a positive int or None; got {self.max_episodes!r}.")


def _default_cameras(source: LeRobotSource) -> dict[str, str]:
    named = {camera_name(f): f for f in source.camera_features()}
    order = [c for c in CAMERAS if c in named] + [c for c in named if c not in CAMERAS]
    return {c: named[c] for c in order}


def _key_map(source: LeRobotSource, config: LeRobotImportConfig, recipe: Recipe | None) -> tuple[dict, tuple, tuple]:
    cameras = config.cameras or (recipe.cameras if recipe else _default_cameras(source))
    state = config.state or (recipe.state if recipe else DEFAULT_STATE)
    action = config.action or (recipe.action if recipe else DEFAULT_ACTION)
    for cam, feature in cameras.items():
        dtype = source.check_feature(feature, role=f"camera {cam}").get("dtype")
        if dtype not in IMAGE_DTYPES:
            raise DatasetError(f"{source.root}: camera {cam} maps to {feature!r}, a {dtype} feature, not a video or "
                               f"image; camera features: {source.camera_features()}.")
    for role, names in (("state", state), ("action", action)):
        for name in names:
            dtype = source.check_feature(name, role=role).get("dtype")
            if dtype in IMAGE_DTYPES or dtype == "string":
                raise DatasetError(f"{source.root}: {role} feature {name!r} is a {dtype} feature, not numbers: pass "
                                   f"numeric features to --{role}.")
    if recipe is not None and recipe.camera_size is not None:
        for cam, feature in cameras.items():
            declared = source.declared_size(feature)
            if declared is not None and declared != recipe.camera_size:
                h, w = recipe.camera_size
                raise DatasetError(f"{source.root}: camera {feature} is {declared[0]}x{declared[1]}, the "
                                   f"{recipe.name} recipe expects {h}x{w}: this is not the {recipe.name} data "
                                   "(import it without --recipe, naming its features).")
    return dict(cameras), tuple(state), tuple(action)


def import_lerobot(src: str | os.PathLike, out: str | os.PathLike, config: LeRobotImportConfig | None = None, *,
                   command: str | None = None, progress: bool = True) -> dict[str, Any]:
    """Imports the LeRobot dataset in ``src`` (v2.1 or v3.0) as our dataset ``out``; returns its ``meta.json``.

    Each episode is read (parquet columns; frames decoded from mp4 or parquet images), checked
    for NaN/inf, resampled to ``config.fps`` with images, state and action kept aligned, its
    images resized to ``config.image_size``, and stored as a shard the moment it is done
    (:func:`~rpt_torchrl.data.convert.write_dataset`): Ctrl-C keeps the finished episodes and the
    same command again does the rest. Statistics come from the imported rows (the dataset's
    ``stats.json`` is never read). ``meta["origin"]`` records the source, its version, the key
    map, the recipe and the resampling.

    Args:
        src: the LeRobot dataset's folder.
        out: our dataset directory to write.
        config: what to read and how to map it. Defaults to ``None`` (``LeRobotImportConfig()``).

    Keyword Args:
        command: the command line, recorded in ``meta.json``. Defaults to ``None``.
        progress: show a progress bar. Defaults to ``True``.

    Raises:
        DatasetError: a missing ``info.json``, an unknown feature (the message lists the
            dataset's), a video shorter than its episode, NaN or infinite values (episode and
            frame named), a camera of another size than declared, or ``out`` holding another
            dataset.
        MissingExtraError: pyarrow or PyAV is not installed.
        CollectionInterrupted: Ctrl-C, once the finished episodes are stored.

    Examples:
        >>> meta = import_lerobot("~/data/berkeley_rpt", "data/berkeley_rpt",  # doctest: +SKIP
        ...                       LeRobotImportConfig(recipe="berkeley_rpt"))
        >>> meta["control_hz"], meta["cameras"], meta["origin"]["version"]  # doctest: +SKIP
        (10, ['hand'], 'v3.0')
    """
    config = config or LeRobotImportConfig()
    source = LeRobotSource(src)
    recipe = RECIPES[config.recipe] if config.recipe else None
    cameras, state_names, action_names = _key_map(source, config, recipe)
    frame_selection(1, fps=source.fps, control_hz=config.fps)  # a rate above the data's is refused before writing
    episodes = source.episodes[: config.max_episodes]
    image_columns = [f for f in cameras.values() if source.features[f].get("dtype") == "image"]
    numeric = list(dict.fromkeys([*state_names, *action_names]))

    def convert(episode: dict) -> Any:
        index = int(episode["episode_index"])
        columns, frames = source.read_columns(episode, [*numeric, *image_columns])
        values = {name: source.numbers(columns[name]) for name in numeric}
        check_finite(values, episode=index, frames=frames, where=source.root)
        state = np.concatenate([values[n] for n in state_names], 1)
        action = np.concatenate([values[n] for n in action_names], 1)
        if recipe is not None and (state.shape[1], action.shape[1]) != (recipe.state_dim, recipe.action_dim):
            raise DatasetError(f"{source.root}: the {recipe.name} recipe reads a {recipe.state_dim}-d state and a "
                               f"{recipe.action_dim}-d action; {list(state_names)} give {state.shape[1]} and "
                               f"{list(action_names)} give {action.shape[1]}: name the right features.")
        kept, acts = frame_selection(state.shape[0], fps=source.fps, control_hz=config.fps)
        if recipe is not None:
            state, action = recipe.convert(state, action, kept, acts)
        else:
            state, action = state[kept], action[acts]
        images = {}
        for cam, feature in cameras.items():
            frames_rgb, size = source.frames(episode, feature, kept, images=columns.get(feature))
            declared = source.declared_size(feature)
            if declared is not None and tuple(size) != declared:
                raise DatasetError(f"{source.root}: camera {feature} of episode {index} is {size[0]}x{size[1]}, "
                                   f"meta/info.json declares {declared[0]}x{declared[1]}: fix the feature's shape "
                                   "in info.json, or re-encode the camera at its declared size.")
            images[cam] = resize_frames(torch.from_numpy(np.stack(frames_rgb)), config.image_size)
        return episode_rows(images, torch.from_numpy(state), torch.from_numpy(action))

    origin = {
        "kind": "lerobot",
        "path": str(source.root.resolve()),
        "version": source.version,
        "robot_type": source.info.get("robot_type"),
        "key_map": {"cameras": cameras, "state": list(state_names), "action": list(action_names)},
        "recipe": config.recipe,
        "resampling": {"source_fps": source.fps, "control_hz": config.fps, "rule": RESAMPLING_RULE},
        "image_size": config.image_size,
        "num_source_episodes": len(episodes),
    }
    named = f"lerobot:{pathlib.Path(source.root).resolve().name}"
    meta = {
        "task": config.recipe or named,
        # two datasets without a robot_type are not one robot: multi-robot pre-training groups by this name
        "robot": source.info.get("robot_type") or named,
        "cameras": list(cameras),
        "image_size": config.image_size,
        "control_hz": config.fps,
        "tasks": sorted(set(source.tasks.values())),
    }
    return write_dataset(out, [(int(e["episode_index"]), (lambda e=e: convert(e))) for e in episodes],
                         origin=origin, meta=meta, command=command, progress=progress, what="import")
