"""Encode once: a copy of a dataset with frozen-encoder latents, so training never runs the ViT.

The output is an ordinary dataset directory (``load_dataset`` opens it) whose rows carry
``("observation", "latent")`` float32 ``[n_cams, D]`` (by default instead of the pixels),
computed by :class:`~rpt_torchrl.vision.LatentVisionTransform` itself. It is built in a
temporary folder beside ``dst`` (``meta.json`` last) and renamed into place
(:func:`~rpt_torchrl.atomic.atomic_directory`), so ``dst`` either does not exist or is
complete. ``meta.json`` is the source's, plus ``"encoder"``
(the encoder's identity and the camera order), ``"latent_dim"``, ``statistics["latent"]``
(per dimension, over all cameras) and ``"source"``.
"""

from __future__ import annotations

import copy
import logging
import os
import pathlib
from typing import Any

import torch
from tensordict import TensorDict

from rpt_torchrl.atomic import atomic_directory, write_json_atomic
from rpt_torchrl.data.format import META_FILE, read_meta, statistics
from rpt_torchrl.device import resolve_device, to_device
from rpt_torchrl.errors import DatasetError
from rpt_torchrl.identity import same_identity
from rpt_torchrl.keys import LATENT_KEY, image_key
from rpt_torchrl.vision.checkpoint import load_encoder
from rpt_torchrl.vision.transform import LatentVisionTransform

logger = logging.getLogger(__name__)

_IDENTITY_FIELDS = ("kind", "sha256", "arch", "pool", "image_size", "mean", "std", "embed_dim", "cameras")
"""What makes two encodings the same (the spec string and file name may differ)."""


def _same_encoding(meta: dict[str, Any], identity: dict[str, Any], source: str, keep_images: bool) -> bool:
    same = same_identity(meta.get("encoder") or {}, identity, fields=_IDENTITY_FIELDS)
    return same and meta.get("source") == source and meta.get("images_kept") == keep_images


def encode_dataset(
    src: str | os.PathLike,
    dst: str | os.PathLike,
    encoder_spec: str,
    *,
    batch_size: int = 256,
    pool: str | None = None,
    keep_images: bool = False,
    progress: bool = True,
    device: str | torch.device = "auto",
) -> dict[str, Any]:
    """Writes ``dst``: the dataset ``src`` with latents of every camera image, returns its meta.

    Args:
        src: a dataset directory with camera images.
        dst: the directory to create.
        encoder_spec: ``"ENCODER.pt"`` (``pretrain-vision`` output) or ``"mvp:CHECKPOINT.pth"``.

    Keyword Args:
        batch_size: steps per encoder call (each step gives one image per camera).
        pool: the latent (:data:`~rpt_torchrl.vision.vit.POOLS`); ``None``: the encoder file's
            own (``"mean"`` for ``mvp:``).
        keep_images: keep the camera images next to the latents.
        progress: show a tqdm bar.
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:K`` (:func:`~rpt_torchrl.device.resolve_device`):
            where the encoder runs, on ``batch_size`` steps at a time (their uint8 frames cross to
            it, the latents come back). Recorded as ``meta["device"]``, not compared when the
            same encoding is asked again. Defaults to ``"auto"`` (CUDA when there is one).

    Raises:
        DatasetError: ``src`` is not a dataset with images (or is already encoded), or ``dst``
            exists and is not this very encoding (same encoder file, pool, normalization,
            source and ``keep_images``): then nothing is written. The same encoding again
            is a no-op that returns the existing meta.
        CheckpointError: the encoder cannot be loaded.

    Examples:
        >>> meta = encode_dataset("runs/data/pick", "runs/enc/pick", "runs/vision/encoder.pt")  # doctest: +SKIP
        >>> meta["encoder"]["cameras"], meta["latent_dim"]  # doctest: +SKIP
        (['hand', 'left', 'right'], 192)
    """
    from tqdm.auto import tqdm

    device = resolve_device(device)
    if isinstance(batch_size, bool) or not isinstance(batch_size, int) or batch_size < 1:
        raise ValueError(f"batch_size must be a positive int (steps per encoder call); got {batch_size!r}.")
    src, dst = pathlib.Path(src), pathlib.Path(dst)
    meta_src = read_meta(src)
    if "encoder" in meta_src:
        raise DatasetError(f"{src} is already an encoded dataset (by {meta_src['encoder'].get('name')}); "
                           "encode the dataset with images it came from.")
    cameras = list(meta_src.get("cameras") or [])
    if not cameras:
        raise DatasetError(f"{src} has no camera images (collected without pixels); there is nothing to encode.")
    encoder, identity = load_encoder(encoder_spec, pool=pool)
    identity = identity | {"cameras": cameras}
    source = str(src.resolve())

    if dst.exists():
        if not (dst / META_FILE).exists():
            raise DatasetError(
                f"{dst} exists and is not a finished dataset (no {META_FILE}): remove it or pick another --out."
            )
        old = read_meta(dst)
        if _same_encoding(old, identity, source, keep_images):
            logger.info("%s already holds this encoding of %s; nothing to do.", dst, src)
            return old
        raise DatasetError(
            f"{dst} already holds a dataset encoded differently (encoder {old.get('encoder', {}).get('name')!r}, "
            f"sha256 {str(old.get('encoder', {}).get('sha256'))[:12]}, source {old.get('source')!r}, images kept "
            f"{old.get('images_kept')}); refusing to overwrite it: remove it or pick another --out."
        )

    data = TensorDict.load_memmap(src / meta_src["data_dir"])
    n = data.shape[0]
    keys = [image_key(c) for c in cameras]
    transform = LatentVisionTransform(encoder, keys, LATENT_KEY, mean=identity["mean"], std=identity["std"],
                                      del_keys=not keep_images).to(device)

    def encode(rows: TensorDict) -> TensorDict:
        if device.type == "cpu":
            return transform(rows)
        return transform(to_device(rows, device)).to("cpu")  # the memmap on disk is on the CPU

    with atomic_directory(dst) as tmp:
        template = encode(data[:1].to_tensordict())[0]
        out = template.expand(n).memmap_like(tmp / "data-0")
        bar = tqdm(total=n, disable=not progress, desc="encode", unit="step")
        for start in range(0, n, batch_size):
            rows = data[start : start + batch_size].to_tensordict()
            out[start : start + rows.shape[0]] = encode(rows)
            bar.update(rows.shape[0])
        bar.close()
        out.memmap_(tmp / "data-0")
        out = TensorDict.load_memmap(tmp / "data-0")
        latents = out.get(LATENT_KEY)
        dim = latents.shape[-1]
        meta = copy.deepcopy(meta_src)
        meta["statistics"]["latent"] = statistics(latents.reshape(-1, dim))
        meta.update(
            encoder=identity,
            latent_dim=dim,
            latent_key=list(LATENT_KEY),
            source=source,
            images_kept=keep_images,
            data_dir="data-0",
            data_version=0,
            device=str(device),
        )
        if not keep_images:
            meta["image_keys_removed"] = [list(k) for k in keys]
        write_json_atomic(tmp / META_FILE, meta)
        if dst.exists():  # created meanwhile by a concurrent run: atomic_directory would replace it
            raise DatasetError(f"{dst} appeared while encoding; refusing to overwrite it.")
    logger.info("encoded %d steps of %s into %s (%d cameras x %d)", n, src, dst, len(cameras), dim)
    return meta


__all__ = ["encode_dataset"]
