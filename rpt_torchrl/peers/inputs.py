"""What the peer arms share with RPT: the current step of its context, standardized and flat.

ACT and the diffusion policy read one flat observation vector. :class:`PeerInputs` makes it
from the same entries RPT reads (the frozen camera latents and the state at the current step
of ``("context", …)``) with the dataset's statistics, and maps standardized action chunks back
to absolute joint targets. Its statistics are buffers, so they travel in the state dict.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from rpt_torchrl.keys import ACTION_DIM, ACTION_IS_PAD_KEY, CHUNK_KEY, CONTEXT_LATENT_KEY, CONTEXT_STATE_KEY, STATE_DIM
from rpt_torchrl.keys import read_keys
from rpt_torchrl.models.actor import CONTEXT_FIX
from rpt_torchrl.models.normalization import Standardizer

STATISTICS = ("latent", "state", "action")
"""The entries a peer's statistics must hold, each ``{"mean", "std"}``."""


def check_positive(**values: int) -> None:
    """Raises ``ValueError`` naming any value that is not an int >= 1."""
    for name, value in values.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be an int >= 1; got {value!r}.")


def unit_statistics(*, latent_dim: int, state_dim: int = STATE_DIM,
                    action_dim: int = ACTION_DIM) -> dict[str, dict[str, torch.Tensor]]:
    """Zero-mean, unit-std statistics (the identity standardization), for examples and tests.

    Examples:
        >>> stats = unit_statistics(latent_dim=4)
        >>> sorted(stats), stats["latent"]["std"].tolist()
        (['action', 'latent', 'state'], [1.0, 1.0, 1.0, 1.0])
    """
    dims = {"latent": latent_dim, "state": state_dim, "action": action_dim}
    return {name: {"mean": torch.zeros(dim), "std": torch.ones(dim)} for name, dim in dims.items()}


def hold_last_valid(chunk: torch.Tensor, is_pad: torch.Tensor) -> torch.Tensor:
    """``chunk`` ``[*B, H, A]`` with every padded step replaced by the last valid step before it.

    ``ActionChunkTransform`` already pads this way; enforcing it makes whatever a padded step
    holds irrelevant to a model that reads the whole chunk (ACT's CVAE encoder, the noised
    chunk of the diffusion policy). A chunk padded from its first step keeps step 0.

    Examples:
        >>> chunk = torch.arange(4.0).view(1, 4, 1)
        >>> hold_last_valid(chunk, torch.tensor([[False, True, False, True]])).flatten().tolist()
        [0.0, 0.0, 2.0, 2.0]
    """
    steps = torch.arange(chunk.shape[-2], device=chunk.device).expand(is_pad.shape)
    source = torch.where(is_pad, torch.zeros_like(steps), steps).cummax(-1).values
    return chunk.gather(-2, source[..., None].expand(chunk.shape))


