"""The masked sensorimotor Transformer: a pure ``nn.Module`` and its TensorDict wrapper."""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from rpt_torchrl.keys import ACTION_KEY, LATENT_KEY, STATE_KEY, read_keys  # noqa: F401  -- re-exported
from rpt_torchrl.models.config import RPTConfig
from rpt_torchrl.models.masking import MASK_SAMPLERS
from rpt_torchrl.models.tokenizer import SensorimotorTokenizer
from rpt_torchrl.models.transformer import Trunk

MASK_KEY: NestedKey = ("rpt", "mask")
PREDICTION_KEY: NestedKey = ("rpt", "prediction")
TARGET_KEY: NestedKey = ("rpt", "target")


class SensorimotorTransformer(nn.Module):
    """Tokenizer → Transformer trunk → one linear head per modality (pure ``nn.Module``).

    Args:
        config: the model configuration.

    Examples:
        >>> cfg = RPTConfig(latent_dim=32, hidden_dim=16, num_heads=2, num_blocks=1, context_length=4)
        >>> net = SensorimotorTransformer(cfg)
        >>> mask = torch.zeros(2, 4, 5, dtype=torch.bool)
        >>> preds, targets = net(torch.randn(2, 4, 3, 32), torch.randn(2, 4, 8), torch.randn(2, 4, 8), mask)
        >>> [p.shape[-1] for p in preds]  # hand, left, right, state, action
        [32, 32, 32, 8, 8]
    """

    def __init__(self, config: RPTConfig) -> None:
        super().__init__()
        self.config = config
        self.tokenizer = SensorimotorTokenizer(config)
        self.trunk = Trunk(config.hidden_dim, num_blocks=config.num_blocks, num_heads=config.num_heads,
                           mlp_ratio=config.mlp_ratio, dropout=config.dropout)
        dims = [config.latent_dim] * len(config.cameras) + [config.state_dim, config.action_dim]
        self.heads = nn.ModuleDict({name: nn.Linear(config.hidden_dim, d) for name, d in zip(config.modalities, dims)})
        self.apply(self._init_weights)

    def _init_weights(self, module: nn.Module) -> None:
        if isinstance(module, nn.Linear):
            nn.init.trunc_normal_(module.weight, std=self.config.init_std)
            nn.init.zeros_(module.bias)
        elif isinstance(module, nn.LayerNorm):
            nn.init.ones_(module.weight)
            nn.init.zeros_(module.bias)

    def set_statistics(self, statistics: Mapping[str, Mapping[str, torch.Tensor]]) -> None:
        """Sets the input standardization from ``{"latent"|"state"|"action": {"mean", "std"}}``."""
        norms = {"latent": self.tokenizer.latent_norm, "state": self.tokenizer.state_norm,
                 "action": self.tokenizer.action_norm}
        for name, stats in statistics.items():
            if name not in norms:
                raise ValueError(f"statistics for {name!r}: expected keys among {sorted(norms)}.")
            norms[name].set_statistics(mean=stats["mean"], std=stats["std"])

    def hidden(self, latent: torch.Tensor, state: torch.Tensor, action: torch.Tensor,
               mask: torch.Tensor | None, valid: torch.Tensor | None = None) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Trunk outputs ``[B, T, M, D]`` and the standardized inputs (one per modality).

        ``valid`` (bool ``[B, T]``) marks the steps that exist: padding before an episode's
        first step is left out of attention, so whatever it holds cannot matter.
        """
        inputs = self.tokenizer.normalize(latent, state, action)
        tokens = self.tokenizer.embed(inputs, mask)  # [B, T*M, D]
        batch, steps = state.shape[:2]
        attn_mask = None
        if valid is not None:
            keys = valid[:, :, None].expand(batch, steps, self.config.num_modalities).reshape(batch, 1, 1, -1)
            attn_mask = keys  # [B, 1, 1, T*M]: every query sees the valid keys only
        out = self.trunk(tokens, attn_mask)
        return out.view(batch, steps, self.config.num_modalities, -1), inputs

    def forward(self, latent: torch.Tensor, state: torch.Tensor, action: torch.Tensor,
                mask: torch.Tensor | None) -> tuple[list[torch.Tensor], list[torch.Tensor]]:
        """Per-modality predictions and targets, both in standardized units, ``[B, T, dim_m]`` each."""
        out, targets = self.hidden(latent, state, action, mask)
        preds = [head(out[:, :, m]) for m, head in enumerate(self.heads.values())]
        return preds, targets


def _as_tuple(key: NestedKey) -> tuple:
    return key if isinstance(key, tuple) else (key,)


class MaskedSensorimotorModel(TensorDictModuleBase):
    """RPT's masked model as a ``TensorDictModule`` over windows ``[B, T, …]``.

    Reads latents ``[B, T, C, L]``, states and actions ``[B, T, 8]``, and the mask at
    ``mask_key`` (bool ``[B, T, M]``, ``True`` = masked) where the input holds one; where it
    does not, it samples one with the configured strategy (like a recurrent module's hidden
    state, the mask is an optional input: it is in ``in_keys``, and ``td.select(*in_keys,
    strict=False)`` keeps it when present). Writes the mask, and per modality
    (``config.modalities``: the cameras, ``"state"``, ``"action"``) the prediction under
    ``prediction_key`` and the standardized target under ``target_key``. The loss
    (:class:`~rpt_torchrl.objectives.MaskedPredictionLoss`) compares them at masked positions only.

    Args:
        net: a :class:`SensorimotorTransformer`, or an :class:`RPTConfig` to build one.

    Keyword Args:
        latent_key: latents ``[B, T, C, L]``. Defaults to ``("observation", "latent")``.
        state_key: states ``[B, T, 8]``. Defaults to ``("observation", "state")``.
        action_key: actions ``[B, T, 8]``. Defaults to ``"action"``.
        mask_key: the mask read when present, and written. Defaults to ``("rpt", "mask")``.
        prediction_key: root of the predictions, one entry per modality. Defaults to ``("rpt", "prediction")``.
        target_key: root of the targets, one entry per modality. Defaults to ``("rpt", "target")``.
        generator: random generator for the masks. Defaults to ``None`` (torch's global one).

    Examples:
        >>> from tensordict import TensorDict
        >>> cfg = RPTConfig(latent_dim=32, hidden_dim=16, num_heads=2, num_blocks=1, context_length=4)
        >>> model = MaskedSensorimotorModel(cfg)
        >>> td = TensorDict({"observation": {"latent": torch.randn(2, 4, 3, 32), "state": torch.randn(2, 4, 8)},
        ...                  "action": torch.randn(2, 4, 8)}, [2, 4])
        >>> td = model(td)
        >>> td["rpt", "mask"].shape, td["rpt", "prediction", "action"].shape
        (torch.Size([2, 4, 5]), torch.Size([2, 4, 8]))
        >>> model.in_keys
        [('observation', 'latent'), ('observation', 'state'), 'action', ('rpt', 'mask')]
    """

    def __init__(
        self,
        net: SensorimotorTransformer | RPTConfig,
        *,
        latent_key: NestedKey = LATENT_KEY,
        state_key: NestedKey = STATE_KEY,
        action_key: NestedKey = ACTION_KEY,
        mask_key: NestedKey = MASK_KEY,
        prediction_key: NestedKey = PREDICTION_KEY,
        target_key: NestedKey = TARGET_KEY,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        self.net = SensorimotorTransformer(net) if isinstance(net, RPTConfig) else net
        self.config: RPTConfig = (net if isinstance(net, RPTConfig) else net.config)
        self.generator = generator
        self.set_keys(latent=latent_key, state=state_key, action=action_key, mask=mask_key,
                      prediction=prediction_key, target=target_key)

    def set_keys(self, *, latent: NestedKey | None = None, state: NestedKey | None = None,
                 action: NestedKey | None = None, mask: NestedKey | None = None,
                 prediction: NestedKey | None = None, target: NestedKey | None = None) -> None:
        """Changes the keys read and written (``None`` keeps a key as it is).

        :meth:`MaskedPredictionLoss.set_keys <rpt_torchrl.objectives.MaskedPredictionLoss>` calls it,
        so configuring the loss configures what its model reads.
        """
        for name, value in (("latent_key", latent), ("state_key", state), ("action_key", action),
                            ("mask_key", mask), ("prediction_key", prediction), ("target_key", target)):
            if value is not None:
                setattr(self, name, value)

    @property
    def in_keys(self) -> list[NestedKey]:
        return [self.latent_key, self.state_key, self.action_key, self.mask_key]

    @property
    def prediction_keys(self) -> list[tuple]:
        """One key per modality under ``prediction_key``."""
        return [(*_as_tuple(self.prediction_key), m) for m in self.config.modalities]

    @property
    def target_keys(self) -> list[tuple]:
        """One key per modality under ``target_key``."""
        return [(*_as_tuple(self.target_key), m) for m in self.config.modalities]

    @property
    def out_keys(self) -> list[NestedKey]:
        return [self.mask_key, *self.prediction_keys, *self.target_keys]

    def sample_mask(self, batch: int, steps: int, device: torch.device | str = "cpu", *,
                    generator: torch.Generator | None = None) -> torch.Tensor:
        """A mask ``[B, T, M]`` from the configured strategy and ratio range.

        ``generator`` defaults to the one given at construction (else torch's global one).
        """
        sampler = MASK_SAMPLERS[self.config.masking]
        return sampler(batch, steps, self.config.num_modalities, self.config.mask_ratio_range,
                       generator=generator or self.generator, device=device)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        latent, state, action = read_keys(
            tensordict, [self.latent_key, self.state_key, self.action_key], owner=type(self).__name__,
            fix="sample windows [B, T] of an encoded dataset (window_sampler or tiled_windows)")
        if state.dim() != 3:
            raise ValueError(
                f"expected windows [B, T, {self.config.state_dim}] at {self.state_key}, got {tuple(state.shape)}: "
                "sample with the dataset's window_sampler (output_layout='batch_time')."
            )
        mask = tensordict.get(self.mask_key, None)  # optional: sampled when absent
        if mask is None:
            mask = self.sample_mask(state.shape[0], state.shape[1], state.device)
        preds, targets = self.net(latent, state, action, mask)
        tensordict.set(self.mask_key, mask)
        for key, value in zip(self.prediction_keys, preds):
            tensordict.set(key, value)
        for key, value in zip(self.target_keys, targets):
            tensordict.set(key, value)
        return tensordict
