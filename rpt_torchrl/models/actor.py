"""``ActionChunkActor``: RPT fine-tuned for control — the masked last action read out as a chunk."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn

from rpt_torchrl.keys import (
    CHUNK_KEY,
    CONTEXT_ACTION_KEY,
    CONTEXT_LATENT_KEY,
    CONTEXT_STATE_KEY,
    CONTEXT_VALID_KEY,
)
from rpt_torchrl.models.config import RPTConfig
from rpt_torchrl.models.freeze import Trainable, set_trainable
from rpt_torchrl.models.sensorimotor import SensorimotorTransformer


def past_mask_indices(config: RPTConfig, mask_past: Sequence[str]) -> list[int]:
    """Token indices of the modalities in ``mask_past`` (names from ``config.modalities``)."""
    unknown = [m for m in mask_past if m not in config.modalities]
    if unknown:
        raise ValueError(f"mask_past names {unknown}; the modalities are {list(config.modalities)}.")
    return [config.modalities.index(m) for m in mask_past]


def current_action_token(net: SensorimotorTransformer, latent: torch.Tensor, state: torch.Tensor,
                         action: torch.Tensor, valid: torch.Tensor | None = None, *,
                         mask_past: Sequence[str] = ()) -> torch.Tensor:
    """The trunk's output ``[B, D]`` at the current step's action, which is masked: what to do next.

    RPT's fine-tuning reads this token; it is also the sensorimotor feature other agents use
    (:class:`~rpt_torchrl.models.SensorimotorFeatures`). ``mask_past`` modalities are replaced
    by their mask token at every step before the current one.
    """
    batch, steps = state.shape[:2]
    mask = torch.zeros(batch, steps, net.config.num_modalities, dtype=torch.bool, device=state.device)
    for index in past_mask_indices(net.config, mask_past):
        mask[:, :-1, index] = True
    mask[:, -1, -1] = True  # the current action: to be predicted, never seen
    out, _ = net.hidden(latent, state, action, mask, valid)
    return out[:, -1, -1]


class ActionChunkActor(TensorDictModuleBase):
    """Predicts the next ``chunk_size`` actions from a context window, as in RPT's fine-tuning.

    The context holds ``T`` steps ``[*B, T, …]`` ending at the current step: camera latents,
    states, actions, and a validity mask (``False`` for padding before the episode's first
    step, which is kept out of attention). The current step's action is what the policy must
    choose, so it is replaced by the action mask token (whatever the input holds there is
    ignored); that token's output goes through a linear head to ``chunk_size × action_dim``
    standardized actions, de-normalized to absolute joint targets at ``chunk_key``
    ``[*B, chunk_size, action_dim]``.

    With a history of its own actions a cloned policy can fit the demonstrations by
    extrapolating them and leave the cameras unused (the "copycat" failure; measure it with
    :func:`~rpt_torchrl.train.importance.permutation_importance`). ``mask_past`` hides chosen
    modalities at the past steps behind their mask tokens, as pre-training's masking does,
    so the actor must read the current observation.

    Args:
        net: a (pre-trained) :class:`~rpt_torchrl.models.SensorimotorTransformer`, or an
            :class:`~rpt_torchrl.models.RPTConfig` for one trained from scratch (the paper's
            "MVP baseline": same frozen vision, same trunk, no sensorimotor pre-training).

    Keyword Args:
        chunk_size: actions per prediction (default ``config.chunk_size``, 16 in the paper).
        trainable: ``"all"``, ``"head"`` (linear probe) or ``k`` (last ``k`` blocks + head);
            see :func:`~rpt_torchrl.models.freeze.set_trainable`.
        mask_past: modalities (names of ``config.modalities``: the cameras, ``"state"``,
            ``"action"``) replaced by their mask token at every past step; ``()`` (RPT) shows
            the whole history.
        latent_key, state_key, action_key, valid_key: the context entries.
        chunk_key: where the chunk is written.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> cfg = RPTConfig(latent_dim=8, hidden_dim=16, num_heads=2, num_blocks=1, context_length=4)
        >>> actor = ActionChunkActor(cfg, chunk_size=5)
        >>> td = TensorDict({"context": {"latent": torch.randn(2, 4, 3, 8), "state": torch.randn(2, 4, 8),
        ...                              "action": torch.randn(2, 4, 8)}}, [2])
        >>> actor(td)["vla_action", "chunk"].shape
        torch.Size([2, 5, 8])
    """

    def __init__(
        self,
        net: SensorimotorTransformer | RPTConfig,
        *,
        chunk_size: int | None = None,
        trainable: Trainable = "all",
        mask_past: Sequence[str] = (),
        latent_key: NestedKey = CONTEXT_LATENT_KEY,
        state_key: NestedKey = CONTEXT_STATE_KEY,
        action_key: NestedKey = CONTEXT_ACTION_KEY,
        valid_key: NestedKey = CONTEXT_VALID_KEY,
        chunk_key: NestedKey = CHUNK_KEY,
    ) -> None:
        super().__init__()
        self.net = SensorimotorTransformer(net) if isinstance(net, RPTConfig) else net
        self.config = self.net.config
        self.chunk_size = int(chunk_size or self.config.chunk_size)
        if self.chunk_size < 1:
            raise ValueError(f"chunk_size must be >= 1; got {chunk_size}.")
        if isinstance(mask_past, str):  # one modality named alone, not its characters
            mask_past = (mask_past,)
        past_mask_indices(self.config, mask_past)  # validates the names
        self.mask_past = tuple(mask_past)
        self.head = nn.Linear(self.config.hidden_dim, self.chunk_size * self.config.action_dim)
        nn.init.trunc_normal_(self.head.weight, std=self.config.init_std)
        nn.init.zeros_(self.head.bias)
        self.trainable = trainable
        self.trainable_names = set_trainable(self.net, trainable, heads=self.head)
        self.valid_key = valid_key
        self.in_keys = [latent_key, state_key, action_key]
        self.out_keys = [chunk_key]

    def train(self, mode: bool = True) -> ActionChunkActor:
        # Frozen parts stay in eval mode (no dropout in a frozen feature extractor).
        super().train(mode)
        if mode and self.trainable != "all":
            self.net.tokenizer.eval()
        return self

    def predict(self, latent: torch.Tensor, state: torch.Tensor, action: torch.Tensor,
                valid: torch.Tensor | None = None) -> torch.Tensor:
        """Standardized chunk ``[B, chunk, action_dim]`` from a context ``[B, T, …]``."""
        token = current_action_token(self.net, latent, state, action, valid, mask_past=self.mask_past)
        return self.head(token).view(state.shape[0], self.chunk_size, self.config.action_dim)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        latent, state, action = (tensordict.get(k) for k in self.in_keys)
        valid = tensordict.get(self.valid_key, None)
        lead = state.shape[:-2]  # any batch dims before [T, dim]
        flat = lambda x, n: x.reshape(-1, *x.shape[len(lead):]) if x is not None else None  # noqa: E731
        chunk = self.predict(flat(latent, 3), flat(state, 2), flat(action, 2), flat(valid, 1))
        chunk = self.net.tokenizer.action_norm.denormalize(chunk)
        tensordict.set(self.out_keys[0], chunk.reshape(*lead, self.chunk_size, self.config.action_dim))
        return tensordict


class StandardizedSquaredError(nn.Module):
    """Elementwise ``((prediction - target) / std)²``: a ``BCLoss`` ``loss_function`` that weighs
    every action dimension by its spread, so the gripper (centimetres) counts like the joints (radians).

    Args:
        std: per-dimension standard deviation of the actions (the actor's statistics).
    """

    def __init__(self, std: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("std", std.detach().clone())

    def forward(self, prediction: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return ((prediction - target) / self.std).pow(2)