class PeerInputs(nn.Module):
    """Current-step latents and state of an RPT context → one standardized observation vector.

    Reads the last step of a latent window ``[*B, T, n_cams, D]`` and a state window
    ``[*B, T, S]`` (``T >= 1``; the peers condition on the current step only) and returns
    ``[*B, n_cams * D + S]``: latents standardized per dimension with one statistic shared by
    the cameras (as RPT's tokenizer does), the state per dimension, cameras in token order.
    It also holds the action statistics: :meth:`normalize_actions` gives the training targets,
    :meth:`denormalize_actions` the absolute joint targets. The identity until
    :meth:`set_statistics`; the statistics are buffers saved in the state dict.

    Keyword Args:
        latent_dim: ``D``, one camera latent's size (the vision encoder's ``embed_dim``).
        n_cams: cameras per step.
        state_dim: ``S``. Defaults to ``8``.
        action_dim: size of one action. Defaults to ``8``.

    Examples:
        >>> inputs = PeerInputs(latent_dim=4, n_cams=3)
        >>> inputs.set_statistics(unit_statistics(latent_dim=4))
        >>> inputs(torch.randn(2, 5, 3, 4), torch.randn(2, 5, 8)).shape
        torch.Size([2, 20])
    """

    def __init__(self, *, latent_dim: int, n_cams: int, state_dim: int = STATE_DIM,
                 action_dim: int = ACTION_DIM) -> None:
        super().__init__()
        check_positive(latent_dim=latent_dim, n_cams=n_cams, state_dim=state_dim, action_dim=action_dim)
        self.latent_dim, self.n_cams, self.state_dim, self.action_dim = latent_dim, n_cams, state_dim, action_dim
        self.latent_norm = Standardizer(latent_dim)
        self.state_norm = Standardizer(state_dim)
        self.action_norm = Standardizer(action_dim)

    @property
    def obs_dim(self) -> int:
        """Size of the flat observation vector: ``n_cams * latent_dim + state_dim``."""
        return self.n_cams * self.latent_dim + self.state_dim

    @property
    def statistics_set(self) -> bool:
        """Whether all three statistics were set (or loaded from a state dict)."""
        return all(bool(n.is_set) for n in (self.latent_norm, self.state_norm, self.action_norm))

    def set_statistics(self, statistics: Mapping[str, Mapping[str, torch.Tensor]]) -> None:
        """Sets the standardization from ``{"latent"|"state"|"action": {"mean", "std"}}``.

        The dataset statistics of :func:`~rpt_torchrl.data.encoded.input_statistics`: latents
        over cameras too (``[D]``), states ``[S]``, actions ``[A]``. All three are required, so
        a peer never runs half-standardized.
        """
        missing = [name for name in STATISTICS if name not in statistics]
        unknown = sorted(set(statistics) - set(STATISTICS))
        if missing or unknown:
            raise ValueError(f"statistics need exactly {list(STATISTICS)}; missing {missing}, unknown {unknown}.")
        for name in STATISTICS:
            getattr(self, f"{name}_norm").set_statistics(mean=statistics[name]["mean"], std=statistics[name]["std"])

    def forward(self, latent: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """The flat standardized observation ``[*B, obs_dim]`` at the windows' last step."""
        if latent.dim() < 3 or tuple(latent.shape[-2:]) != (self.n_cams, self.latent_dim):
            raise ValueError(f"latent window of shape {tuple(latent.shape)}: expected [*B, T, {self.n_cams}, "
                             f"{self.latent_dim}] (T steps of {self.n_cams} camera latents).")
        if state.dim() < 2 or state.shape[-1] != self.state_dim:
            raise ValueError(f"state window of shape {tuple(state.shape)}: expected [*B, T, {self.state_dim}].")
        latent, state = latent[..., -1, :, :], state[..., -1, :]
        if latent.shape[:-2] != state.shape[:-1]:
            raise ValueError(f"latent window {tuple(latent.shape)} and state window {tuple(state.shape)} have "
                             "different batch dimensions.")
        latent = self.latent_norm(latent).flatten(-2)
        return torch.cat([latent, self.state_norm(state)], -1)

    def normalize_actions(self, chunk: torch.Tensor) -> torch.Tensor:
        """Absolute actions ``[…, action_dim]`` → standardized (the training targets)."""
        return self.action_norm(chunk)

    def denormalize_actions(self, chunk: torch.Tensor) -> torch.Tensor:
        """Standardized actions ``[…, action_dim]`` → absolute joint targets."""
        return self.action_norm.denormalize(chunk)

    def extra_repr(self) -> str:
        return (f"latent_dim={self.latent_dim}, n_cams={self.n_cams}, state_dim={self.state_dim}, "
                f"action_dim={self.action_dim}")


class PeerChunkActor(TensorDictModuleBase):
    """The TensorDict side of a peer's network: current latents and state in, the absolute chunk out.

    ``net`` is a peer network (:class:`~rpt_torchrl.peers.ACTChunkNet`,
    :class:`~rpt_torchrl.peers.DiffusionChunkNet`) mapping ``(latent [B, T, n_cams, D],
    state [B, T, 8])`` to ``[B, H, 8]`` absolute joint targets; it reads the last step only.
    :class:`~rpt_torchrl.peers.ACTChunkActor` and :class:`~rpt_torchrl.peers.DiffusionChunkActor`
    name the method.

    Args:
        net: the peer network.

    Keyword Args:
        latent_key: the context's latents. Defaults to ``("context", "latent")``.
        state_key: the context's states. Defaults to ``("context", "state")``.
        chunk_key: where the chunk is written. Defaults to ``("vla_action", "chunk")``.
    """

    method: str | None = None

    def __init__(self, net: nn.Module, *, latent_key: NestedKey = CONTEXT_LATENT_KEY,
                 state_key: NestedKey = CONTEXT_STATE_KEY, chunk_key: NestedKey = CHUNK_KEY) -> None:
        super().__init__()
        self.net = net
        self.in_keys = [latent_key, state_key]
        self.out_keys = [chunk_key]

    @property
    def chunk_size(self) -> int:
        return self.net.chunk_size

    @property
    def config(self):
        return self.net.config

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        latent, state = read_keys(tensordict, self.in_keys, owner=type(self).__name__, fix=CONTEXT_FIX)
        tensordict.set(self.out_keys[0], self.net(latent, state))
        return tensordict


class PeerChunkLoss(LossModule):
    """What the peers' losses share: the batch keys, the actor's statistics and the padding rule.

    Reads RPT's fine-tuning batches (:func:`~rpt_torchrl.train.windows.context_windows`): the
    context windows, the absolute target chunk ``[*B, H, A]`` and ``action_is_pad`` ``[*B, H]``.
    :meth:`standardized_batch` gives the flat observation, the standardized target with every
    padded step holding the last valid action (what ``ActionChunkTransform`` writes there anyway,
    enforced so that what a padded step holds cannot change a loss whose network sees the whole
    chunk) and the mask. Subclasses (:class:`~rpt_torchrl.peers.ACTChunkLoss`,
    :class:`~rpt_torchrl.peers.DiffusionChunkLoss`) run TorchRL's loss on it and never write
    into the input.

    Args:
        actor: the peer actor to train (its ``net.inputs`` holds the statistics, shared).
    """

    @dataclass
    class _AcceptedKeys:
        """The entries read from a batch.

        Attributes:
            latent: the latent window. Defaults to ``("context", "latent")``.
            state: the state window. Defaults to ``("context", "state")``.
            chunk: the absolute target chunk. Defaults to ``("vla_action", "chunk")``.
            pad: the padding mask (``None``, or absent from a batch: nothing is padded).
                Defaults to ``"action_is_pad"``.
        """

        latent: NestedKey = CONTEXT_LATENT_KEY
        state: NestedKey = CONTEXT_STATE_KEY
        chunk: NestedKey = CHUNK_KEY
        pad: NestedKey | None = ACTION_IS_PAD_KEY

    default_keys = _AcceptedKeys

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator

    def __init__(self, actor: PeerChunkActor) -> None:
        super().__init__()
        self.inputs = actor.net.inputs  # shared: the statistics are the actor's
        # The actor's modules are not the loss's submodules (TorchRL keeps a loss's networks outside its
        # registry): kept here so that train()/eval() on the loss reach their dropout too.
        self.__dict__["_actor"] = actor
        self.chunk_size = actor.chunk_size

    def train(self, mode: bool = True) -> PeerChunkLoss:
        super().train(mode)
        self._actor.train(mode)
        return self

    @property
    def in_keys(self) -> list[NestedKey]:
        keys = self.tensor_keys
        return [k for k in (keys.latent, keys.state, keys.chunk, keys.pad) if k is not None]

    def standardized_batch(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(observation [*B, obs_dim], target [*B, H, A] standardized, is_pad [*B, H])`` of a batch.

        Raises:
            KeyError: a key the loss reads is missing (named, with the fix).
        """
        keys = self.tensor_keys
        latent, state, chunk = read_keys(tensordict, [keys.latent, keys.state, keys.chunk],
                                         owner=type(self).__name__, fix=CONTEXT_FIX)
        observation = self.inputs(latent, state)
        target = self.inputs.normalize_actions(chunk)
        is_pad = tensordict.get(keys.pad, None) if keys.pad is not None else None
        if is_pad is None:
            is_pad = torch.zeros(target.shape[:-1], dtype=torch.bool, device=target.device)
        return observation, hold_last_valid(target, is_pad), is_pad
