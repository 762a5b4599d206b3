"""Encoded datasets in memory: latents, states, actions and episode ids, their statistics, their encoder.

Pre-training, fine-tuning, TD3+BC and input-importance all read encoded datasets
(``rpt-torchrl encode`` output) through :func:`load_encoded`; :func:`check_same_encoder` refuses
to train on latents of one encoder a model pre-trained on another encoder's latents.
"""

from __future__ import annotations

import os
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

from rpt_torchrl.data.dataset import load_dataset
from rpt_torchrl.errors import DatasetError
from rpt_torchrl.keys import ACTION_KEY, EPISODE_KEY, LATENT_KEY, STATE_KEY
from rpt_torchrl.models.normalization import flat_statistics

__all__ = ["check_same_encoder", "describe_encoder", "input_statistics", "load_encoded"]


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
