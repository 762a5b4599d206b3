"""ACT-style temporal ensembling of overlapping action chunks (TorchRL has no such wrapper)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from rpt_torchrl.keys import ACTION_KEY, CHUNK_KEY
from rpt_torchrl.keys import read_keys

HISTORY_KEY: NestedKey = ("ensemble", "chunks")
"""The recent chunks of each env ``[*B, H, H, action_dim]`` (age 0 = predicted at this step)."""
HISTORY_VALID_KEY: NestedKey = ("ensemble", "valid")
"""Which of them belong to the current episode, bool ``[*B, H]``."""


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
    :func:`ensemble_weights`. Episodes restart wherever ``is_init`` is set (an
    :class:`~torchrl.envs.InitTracker` writes it; a missing one is an error, as in
    :class:`~torchrl.modules.MultiStepActorWrapper`, the other execution mode: ``k`` actions
    of each chunk, open loop).

    Like ``MultiStepActorWrapper``'s cached chunk and counter, the recent chunks are per-env
    state kept in the tensordict, at ``history_key`` ``[*B, H, H, action_dim]`` and
    ``history_valid_key`` ``[*B, H]``: they travel with the env step (``env.rollout`` and
    collectors carry them to the next step), so the wrapper holds nothing itself and one
    instance serves any number of envs and batch sizes. Both are in ``in_keys`` but may be
    absent at a step where every env starts an episode (the first one); select inputs with
    ``td.select(*policy.in_keys, strict=False)`` there.

    Args:
        actor: writes ``chunk_key`` ``[*B, H, action_dim]``.

    Keyword Args:
        decay: the ensembling weight exponent (ACT's ``m``). Defaults to ``0.01``.
        chunk_key: the actor's chunk. Defaults to ``("vla_action", "chunk")``.
        action_key: where the executed action is written. Defaults to ``"action"``.
        init_key: bool ``[*B, 1]``, ``True`` at an episode's first step. Defaults to ``"is_init"``.
        history_key: the recent chunks. Defaults to ``("ensemble", "chunks")``.
        history_valid_key: which recent chunks count. Defaults to ``("ensemble", "valid")``.

    Raises:
        KeyError: at the call, if ``init_key`` is missing, or the history is missing where an
            env continues its episode (the state was not carried from the previous step).

    Examples:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> chunks = iter([torch.zeros(2, 3, 1), torch.ones(2, 3, 1)])  # an actor whose chunks we choose
        >>> actor = TensorDictModule(lambda x: next(chunks), in_keys=["observation"],
        ...                          out_keys=[("vla_action", "chunk")])
        >>> policy = TemporalEnsembleWrapper(actor, decay=0.0)
        >>> td = TensorDict({"observation": torch.zeros(2, 1), "is_init": torch.ones(2, 1, dtype=torch.bool)}, [2])
        >>> td = policy(td)
        >>> td["action"].tolist(), td["ensemble", "chunks"].shape
        ([[0.0], [0.0]], torch.Size([2, 3, 3, 1]))
        >>> td["is_init"] = torch.tensor([[False], [True]])  # the second env starts a new episode
        >>> policy(td)["action"].tolist()  # the first averages the old chunk's 2nd action and the new 1st
        [[0.5], [1.0]]
    """

    def __init__(self, actor: TensorDictModuleBase, *, decay: float = 0.01, chunk_key: NestedKey = CHUNK_KEY,
                 action_key: NestedKey = ACTION_KEY, init_key: NestedKey = "is_init",
                 history_key: NestedKey = HISTORY_KEY, history_valid_key: NestedKey = HISTORY_VALID_KEY) -> None:
        super().__init__()
        self.actor = actor
        self.decay = float(decay)
        self.chunk_key, self.action_key, self.init_key = chunk_key, action_key, init_key
        self.history_key, self.history_valid_key = history_key, history_valid_key
        self.in_keys = [*actor.in_keys, init_key, history_key, history_valid_key]
        self.out_keys = [*actor.out_keys, action_key, history_key, history_valid_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        (is_init,) = read_keys(tensordict, [self.init_key], owner="TemporalEnsembleWrapper",
                               fix="append torchrl.envs.InitTracker() to the env (make_env does): it marks episode "
                                   "starts")
        previous = [tensordict.get(self.history_key, None), tensordict.get(self.history_valid_key, None)]
        tensordict = self.actor(tensordict)
        (chunk,) = read_keys(tensordict, [self.chunk_key], owner="TemporalEnsembleWrapper",
                             fix="the actor must write its chunk [*B, H, action_dim] there (pass chunk_key=...)")
        lead = chunk.shape[:-2]
        chunk = chunk.reshape(-1, *chunk.shape[-2:])  # [N, H, A]
        n, horizon, action_dim = chunk.shape
        is_init = is_init.reshape(n).to(chunk.device)
        if any(p is None for p in previous):
            if not bool(is_init.all()):
                missing = self.history_key if previous[0] is None else self.history_valid_key
                raise KeyError(f"TemporalEnsembleWrapper reads {missing!r}, which the input lacks where an episode "
                               "goes on: carry the policy's output keys to the next step (env.rollout and collectors "
                               "do; after step_and_maybe_reset on a ParallelEnv, copy them into the next root).")
            # Every episode starts now: an empty history, as a fresh wrapper had.
            chunks = chunk.new_zeros(n, horizon, horizon, action_dim)
            valid = torch.zeros(n, horizon, dtype=torch.bool, device=chunk.device)
        else:
            chunks = previous[0].reshape(n, *previous[0].shape[len(lead):])
            valid = previous[1].reshape(n, *previous[1].shape[len(lead):])
            if chunks.shape[1:] != (horizon, horizon, action_dim):
                raise ValueError(f"the history at {self.history_key!r} holds chunks {tuple(chunks.shape[2:])}, the "
                                 f"actor wrote {(horizon, action_dim)}: one history per actor (drop the key when "
                                 "switching actors).")
        # Age every stored chunk by one step; a new episode drops them all.
        chunks = torch.cat([chunk.detach()[:, None], chunks[:, :-1]], 1)
        valid = torch.cat([torch.ones(n, 1, dtype=torch.bool, device=chunk.device), valid[:, :-1]], 1)
        valid[is_init, 1:] = False
        ages = torch.arange(horizon, device=chunk.device)
        current = chunks[:, ages, ages]  # the age-j chunk's entry for now: [N, H, A]
        weights = ensemble_weights(valid, self.decay)
        action = (weights[..., None] * current).sum(1)
        tensordict.set(self.action_key, action.reshape(*lead, -1).to(chunk.dtype))
        tensordict.set(self.history_key, chunks.reshape(*lead, horizon, horizon, action_dim))
        tensordict.set(self.history_valid_key, valid.reshape(*lead, horizon))
        return tensordict
