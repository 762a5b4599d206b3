"""``RPTConfig``: every hyper-parameter of the sensorimotor Transformer, validated."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import Any

from rpt_torchrl.keys import ACTION_DIM, CAMERAS, STATE_DIM

MASKING_STRATEGIES = ("token", "timestep", "modality", "causal")


@dataclasses.dataclass
class RPTConfig:
    """The masked sensorimotor Transformer of RPT; the defaults are the paper's.

    Tokens per timestep are ``[*cameras, state, action]`` (``M = len(cameras) + 2``), so a
    context of ``T`` steps is a sequence of ``T * M`` tokens.

    Attributes:
        latent_dim: size of one camera latent (the vision encoder's ``embed_dim``). ``None``
            until known; :func:`~rpt_torchrl.train.pretrain` sets it from the encoded dataset.
        hidden_dim: token width (paper: 192).
        num_blocks: Transformer blocks (paper: 4).
        num_heads: attention heads (paper: 4).
        mlp_ratio: MLP hidden width / ``hidden_dim`` (paper: 2).
        context_length: timesteps ``T`` per window (paper: 16); also the number of
            positional embeddings.
        state_dim: proprioception size (7 joints + gripper).
        action_dim: action size (7 joint targets + gripper command).
        cameras: camera names, in token order.
        masking: ``"token"`` (each token independently), ``"timestep"`` (whole steps),
            ``"modality"`` (whole modalities) or ``"causal"`` (a suffix of the sequence).
        mask_ratio_range: the per-sample mask ratio is drawn uniformly from this range.
        modality_weights: loss weight per modality, in token order (``None``: uniform).
            Normalized to sum to one.
        chunk_size: actions predicted by the fine-tuned actor (paper: 16).
        standardize_latents: standardize camera latents with the dataset's per-dimension
            mean/std before the linear encoders (state and action are always standardized).
            The paper does not say; standardizing keeps the three losses on one scale.
        dropout: dropout in attention and MLP (the paper does not say; 0).
        init_std: std of the truncated-normal initialisation of weights, positional
            embeddings and mask tokens (as in ViT/MAE).
    """

    latent_dim: int | None = None
    hidden_dim: int = 192
    num_blocks: int = 4
    num_heads: int = 4
    mlp_ratio: float = 2.0
    context_length: int = 16
    state_dim: int = STATE_DIM
    action_dim: int = ACTION_DIM
    cameras: tuple[str, ...] = CAMERAS
    masking: str = "token"
    mask_ratio_range: tuple[float, float] = (0.7, 0.9)
    modality_weights: tuple[float, ...] | None = None
    chunk_size: int = 16
    standardize_latents: bool = True
    dropout: float = 0.0
    init_std: float = 0.02

    def __post_init__(self) -> None:
        self.cameras = tuple(self.cameras)
        self.mask_ratio_range = tuple(float(r) for r in self.mask_ratio_range)
        if self.modality_weights is not None:
            self.modality_weights = tuple(float(w) for w in self.modality_weights)
        if self.latent_dim is not None and self.latent_dim < 1:
            raise ValueError(f"latent_dim must be >= 1 (the encoder's embed_dim); got {self.latent_dim}.")
        for name in ("hidden_dim", "num_blocks", "num_heads", "context_length", "state_dim", "action_dim", "chunk_size"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1; got {getattr(self, name)}.")
        if self.hidden_dim % self.num_heads:
            raise ValueError(
                f"hidden_dim={self.hidden_dim} is not divisible by num_heads={self.num_heads}: "
                "choose num_heads dividing hidden_dim."
            )
        if self.mlp_ratio <= 0:
            raise ValueError(f"mlp_ratio must be > 0; got {self.mlp_ratio}.")
        if not self.cameras or len(set(self.cameras)) != len(self.cameras):
            raise ValueError(f"cameras must be distinct names, at least one; got {self.cameras}.")
        if self.masking not in MASKING_STRATEGIES:
            raise ValueError(f"masking={self.masking!r} is unknown; choose one of {MASKING_STRATEGIES}.")
        if len(self.mask_ratio_range) != 2 or not 0.0 < self.mask_ratio_range[0] <= self.mask_ratio_range[1] < 1.0:
            raise ValueError(
                f"mask_ratio_range={self.mask_ratio_range} must be (low, high) with 0 < low <= high < 1."
            )
        if self.modality_weights is not None:
            if len(self.modality_weights) != self.num_modalities:
                raise ValueError(
                    f"modality_weights has {len(self.modality_weights)} entries but there are "
                    f"{self.num_modalities} modalities {self.modalities}: give one weight each."
                )
            if any(w < 0 for w in self.modality_weights) or sum(self.modality_weights) <= 0:
                raise ValueError(f"modality_weights must be >= 0 with a positive sum; got {self.modality_weights}.")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1); got {self.dropout}.")

    @property
    def modalities(self) -> tuple[str, ...]:
        """Modality names in token order: the cameras, then ``"state"`` and ``"action"``."""
        return (*self.cameras, "state", "action")

    @property
    def num_modalities(self) -> int:
        return len(self.cameras) + 2

    @property
    def weights(self) -> tuple[float, ...]:
        """Per-modality loss weights, normalized to sum to one."""
        raw = self.modality_weights or (1.0,) * self.num_modalities
        total = sum(raw)
        return tuple(w / total for w in raw)

    def replace(self, **changes: Any) -> RPTConfig:
        """A validated copy with some fields changed."""
        return dataclasses.replace(self, **changes)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (for checkpoints and reports)."""
        out = dataclasses.asdict(self)
        out["cameras"] = list(self.cameras)
        out["mask_ratio_range"] = list(self.mask_ratio_range)
        if self.modality_weights is not None:
            out["modality_weights"] = list(self.modality_weights)
        return out

    @classmethod
    def from_dict(cls, fields: dict[str, Any]) -> RPTConfig:
        """The inverse of :meth:`to_dict`; unknown fields are an error that names them."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(fields) - known)
        if unknown:
            raise ValueError(f"unknown RPTConfig fields {unknown}; known fields are {sorted(known)}.")
        return cls(**fields)


def parse_overrides(pairs: Sequence[str], config: type = None) -> dict[str, Any]:
    """Turns ``--config`` pairs into typed changes of a config dataclass (:class:`RPTConfig` by default).

    Args:
        pairs: ``NAME=VALUE`` strings; ``cameras`` and the tuple fields take comma-separated
            values, booleans ``true``/``false``, ``modality_weights`` and optional ints also ``none``.
        config: the dataclass whose fields the pairs set (e.g. a peer's
            :class:`~rpt_torchrl.peers.ACTConfig`). Defaults to ``None`` (:class:`RPTConfig`).

    Returns:
        ``{field: value}`` to pass to the config.

    Raises:
        ValueError: naming the pair, the field and the type it takes.

    Examples:
        >>> parse_overrides(["hidden_dim=64", "cameras=hand,left", "mask_ratio_range=0.4,0.9"])
        {'hidden_dim': 64, 'cameras': ('hand', 'left'), 'mask_ratio_range': (0.4, 0.9)}
        >>> parse_overrides(["hidden_dim=abc"])
        Traceback (most recent call last):
        ...
        ValueError: --config hidden_dim=abc: hidden_dim takes an int, e.g. hidden_dim=192.
    """
    config = config or RPTConfig
    fields = {f.name: f for f in dataclasses.fields(config)}
    defaults = config()
    out: dict[str, Any] = {}
    for pair in pairs:
        name, sep, text = pair.partition("=")
        name = name.strip().replace("-", "_")
        if not sep or name not in fields:
            raise ValueError(f"--config {pair!r}: expected NAME=VALUE with NAME one of {sorted(fields)}.")
        out[name] = _parse_field(name, text.strip(), getattr(defaults, name), pair=pair,
                                 annotation=str(fields[name].type))
    return out


def _parse_field(name: str, text: str, default: Any, *, pair: str, annotation: str = "") -> Any:
    """One ``--config`` value as the type of the field ``name``; a bad one names the field and its type."""
    if name == "cameras":
        return tuple(t for t in text.split(",") if t)
    if isinstance(default, bool):
        kind, example, parse = "true or false", "true", _parse_bool
    elif name == "mask_ratio_range":
        kind, example, parse = "two comma-separated floats", "0.7,0.9", _parse_floats
    elif name == "modality_weights":
        kind, example, parse = "comma-separated floats or none", "1,1,1,1,1", _parse_optional_floats
    elif isinstance(default, float):
        kind, example, parse = "a float", default, float
    elif isinstance(default, int) or name == "latent_dim":
        kind, example, parse = "an int", default if default is not None else 384, int
    elif default is None and annotation.startswith("int"):
        kind, example, parse = "an int or none", 512, _parse_optional_int
    else:
        return text
    try:
        return parse(text)
    except ValueError:
        raise ValueError(f"--config {pair}: {name} takes {kind}, e.g. {name}={example}.") from None


def _parse_optional_int(text: str) -> int | None:
    return None if text.lower() == "none" else int(text)


def _parse_bool(text: str) -> bool:
    if text.lower() not in ("true", "false", "1", "0"):
        raise ValueError(text)
    return text.lower() in ("true", "1")


def _parse_floats(text: str) -> tuple[float, ...]:
    return tuple(float(t) for t in text.split(","))


def _parse_optional_floats(text: str) -> tuple[float, ...] | None:
    return None if text.lower() == "none" else _parse_floats(text)
