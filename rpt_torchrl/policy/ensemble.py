"""ACT-style temporal ensembling of overlapping action chunks (TorchRL has no such wrapper)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from rpt_torchrl.keys import ACTION_KEY, CHUNK_KEY


def ensemble_weights(valid: torch.Tensor, decay: float) -> torch.Tensor:
    """Weights over chunk ages ``[*, H]`` (age 0 = predicted now): ``∝ exp(decay · age)``, valid only.

    As in ACT (Zhao et al., 2023), older predictions weigh more for ``decay > 0`` (smoother
    motion); ``decay = 0`` averages uniformly. Weights of each row sum to one.

    Examples:
        >>> ensemble_weights(torch.tensor([True, False, True]), 0.0)
        tensor([0.5000, 0.0000, 0.5000])
        >>> ensemble_weights(torch.tensor([True, False, False]), 0.1)
        tensor([1., 0., 0.])
    """
    ages = torch.arange(valid.shape[-1], dtype=torch.float32, device=valid.device)
    logits = torch.where(valid, decay * ages, torch.full_like(ages, float("-inf")))
    return torch.softmax(logits, dim=-1)


class TemporalEnsembleWrapper(TensorDictModuleBase):
    """Queries a chunk actor at every step and executes the weighted mean of all chunks'
    predictions for the current step.

    With chunks of ``H`` actions, the action at step ``t`` averages the ``t``-th-step entries
    of the chunks predicted at ``t, t-1, …, t-H+1`` (those of the current episode), weighted by
    :func:`ensemble_weights`. Episodes restart wherever ``is_init`` is set, so it runs under
    batched envs, collectors and rollouts like :class:`~torchrl.modules.MultiStepActorWrapper`
    (the other execution mode: ``k`` actions of each chunk, open loop). It keeps the recent
    chunks of each batch element between calls: call :meth:`reset` before reusing it on
    another env.

    Args:
        actor: writes ``chunk_key`` ``[*B, H, action_dim]``.

    Keyword Args:
        decay: the ensembling weight exponent (ACT's ``m``; 0.01 by default).
        chunk_key, action_key, init_key: TensorDict keys.
    """

    def __init__(self, actor: TensorDictModuleBase, *, decay: float = 0.01, chunk_key: NestedKey = CHUNK_KEY,
                 action_key: NestedKey = ACTION_KEY, init_key: NestedKey = "is_init") -> None:
        super().__init__()
        self.actor = actor
        self.decay = float(decay)
        self.chunk_key, self.action_key, self.init_key = chunk_key, action_key, init_key
        self.in_keys = [*actor.in_keys, init_key]
        self.out_keys = [*actor.out_keys, action_key]
        self.reset()

    def reset(self) -> None:
        """Forgets every chunk in progress."""
        self._chunks: torch.Tensor | None = None  # [N, ages H, H, A]
        self._valid: torch.Tensor | None = None  # [N, ages H]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        tensordict = self.actor(tensordict)
        chunk = tensordict.get(self.chunk_key)
        lead = chunk.shape[:-2]
        chunk = chunk.reshape(-1, *chunk.shape[-2:])  # [N, H, A]
        n, horizon, _ = chunk.shape
        is_init = tensordict.get(self.init_key, None)
        is_init = torch.ones(n, dtype=torch.bool) if is_init is None else is_init.reshape(n)
        if self._chunks is None or self._chunks.shape[0] != n or self._chunks.shape[1] != horizon:
            self._chunks = chunk.new_zeros(n, horizon, horizon, chunk.shape[-1])
            self._valid = torch.zeros(n, horizon, dtype=torch.bool, device=chunk.device)
        # Age every stored chunk by one step; a new episode drops them all.
        self._chunks = torch.cat([chunk.detach()[:, None], self._chunks[:, :-1]], 1)
        valid = torch.cat([torch.ones(n, 1, dtype=torch.bool, device=chunk.device), self._valid[:, :-1]], 1)
        valid[is_init.to(chunk.device), 1:] = False
        self._valid = valid
        ages = torch.arange(horizon, device=chunk.device)
        current = self._chunks[:, ages, ages]  # the age-j chunk's entry for now: [N, H, A]
        weights = ensemble_weights(valid, self.decay)
        action = (weights[..., None] * current).sum(1)
        tensordict.set(self.action_key, action.reshape(*lead, -1).to(chunk.dtype))
        return tensordict
