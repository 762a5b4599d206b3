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
    read_keys,
)
from rpt_torchrl.models.config import RPTConfig
from rpt_torchrl.models.freeze import Trainable, set_trainable
from rpt_torchrl.models.sensorimotor import MaskedSensorimotorModel, SensorimotorTransformer

CONTEXT_FIX = ("build the context with rpt_torchrl.policy.SensorimotorContext (in the env) or "
               "rpt_torchrl.train.windows.context_windows (from a dataset)")
"""What to do about a missing context entry: the two places that build contexts."""


def context_keys(latent_key: NestedKey, state_key: NestedKey, action_key: NestedKey,
                 valid_key: NestedKey | None) -> list[NestedKey]:
    """The ``in_keys`` of a module reading a context window: ``valid_key`` only where it is not ``None``."""
    return [latent_key, state_key, action_key] + ([valid_key] if valid_key is not None else [])


def read_context(tensordict: TensorDictBase, in_keys: Sequence[NestedKey], *, owner: str,
                 valid_key: NestedKey | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor | None,
                                                       torch.Size]:
    """``latent, state, action, valid`` of a context window flattened to one batch dim ``[B, T, …]``,
    and the batch dims ``lead`` before ``T`` (``valid`` is ``None`` when ``valid_key`` is)."""
    fix = CONTEXT_FIX
    if valid_key is not None:
        fix += ", or pass valid_key=None if the context has no padding"
    values = read_keys(tensordict, in_keys, owner=owner, fix=fix)
    latent, state, action = values[:3]
    valid = values[3] if valid_key is not None else None
    lead = state.shape[:-2]  # any batch dims before [T, dim]
    flat = lambda x: x.reshape(-1, *x.shape[len(lead):]) if x is not None else None  # noqa: E731
    return flat(latent), flat(state), flat(action), flat(valid), lead


def as_network(net: SensorimotorTransformer | MaskedSensorimotorModel, owner: str) -> SensorimotorTransformer:
    """The :class:`SensorimotorTransformer` of ``net`` (a ``MaskedSensorimotorModel`` gives its ``.net``)."""
    if isinstance(net, MaskedSensorimotorModel):
        net = net.net
    if not isinstance(net, SensorimotorTransformer):
        raise TypeError(f"{owner} takes a SensorimotorTransformer, a MaskedSensorimotorModel or an RPTConfig; "
                        f"got {type(net).__name__}: pass load_pretrained(run).net or an RPTConfig.")
    return net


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
        net: a (pre-trained) :class:`~rpt_torchrl.models.SensorimotorTransformer` (or the
            :class:`~rpt_torchrl.models.MaskedSensorimotorModel` holding it: its ``.net`` is
            used), or an :class:`~rpt_torchrl.models.RPTConfig` for one trained from scratch
            (the paper's "MVP baseline": same frozen vision, same trunk, no sensorimotor pre-training).

    Keyword Args:
        chunk_size: actions per prediction. Defaults to ``config.chunk_size`` (16 in the paper).
        trainable: ``"all"``, ``"head"`` (linear probe) or ``k`` (last ``k`` blocks + head);
            see :func:`~rpt_torchrl.models.freeze.set_trainable`. Defaults to ``"all"``.
        mask_past: modalities (names of ``config.modalities``: the cameras, ``"state"``,
            ``"action"``) replaced by their mask token at every past step. Defaults to ``()``
            (RPT: the whole history is shown).
        latent_key: latents ``[*B, T, C, L]``. Defaults to ``("context", "latent")``.
        state_key: states ``[*B, T, 8]``. Defaults to ``("context", "state")``.
        action_key: actions ``[*B, T, 8]``. Defaults to ``("context", "action")``.
        valid_key: bool ``[*B, T]``, ``False`` at padding, which is kept out of attention; it
            is an input like the others (in ``in_keys``, required). ``None`` declares that the
            contexts hold no padding: nothing is read and every step is attended to.
            Defaults to ``("context", "valid")``.
        chunk_key: where the chunk is written. Defaults to ``("vla_action", "chunk")``.

    Raises:
        KeyError: at the call, naming an input the tensordict lacks.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> cfg = RPTConfig(latent_dim=8, hidden_dim=16, num_heads=2, num_blocks=1, context_length=4)
        >>> actor = ActionChunkActor(cfg, chunk_size=5)
        >>> td = TensorDict({"context": {"latent": torch.randn(2, 4, 3, 8), "state": torch.randn(2, 4, 8),
        ...                              "action": torch.randn(2, 4, 8),
        ...                              "valid": torch.tensor([[False, True, True, True]] * 2)}}, [2])
        >>> actor(td)["vla_action", "chunk"].shape
        torch.Size([2, 5, 8])
        >>> actor.in_keys[-1]
        ('context', 'valid')
        >>> ActionChunkActor(cfg, valid_key=None).in_keys  # contexts without padding
        [('context', 'latent'), ('context', 'state'), ('context', 'action')]
    """

    def __init__(
        self,
        net: SensorimotorTransformer | MaskedSensorimotorModel | RPTConfig,
        *,
        chunk_size: int | None = None,
        trainable: Trainable = "all",
        mask_past: Sequence[str] = (),
        latent_key: NestedKey = CONTEXT_LATENT_KEY,
        state_key: NestedKey = CONTEXT_STATE_KEY,
        action_key: NestedKey = CONTEXT_ACTION_KEY,
        valid_key: NestedKey | None = CONTEXT_VALID_KEY,
        chunk_key: NestedKey = CHUNK_KEY,
    ) -> None:
        super().__init__()
        self.net = SensorimotorTransformer(net) if isinstance(net, RPTConfig) else as_network(net, "ActionChunkActor")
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
        self.in_keys = context_keys(latent_key, state_key, action_key, valid_key)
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
        *context, lead = read_context(tensordict, self.in_keys, owner="ActionChunkActor", valid_key=self.valid_key)
        chunk = self.predict(*context)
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
