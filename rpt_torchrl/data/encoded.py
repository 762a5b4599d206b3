"""Encoded datasets in memory: latents, states, actions and episode ids, their statistics, their encoder.

Pre-training, fine-tuning, TD3+BC and input-importance all read encoded datasets
(``rpt-torchrl encode`` output) through :func:`load_encoded`; :func:`check_same_encoder` refuses
to train on latents of one encoder a model pre-trained on another encoder's latents.
:func:`load_embodiments` groups datasets by robot, for pre-training across robots.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

import torch
from tensordict import TensorDictBase

from rpt_torchrl.data.dataset import load_dataset
from rpt_torchrl.data.format import read_meta
from rpt_torchrl.errors import DatasetError
from rpt_torchrl.keys import ACTION_KEY, CAMERAS, EPISODE_KEY, LATENT_KEY, STATE_KEY
from rpt_torchrl.models.embodiment import Embodiment, embodiment_name
from rpt_torchrl.models.normalization import flat_statistics

__all__ = ["EmbodimentData", "check_same_encoder", "describe_encoder", "input_statistics", "load_embodiments",
           "load_encoded"]


def load_encoded(paths: str | os.PathLike | Sequence[str | os.PathLike], *,
                 extra_keys: Sequence = ()) -> tuple[TensorDictBase, dict[str, Any]]:
    """Latents, states, actions and episode ids of encoded datasets (in memory), and their metadata.

    Args:
        paths: one encoded dataset directory or several (encoded by the same encoder).

    Keyword Args:
        extra_keys: more entries to read (e.g. ``[("next", "reward")]`` for offline RL). Defaults to ``()``.

    Returns:
        ``(data, info)``: ``data`` a TensorDict of steps, ``info`` with ``paths``, ``tasks``,
        ``encoder`` (the datasets' ``meta["encoder"]``), ``num_episodes`` and ``num_steps``.

    Raises:
        DatasetError: if a dataset has no latents, or the datasets were encoded by different encoders.

    Examples:
        >>> data, info = load_encoded("runs/encoded/pick")  # doctest: +SKIP
        >>> data["observation", "latent"].shape[-2:], info["encoder"]["sha256"][:12]  # doctest: +SKIP
        (torch.Size([3, 192]), '5f1c0e2a9b3d')
    """
    single = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    for path in single:
        if LATENT_KEY not in load_dataset(path).storage[:].keys(True, True):
            raise DatasetError(f"{path} holds no {LATENT_KEY} entry: encode it first with "
                               "`rpt-torchrl encode --data DIR --encoder ENCODER --out DIR_ENCODED`.")
    dataset = load_dataset(paths, keys=[LATENT_KEY, STATE_KEY, ACTION_KEY, EPISODE_KEY, *extra_keys])
    metas = dataset.metadata.get("sources", [dataset.metadata])
    data = dataset.storage[:]
    encoders = [m.get("encoder") for m in metas]
    if any(e != encoders[0] for e in encoders):
        raise DatasetError(f"datasets {paths} were encoded by different encoders: encode them all with one encoder.")
    data = data.to_tensordict()
    info = {"paths": [str(pathlib.Path(p).resolve()) for p in single],
            "tasks": [m.get("task") for m in metas], "encoder": encoders[0],
            "num_episodes": int(torch.unique(data.get(EPISODE_KEY)).numel()), "num_steps": data.shape[0]}
    return data, info


def input_statistics(data: TensorDictBase) -> dict[str, dict[str, torch.Tensor]]:
    """Per-dimension mean/std of latents (over cameras too), states and actions.

    Examples:
        >>> from tensordict import TensorDict
        >>> td = TensorDict({"observation": {"latent": torch.ones(4, 3, 2), "state": torch.zeros(4, 8)},
        ...                  "action": torch.zeros(4, 8)}, [4])
        >>> input_statistics(td)["latent"]["mean"]
        tensor([1., 1.])
    """
    return {"latent": flat_statistics(data.get(LATENT_KEY)), "state": flat_statistics(data.get(STATE_KEY)),
            "action": flat_statistics(data.get(ACTION_KEY))}


def describe_encoder(encoder: Mapping[str, Any] | None) -> str:
    """``spec (sha256 1234abcd5678, pool mean)``: how errors name an encoder.

    Examples:
        >>> describe_encoder({"spec": "runs/vision/encoder.pt", "sha256": "0123456789abcdef", "pool": "mean"})
        'runs/vision/encoder.pt (sha256 0123456789ab, pool mean)'
        >>> describe_encoder(None)
        'an unrecorded encoder'
    """
    if not encoder:
        return "an unrecorded encoder"
    sha = encoder.get("sha256")
    name = encoder.get("spec") or encoder.get("name") or "an encoder"
    return f"{name} (sha256 {sha[:12] if sha else 'unrecorded'}, pool {encoder.get('pool', 'unrecorded')})"


def check_same_encoder(pretrained: Mapping[str, Any] | None, data: Mapping[str, Any] | None, *, where: Any) -> None:
    """Raises unless both record the same encoder file (``sha256``) and pooling.

    Latents of two encoders of the same width fit the same model but mean different things;
    only the recorded encoder tells them apart. Identities that record no ``sha256`` on either
    side (hand-made datasets) are not compared.

    Args:
        pretrained: ``meta["encoder"]`` of the data the model was pre-trained on.
        data: ``meta["encoder"]`` of the data about to be used.

    Keyword Args:
        where: the pre-training run, for the message.

    Raises:
        DatasetError: the encoders differ; the message names both (spec, sha256 prefix, pool).

    Examples:
        >>> a = {"spec": "a.pt", "sha256": "aaaaaaaaaaaaaaaa", "pool": "mean"}
        >>> check_same_encoder(a, dict(a, spec="copy/a.pt"), where="runs/pretrain")
        >>> check_same_encoder(a, dict(a, spec="b.pt", sha256="bbbbbbbbbbbbbbbb"), where="runs/pretrain")
        Traceback (most recent call last):
        ...
        rpt_torchrl.errors.DatasetError: runs/pretrain was pre-trained on latents of a.pt (sha256 aaaaaaaaaaaa, pool mean), this data was encoded by b.pt (sha256 bbbbbbbbbbbb, pool mean): encode it with the pre-training encoder (or pre-train on this encoder's latents).
    """
    first, second = dict(pretrained or {}), dict(data or {})
    if first.get("sha256") is None and second.get("sha256") is None:
        return
    if (first.get("sha256"), first.get("pool")) != (second.get("sha256"), second.get("pool")):
        raise DatasetError(f"{where} was pre-trained on latents of {describe_encoder(pretrained)}, this data was "
                           f"encoded by {describe_encoder(data)}: encode it with the pre-training encoder (or "
                           "pre-train on this encoder's latents).")


class EmbodimentData(NamedTuple):
    """One robot's encoded data: its :class:`~rpt_torchrl.models.Embodiment`, its steps and their
    info (:func:`load_encoded`'s)."""

    embodiment: Embodiment
    data: TensorDictBase
    info: dict[str, Any]


def _shapes(path: pathlib.Path, meta: Mapping[str, Any]) -> tuple[int, int, int]:
    """``(cameras, state_dim, action_dim)`` of a dataset's stored steps (memory-mapped, nothing read)."""
    from tensordict import TensorDict

    data = TensorDict.load_memmap(path / meta["data_dir"])
    if LATENT_KEY not in data.keys(True, True):
        raise DatasetError(f"{path} holds no {LATENT_KEY} entry: encode it first with "
                           "`rpt-torchrl encode --data DIR --encoder ENCODER --out DIR_ENCODED`.")
    return data.get(LATENT_KEY).shape[-2], data.get(STATE_KEY).shape[-1], data.get(ACTION_KEY).shape[-1]


def load_embodiments(paths: str | os.PathLike | Sequence[str | os.PathLike], *,
                     cameras: Sequence[str] = CAMERAS) -> list[EmbodimentData]:
    """Encoded datasets grouped by robot: one :class:`EmbodimentData` per robot, in order of first appearance.

    A dataset's robot is ``meta.json``'s ``robot`` (``collect`` and ``import`` record it); its
    cameras are ``meta.json``'s ``cameras`` (else the first of ``cameras``, then ``camera_<k>``); its
    state and action sizes are those of its stored steps, never assumed. Datasets of one robot
    are combined by :func:`load_encoded` (they must agree on cameras and sizes); robots differ in
    anything else. Every dataset must come from one encoder (:func:`check_same_encoder`).

    Args:
        paths: encoded dataset directories.

    Keyword Args:
        cameras: the names of unnamed cameras, in latent order. Defaults to ``("hand", "left", "right")``.

    Raises:
        DatasetError: naming the datasets, when one robot's datasets disagree on cameras or sizes,
            or when the datasets come from different encoders.

    Examples:
        >>> groups = load_embodiments(["encoded/pick", "encoded/aloha_cube"])  # doctest: +SKIP
        >>> [(g.embodiment.name, g.embodiment.state_dim) for g in groups]  # doctest: +SKIP
        [('franka_panda', 8), ('aloha', 14)]
    """
    single = [paths] if isinstance(paths, (str, os.PathLike)) else list(paths)
    if not single:
        raise DatasetError("no dataset given: pass at least one encoded directory.")
    found: dict[Any, dict[str, Any]] = {}
    for path in map(pathlib.Path, single):
        meta = read_meta(path)
        n_cams, state_dim, action_dim = _shapes(path, meta)
        names = tuple(meta.get("cameras") or (meta.get("encoder") or {}).get("cameras") or ())
        if not names:  # the defaults, then camera_<k> for any beyond them
            names = (*cameras, *(f"camera_{k}" for k in range(len(cameras), n_cams)))[:n_cams]
        if len(names) != n_cams:
            raise DatasetError(f"{path}: meta.json names cameras {list(names)} but its steps hold {n_cams} latents.")
        robot = meta.get("robot")
        shape = (names, state_dim, action_dim)
        group = found.setdefault(robot, {"paths": [], "shape": shape, "encoder": meta.get("encoder")})
        if group["shape"] != shape:
            first = group["paths"][0]
            raise DatasetError(f"{first} and {path} are both robot {robot!r} but differ (cameras, state, action: "
                               f"{group['shape']} vs {shape}): give one of them its own 'robot' in meta.json, or "
                               "encode them with the same cameras.")
        group["paths"].append(path)
    groups = list(found.values())
    for group in groups[1:]:
        _check_one_encoder(groups[0], group)
    taken: set[str] = set()
    out = []
    for robot, group in found.items():
        name, k = embodiment_name(robot), 2
        while name in taken:
            name, k = f"{embodiment_name(robot)}_{k}", k + 1
        taken.add(name)
        names, state_dim, action_dim = group["shape"]
        data, info = load_encoded(group["paths"])
        embodiment = Embodiment(name, cameras=names, state_dim=state_dim, action_dim=action_dim, robot=robot)
        out.append(EmbodimentData(embodiment, data, info))
    return out


def _check_one_encoder(first: Mapping[str, Any], other: Mapping[str, Any]) -> None:
    """Robots may differ in cameras; their latents must still come from one encoder file and pooling."""
    a, b = dict(first["encoder"] or {}), dict(other["encoder"] or {})
    a.pop("cameras", None), b.pop("cameras", None)
    if a != b:
        raise DatasetError(f"datasets {[str(p) for p in first['paths']]} and {[str(p) for p in other['paths']]} were "
                           f"encoded by different encoders ({describe_encoder(first['encoder'])} vs "
                           f"{describe_encoder(other['encoder'])}): encode every robot's data with one encoder.")
