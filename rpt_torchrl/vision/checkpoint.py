"""Loading encoders from local files: MVP / MAE / timm checkpoints and our own encoder files.

Two file kinds, one entry point, :func:`load_encoder`:

* ``"mvp:PATH"``: an MVP (or MAE, or timm) ViT checkpoint, a dict with a ``"model"`` entry or
  a bare state dict with timm names. The architecture is read off the tensor shapes
  (:func:`infer_arch`); the file name (``mae_pretrain_egosoup_vit_base.pth``,
  ``vits-mae-hoi.pth``, ``vitb-mae-egosoup.pth``...) is a hint that must agree with them.
* ``"PATH"``: an encoder file written by ``rpt-torchrl pretrain-vision`` (:func:`save_encoder`):
  ``{"format": "rpt_torchrl.vit", "arch", "model", "pool", "image_size", "mean", "std", "source"}``.

Loading is strict: a checkpoint that does not fill every parameter, or holds a parameter the
encoder lacks, raises :class:`CheckpointError` naming each key. Nothing is ever downloaded.
"""

from __future__ import annotations

import hashlib
import logging
import os
import pathlib
import re
from collections.abc import Mapping
from typing import Any

import torch

from rpt_torchrl.atomic import save_torch_atomic
from rpt_torchrl.errors import CheckpointError
from rpt_torchrl.vision.vit import ARCHS, HEADS_BY_DIM, ViTArch, ViTEncoder

logger = logging.getLogger(__name__)

FILE_FORMAT = "rpt_torchrl.vit"
FILE_VERSION = 1
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
_PREFIXES = ("module.", "encoder.", "backbone.", "model.")
_NAME_HINTS = (  # file-name patterns -> arch, e.g. "..._vit_base.pth", "vitb-mae-egosoup.pth"
    (re.compile(r"vit[_-]?(tiny|t)(?![a-z])"), "vit_tiny"),
    (re.compile(r"vit[_-]?(small|s)(?![a-z])"), "vit_small"),
    (re.compile(r"vit[_-]?(base|b)(?![a-z])"), "vit_base"),
    (re.compile(r"vit[_-]?(large|l)(?![a-z])"), "vit_large"),
)


def sha256_file(path: str | os.PathLike) -> str:
    """Hex SHA-256 of a file's bytes (the identity of an encoder file)."""
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def arch_from_filename(path: str | os.PathLike) -> str | None:
    """The architecture a checkpoint's file name announces, or ``None``.

    Examples:
        >>> arch_from_filename("mae_pretrain_egosoup_vit_base.pth"), arch_from_filename("vits-mae-hoi.pth")
        ('vit_base', 'vit_small')
        >>> arch_from_filename("vitl-mae-egosoup.pth"), arch_from_filename("encoder.pt")
        ('vit_large', None)
    """
    name = pathlib.Path(path).name.lower()
    for pattern, arch in _NAME_HINTS:
        if pattern.search(name):
            return arch
    return None


def _strip_prefixes(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    state = dict(state_dict)
    changed = True
    while changed and state:
        changed = False
        for prefix in _PREFIXES:
            if all(k.startswith(prefix) for k in state):
                logger.info("stripping the prefix %r shared by every checkpoint key", prefix)
                state = {k[len(prefix) :]: v for k, v in state.items()}
                changed = True
    return state


def clean_state_dict(state_dict: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """Strips a wrapper prefix every key shares (``module.``, ``encoder.``...) and drops MAE's decoder.

    ``decoder_*`` and ``mask_token`` entries (an MAE pre-training checkpoint) are dropped and
    logged; every other key is kept, so that strict loading can name what does not fit.

    Examples:
        >>> sd = {"module.cls_token": torch.zeros(1), "module.mask_token": torch.zeros(1),
        ...       "module.decoder_pred.weight": torch.zeros(1)}
        >>> sorted(clean_state_dict(sd))
        ['cls_token']
    """
    state = _strip_prefixes(state_dict)
    dropped = [k for k in state if k.startswith("decoder_") or k == "mask_token"]
    if dropped:
        logger.info("dropping %d MAE decoder keys (%s...)", len(dropped), dropped[0])
    return {k: v for k, v in state.items() if k not in dropped}


def _shape(state: Mapping[str, torch.Tensor], key: str) -> tuple[int, ...]:
    if key not in state:
        raise CheckpointError(
            f"cannot infer the architecture: the checkpoint has no {key!r} "
            f"(keys start with {sorted(state)[:5]}); pass arch= explicitly or check it is a timm/MAE ViT."
        )
    return tuple(state[key].shape)


def infer_arch(state_dict: Mapping[str, torch.Tensor], *, name_hint: str | None = None) -> ViTArch:
    """Reads a ViT's architecture off the shapes of a (cleaned) timm/MAE state dict.

    Width from ``cls_token``, patch size from ``patch_embed.proj.weight``, depth from the
    block count, image size from the ``pos_embed`` length (CLS included) and the patch size,
    MLP ratio from ``blocks.0.mlp.fc1``. Shapes cannot tell the number of heads: it comes
    from the table of named architectures (384 -> 12 as MVP's ViT-S, 768 -> 12,
    1024 -> 16, 192 -> 3), or from ``name_hint`` (e.g. from the file name), which must
    agree with the shapes.

    Args:
        state_dict: parameter name -> tensor (only shapes are read: ``torch.empty`` is fine).

    Keyword Args:
        name_hint: an :data:`ARCHS` name the checkpoint is said to be.

    Raises:
        CheckpointError: on missing shape-bearing keys, inconsistent shapes, a width with no
            known head count, or a hint that disagrees with the shapes.

    Examples:
        >>> from rpt_torchrl.vision.vit import ViTEncoder
        >>> sd = ViTEncoder(embed_dim=64, depth=2, num_heads=4, image_size=32, patch_size=8).state_dict()
        >>> infer_arch(sd)
        Traceback (most recent call last):
        ...
        rpt_torchrl.errors.CheckpointError: embed_dim=64 is not a named architecture's width ...
        >>> with torch.device("meta"):  # shapes only, no memory
        ...     shapes = ViTEncoder.from_name("vit_base", image_size=256).state_dict()
        >>> arch = infer_arch(shapes)
        >>> arch.embed_dim, arch.depth, arch.num_heads, arch.image_size
        (768, 12, 12, 256)
    """
    state = dict(state_dict)
    embed_dim = _shape(state, "cls_token")[-1]
    proj = _shape(state, "patch_embed.proj.weight")
    if len(proj) != 4 or proj[0] != embed_dim or proj[2] != proj[3]:
        raise CheckpointError(f"patch_embed.proj.weight has shape {list(proj)}; expected [{embed_dim}, 3, p, p].")
    patch = proj[-1]
    pos = _shape(state, "pos_embed")
    num_patches = pos[-2] - 1
    grid = round(num_patches**0.5)
    if grid * grid != num_patches or pos[-1] != embed_dim:
        raise CheckpointError(
            f"pos_embed has shape {list(pos)}: expected [1, 1 + g*g, {embed_dim}] with the CLS position included."
        )
    indices = {int(m.group(1)) for k in state if (m := re.match(r"blocks\.(\d+)\.", k))}
    if not indices or indices != set(range(len(indices))):
        raise CheckpointError(f"the checkpoint's blocks are {sorted(indices)}; expected blocks.0 ... blocks.<depth-1>.")
    hidden = _shape(state, "blocks.0.mlp.fc1.weight")[0]
    heads = HEADS_BY_DIM.get(embed_dim)
    if name_hint is not None:
        if name_hint not in ARCHS:
            raise CheckpointError(f"arch hint {name_hint!r} is unknown; allowed: {sorted(ARCHS)}.")
        hinted = ARCHS[name_hint]
        if (hinted.embed_dim, hinted.depth) != (embed_dim, len(indices)):
            raise CheckpointError(
                f"the name says {name_hint} (dim {hinted.embed_dim}, depth {hinted.depth}) but the weights have "
                f"dim {embed_dim}, depth {len(indices)}: the file is misnamed; pass arch= to override."
            )
        heads = hinted.num_heads
    if heads is None:
        raise CheckpointError(
            f"embed_dim={embed_dim} is not a named architecture's width ({sorted(HEADS_BY_DIM)}), so the "
            "number of heads is unknown: pass arch=ViTArch(...) (or a dict of its fields) explicitly."
        )
    return ViTArch(
        embed_dim=embed_dim,
        depth=len(indices),
        num_heads=heads,
        image_size=grid * patch,
        patch_size=patch,
        mlp_ratio=hidden / embed_dim,
    )


def load_state_dict_strict(encoder: ViTEncoder, state_dict: Mapping[str, torch.Tensor], *, source: str) -> None:
    """``encoder.load_state_dict(strict=True)``, with every missing, unexpected and mis-shaped key named."""
    own = encoder.state_dict()
    missing = sorted(k for k in own if k not in state_dict)
    unexpected = sorted(k for k in state_dict if k not in own)
    mismatched = [
        f"{k}: checkpoint {list(state_dict[k].shape)} vs encoder {list(own[k].shape)}"
        for k in own
        if k in state_dict and tuple(state_dict[k].shape) != tuple(own[k].shape)
    ]
    if missing or unexpected or mismatched:
        parts = []
        if missing:
            parts.append(f"missing keys {missing}")
        if unexpected:
            parts.append(f"unexpected keys {unexpected}")
        if mismatched:
            parts.append(f"shape mismatches {mismatched}")
        raise CheckpointError(
            f"{source} does not fit the encoder ({encoder.extra_repr()}): {'; '.join(parts)}. "
            "Check the architecture (arch=...) or that the file is a timm/MAE-named ViT encoder."
        )
    encoder.load_state_dict(state_dict, strict=True)


def _read(path: str | os.PathLike) -> Any:
    path = pathlib.Path(path)
    if not path.is_file():
        raise CheckpointError(f"encoder checkpoint {path} does not exist: pass a local file (nothing is downloaded).")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 -- unpickling errors of any kind mean the same to the user
        raise CheckpointError(
            f"{path} cannot be read with torch.load(weights_only=True) ({err}); it must hold only tensors "
            "and plain containers."
        ) from err


def _resolve_arch(arch: str | ViTArch | Mapping | None, state: Mapping[str, torch.Tensor], hint: str | None) -> ViTArch:
    if arch is None:
        return infer_arch(state, name_hint=hint)
    if isinstance(arch, ViTArch):
        return arch
    if isinstance(arch, Mapping):
        return ViTArch(**arch)
    inferred = infer_arch(state, name_hint=arch)  # checks the name agrees with the shapes
    return inferred


def load_mvp_encoder(
    path: str | os.PathLike, *, arch: str | ViTArch | Mapping | None = None, pool: str = "mean"
) -> ViTEncoder:
    """Loads an MVP / MAE / timm ViT checkpoint from a local file into a :class:`ViTEncoder`.

    Args:
        path: a ``.pth`` holding ``{"model": state_dict, ...}`` or a bare state dict.

    Keyword Args:
        arch: ``None`` infers it from the shapes (the file name is a hint that must agree);
            an :data:`~rpt_torchrl.vision.vit.ARCHS` name, a :class:`ViTArch` or its dict.
        pool: ``"mean"`` of the patch tokens (RPT) or the ``"cls"`` token (MVP).

    Raises:
        CheckpointError: the file is unreadable, the architecture cannot be inferred, or
            the weights do not fill the encoder exactly (every missing/unexpected key named).

    Examples:
        >>> encoder = load_mvp_encoder("mae_pretrain_egosoup_vit_base.pth", pool="cls")  # doctest: +SKIP
        >>> encoder.embed_dim  # doctest: +SKIP
        768
    """
    payload = _read(path)
    if isinstance(payload, Mapping) and "model" in payload and isinstance(payload["model"], Mapping):
        payload = payload["model"]
    if not isinstance(payload, Mapping) or not all(isinstance(v, torch.Tensor) for v in payload.values()):
        raise CheckpointError(f"{path} holds neither a state dict nor a dict with a 'model' state dict.")
    state = clean_state_dict(payload)
    hint = arch_from_filename(path)
    resolved = _resolve_arch(arch, state, hint if arch is None else None)
    encoder = ViTEncoder.from_arch(resolved, pool=pool)
    load_state_dict_strict(encoder, state, source=str(path))
    logger.info("loaded %s as %s", path, encoder.extra_repr())
    return encoder.eval()


def save_encoder(
    path: str | os.PathLike,
    encoder: ViTEncoder,
    *,
    mean: tuple[float, ...] = IMAGENET_MEAN,
    std: tuple[float, ...] = IMAGENET_STD,
    source: Mapping[str, Any] | None = None,
) -> pathlib.Path:
    """Writes our encoder file atomically (a temporary file in the same folder, then a rename).

    Keyword Args:
        mean: per-channel mean the inputs were normalized with.
        std: per-channel std.
        source: how the weights came about (datasets, steps, loss...), JSON-like.

    Examples:
        >>> import tempfile, pathlib
        >>> enc = ViTEncoder(embed_dim=64, depth=1, num_heads=4, image_size=32, patch_size=8)
        >>> path = save_encoder(pathlib.Path(tempfile.mkdtemp()) / "enc.pt", enc, source={"what": "doctest"})
        >>> loaded, identity = load_encoder(str(path))
        >>> identity["arch"]["embed_dim"], identity["pool"], identity["source"]["what"]
        (64, 'mean', 'doctest')
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": FILE_FORMAT,
        "version": FILE_VERSION,
        "arch": encoder.arch.to_dict(),
        "model": {k: v.detach().cpu().contiguous() for k, v in encoder.state_dict().items()},
        "pool": encoder.pool,
        "image_size": encoder.image_size,
        "mean": [float(m) for m in mean],
        "std": [float(s) for s in std],
        "source": dict(source or {}),
    }
    return save_torch_atomic(payload, path)


def load_encoder_file(path: str | os.PathLike, *, pool: str | None = None) -> tuple[ViTEncoder, dict[str, Any]]:
    """Loads an encoder file written by :func:`save_encoder`; returns it and the file's fields."""
    payload = _read(path)
    if not isinstance(payload, Mapping) or payload.get("format") != FILE_FORMAT:
        raise CheckpointError(
            f"{path} is not an rpt_torchrl encoder file (no format={FILE_FORMAT!r}); for an MVP/MAE "
            f"checkpoint pass 'mvp:{path}'."
        )
    if payload.get("version") != FILE_VERSION:
        raise CheckpointError(f"{path} has encoder file version {payload.get('version')!r}; this reads {FILE_VERSION}.")
    for field in ("arch", "model", "pool", "image_size", "mean", "std"):
        if field not in payload:
            raise CheckpointError(f"{path} lacks the field {field!r}; write it again with pretrain-vision.")
    encoder = ViTEncoder.from_arch(dict(payload["arch"]), pool=pool or payload["pool"])
    load_state_dict_strict(encoder, payload["model"], source=str(path))
    return encoder.eval(), payload


def load_encoder(spec: str, *, pool: str | None = None) -> tuple[ViTEncoder, dict[str, Any]]:
    """Loads ``"PATH"`` (our encoder file) or ``"mvp:PATH"`` (an MVP/MAE checkpoint) and its identity.

    The identity is what ``meta.json`` of an encoded dataset records: ``spec``, ``kind``,
    ``name`` (the file name), ``sha256`` of the file, ``arch``, ``pool``, ``image_size``,
    ``mean``/``std`` the inputs are normalized with, ``embed_dim``, and ``source`` (how the
    weights came about, for our files; the loss curve reduced to ``final_loss``, the mean of
    the last 20 steps).

    Args:
        spec: ``"PATH"`` or ``"mvp:PATH"``.

    Keyword Args:
        pool: overrides the file's pooling (MVP default: ``"mean"``, as RPT): ``"mean"``,
            ``"cls"`` or ``"keypoints"``.

    Returns:
        ``(encoder, identity)``, the encoder in eval mode.
    """
    if spec.startswith("mvp:"):
        path = pathlib.Path(spec[4:])
        encoder = load_mvp_encoder(path, pool=pool or "mean")
        mean, std, kind, source = IMAGENET_MEAN, IMAGENET_STD, "mvp", {}
    else:
        path = pathlib.Path(spec)
        encoder, payload = load_encoder_file(path, pool=pool)
        source = {k: v for k, v in payload["source"].items() if k != "losses"}  # the curve stays in the file
        losses = payload["source"].get("losses") or []
        if losses:
            source["final_loss"] = sum(losses[-20:]) / len(losses[-20:])
        mean, std, kind = payload["mean"], payload["std"], FILE_FORMAT
    identity = {
        "spec": spec,
        "kind": kind,
        "name": path.name,
        "sha256": sha256_file(path),
        "arch": encoder.arch.to_dict(),
        "pool": encoder.pool,
        "image_size": encoder.image_size,
        "mean": [float(m) for m in mean],
        "std": [float(s) for s in std],
        "embed_dim": encoder.embed_dim,
        "latent_dim": encoder.latent_dim,
        "source": source,
    }
    return encoder, identity
