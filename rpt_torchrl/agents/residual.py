"""A residual policy on a frozen behaviour-cloned chunk actor: what RL fine-tuning trains.

The behaviour-cloned :class:`~rpt_torchrl.models.ActionChunkActor` keeps running exactly as it is
evaluated (queried every step, its chunks temporally ensembled), but inside the env, as a
transform (:class:`BasePolicyTransform`), beside the frozen vision (``LatentVisionTransform``).
It writes the action it would take, ``("base", "action")``, and the trunk's feature of the
current step, ``("base", "features")``. The agent acts with a small bounded correction on top,
in standardized action units (:class:`ResidualAction` adds it back in joint space), and is
rewarded for success alone (:class:`SuccessReward`).

Why a residual: the RL agent starts *exactly* at the behaviour-cloned policy (its mean is zero at
initialisation) and can never move further than the bound from it, so the first updates, made
with an untrained critic, cannot destroy it; and the frozen ViT and trunk run once per env step,
so an update costs two small MLPs, which is what makes PPO affordable on two CPU cores. This is
the recipe of residual RL on chunked BC policies (Ankile et al., 2024, "From Imitation to
Refinement"), where fine-tuning the chunk actor itself with PPO was unstable.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import (
    AddStateIndependentNormalScale,
    TensorDictModule,
    TensorDictModuleBase,
)
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Binary, Bounded, Composite, Unbounded
from torchrl.envs.transforms import Transform
from torchrl.envs.transforms.utils import _get_reset
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

from rpt_torchrl.keys import ACTION_KEY, SUCCESS_KEY
from rpt_torchrl.models.actor import ActionChunkActor, current_action_token, read_context
from rpt_torchrl.policy.ensemble import TemporalEnsembleWrapper

BASE_ACTION_KEY: NestedKey = ("base", "action")
"""The frozen behaviour-cloned policy's action for this step ``[*B, action_dim]`` (joint targets)."""
BASE_FEATURES_KEY: NestedKey = ("base", "features")
"""Its trunk's output at the masked current action ``[*B, hidden_dim]`` (the agent's observation)."""
BASE_CHUNKS_KEY: NestedKey = ("base", "chunks")
"""Its recent chunks ``[*B, H, H, action_dim]``, the ensemble's state (it travels with the env step)."""
BASE_VALID_KEY: NestedKey = ("base", "valid")
"""Which of them belong to the current episode, bool ``[*B, H]``."""
HELD_KEY: NestedKey = ("residual", "held")
"""The correction executed at the previous step ``[*B, action_dim]`` (held, with ``hold > 1``)."""
AGE_KEY: NestedKey = ("residual", "age")
"""Steps since the episode began ``[*B]``, int64: the agent's action decides where ``age % hold == 0``."""
EXECUTED_KEY: NestedKey = ("residual", "executed")
"""The correction this step executes, written by the inverse pass for the step's own bookkeeping."""


class ChunkAndFeatures(TensorDictModuleBase):
    """An :class:`~rpt_torchrl.models.ActionChunkActor`'s chunk and the trunk feature it came from,
    from one pass of the trunk.

    Args:
        actor: the behaviour-cloned actor.

    Keyword Args:
        features_key: where the feature goes. Defaults to ``("base", "features")``.

    Examples:
        >>> from rpt_torchrl.models import RPTConfig
        >>> actor = ActionChunkActor(RPTConfig(latent_dim=8, hidden_dim=16, num_heads=2, num_blocks=1,
        ...                                    context_length=2), chunk_size=3)
        >>> td = TensorDict({"context": {"latent": torch.randn(2, 2, 3, 8), "state": torch.randn(2, 2, 8),
        ...                              "action": torch.zeros(2, 2, 8), "valid": torch.ones(2, 2, dtype=torch.bool)}},
        ...                 [2])
        >>> out = ChunkAndFeatures(actor)(td.clone())
        >>> out["vla_action", "chunk"].shape, out["base", "features"].shape
        (torch.Size([2, 3, 8]), torch.Size([2, 16]))
        >>> bool(torch.allclose(out["vla_action", "chunk"], actor(td)["vla_action", "chunk"]))
        True
    """

    def __init__(self, actor: ActionChunkActor, *, features_key: NestedKey = BASE_FEATURES_KEY) -> None:
        super().__init__()
        if not isinstance(actor, ActionChunkActor):
            raise TypeError(f"ChunkAndFeatures takes an ActionChunkActor (RPT or scratch); got {type(actor).__name__}: "
                            "RL fine-tuning builds on an `rpt-torchrl finetune --method rpt` run.")
        self.actor = actor
        self.in_keys = list(actor.in_keys)
        self.out_keys = [actor.out_keys[0], features_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        actor = self.actor
        latent, state, action, valid, lead = read_context(tensordict, self.in_keys, owner="ChunkAndFeatures",
                                                          valid_key=actor.valid_key)
        token = current_action_token(actor.net, latent, state, action, valid, mask_past=actor.mask_past)
        chunk = actor.head(token).view(state.shape[0], actor.chunk_size, actor.config.action_dim)
        chunk = actor.net.tokenizer.action_norm.denormalize(chunk)
        tensordict.set(self.out_keys[0], chunk.reshape(*lead, actor.chunk_size, actor.config.action_dim))
        tensordict.set(self.out_keys[1], token.reshape(*lead, -1))
        return tensordict


class BasePolicyTransform(Transform):
    """Runs a frozen chunk actor in the env, as it is evaluated, and writes what it would do.

    At every reset and step, after ``SensorimotorContext`` has built the window, the actor predicts a
    chunk and :class:`~rpt_torchrl.policy.TemporalEnsembleWrapper` ensembles it with the episode's
    earlier chunks (ACT's temporal ensembling, the executor of ``rpt-torchrl evaluate
    --temporal-ensemble``). The observation gains ``("base", "action")`` (the ensembled action),
    ``("base", "features")`` (the trunk's feature), and the ensemble's state ``("base", "chunks")``,
    ``("base", "valid")``, which travels with the step like every other observation, so the
    transform is stateless and works under collectors and ``ParallelEnv``. The actor runs without
    gradients, in eval mode.

    Args:
        actor: the behaviour-cloned :class:`~rpt_torchrl.models.ActionChunkActor`.

    Keyword Args:
        decay: the temporal ensemble's weight exponent (ACT's ``m``). Defaults to ``0.01``.
        init_key: the ``InitTracker`` flag of episode starts. Defaults to ``"is_init"``.

    """

    def __init__(self, actor: ActionChunkActor, *, decay: float = 0.01, init_key: NestedKey = "is_init") -> None:
        super().__init__(in_keys=[*actor.in_keys, init_key],
                         out_keys=[BASE_ACTION_KEY, BASE_FEATURES_KEY, BASE_CHUNKS_KEY, BASE_VALID_KEY])
        self.executor = TemporalEnsembleWrapper(ChunkAndFeatures(actor), decay=decay, action_key=BASE_ACTION_KEY,
                                                init_key=init_key, history_key=BASE_CHUNKS_KEY,
                                                history_valid_key=BASE_VALID_KEY)
        self.init_key = init_key
        actor.eval().requires_grad_(False)

    @property
    def actor(self) -> ActionChunkActor:
        return self.executor.actor.actor

    def _act(self, observation: TensorDictBase, history: TensorDictBase | None) -> TensorDictBase:
        inputs = observation.select(*self.in_keys).copy()
        if history is not None:
            inputs.update(history.select(BASE_CHUNKS_KEY, BASE_VALID_KEY))
        with torch.no_grad():
            return self.executor(inputs).select(*self.out_keys)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        out = self._act(tensordict_reset, None)  # every env's is_init is set where it resets
        reset = _get_reset(self.parent.reset_keys[0], tensordict) if tensordict is not None else None
        if reset is not None and not reset.all() and BASE_ACTION_KEY in tensordict.keys(True):
            # Envs that go on keep what they had: the ensemble advances once per step, not per reset call.
            kept = tensordict.select(*self.out_keys)
            out = torch.where(reset.reshape(*tensordict_reset.batch_size), out, kept) if out.batch_dims else out
        return tensordict_reset.update(out)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict.update(self._act(next_tensordict, tensordict))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        raise NotImplementedError("BasePolicyTransform runs the frozen actor step by step in an env (its ensemble "
                                  "needs the episode's earlier chunks): append it to an env, after SensorimotorContext.")

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        lead, config = observation_spec.shape, self.actor.config
        horizon, device = self.actor.chunk_size, observation_spec.device
        observation_spec[BASE_ACTION_KEY] = Unbounded(shape=(*lead, config.action_dim), device=device)
        observation_spec[BASE_FEATURES_KEY] = Unbounded(shape=(*lead, config.hidden_dim), device=device)
        observation_spec[BASE_CHUNKS_KEY] = Unbounded(shape=(*lead, horizon, horizon, config.action_dim), device=device)
        observation_spec[BASE_VALID_KEY] = Binary(n=horizon, shape=(*lead, horizon), dtype=torch.bool, device=device)
        return observation_spec


class ResidualAction(Transform):
    """The agent's action is a bounded correction of the base action, in standardized units.

    The env takes ``action`` in ``[-bound, bound]^action_dim`` and executes
    ``base_action + action * std`` (``std``: the demonstrations' action spread, the actor's own
    statistics), so a unit of the agent's action is one standard deviation of that joint in the
    demonstrations. The inverse pass writes the executed joint targets into a copy of the
    tensordict (TorchRL's ``inv`` copies), so the collected data keeps the agent's own action,
    whose log-probability PPO needs, while ``SensorimotorContext`` records what was executed.

    With ``hold > 1`` the correction is temporally correlated: the agent's action is taken at the
    episode's steps ``0, hold, 2·hold, …`` and executed until the next of them (its action at the
    other steps is ignored). Why: joint-target noise drawn afresh every step is largely averaged
    away by the controller, so it hardly changes outcomes unless it is large enough to break
    grasps, while a held offset moves the arm. The observation carries the held correction
    (``("residual", "held")``) and the episode's step (``("residual", "age")``), so the transform
    is stateless under ``ParallelEnv`` and the learner knows which steps decided.

    Args:
        std: the per-dimension action scale ``[action_dim]``.

    Keyword Args:
        bound: the largest correction per dimension, in standard deviations. Defaults to ``0.2``.
        hold: steps each correction is executed for. Defaults to ``1``: a new one every step.
        base_key: the base action. Defaults to ``("base", "action")``.
        action_key: the agent's action. Defaults to ``"action"``.

    Examples:
        >>> from tensordict import TensorDict
        >>> hold = ResidualAction(torch.ones(2), bound=1.0, hold=2)
        >>> td = TensorDict({"action": torch.tensor([0.5, -0.5]), ("base", "action"): torch.zeros(2),
        ...                  ("residual", "held"): torch.tensor([0.1, 0.1]), ("residual", "age"): torch.tensor(1)}, [])
        >>> hold.inv(td)["action"].tolist()  # step 1 of a hold of 2 executes the held correction
        [0.10000000149011612, 0.10000000149011612]
        >>> td["residual", "age"] = torch.tensor(2)
        >>> hold.inv(td)["action"].tolist()  # step 2 takes the agent's action
        [0.5, -0.5]
    """

    def __init__(self, std: torch.Tensor, *, bound: float = 0.2, hold: int = 1,
                 base_key: NestedKey = BASE_ACTION_KEY, action_key: NestedKey = ACTION_KEY) -> None:
        if not bound > 0:
            raise ValueError(f"bound must be > 0 (the largest correction, in action standard deviations); got {bound}.")
        if isinstance(hold, bool) or not isinstance(hold, int) or hold < 1:
            raise ValueError(f"hold must be a positive int (steps a correction is executed for); got {hold!r}.")
        state = [HELD_KEY, AGE_KEY] if hold > 1 else []
        super().__init__(in_keys=state, out_keys=state, in_keys_inv=[action_key, base_key, *state],
                         out_keys_inv=[action_key])
        self.bound, self.hold, self.base_key, self.action_key = float(bound), hold, base_key, action_key
        self.register_buffer("std", torch.as_tensor(std, dtype=torch.float32).detach().clone())

    def _inv_call(self, tensordict: TensorDictBase) -> TensorDictBase:
        residual = tensordict.get(self.action_key)
        base = tensordict.get(self.base_key, None)
        if base is None:
            raise KeyError(f"ResidualAction reads {self.base_key!r}, which the input lacks: append "
                           "BasePolicyTransform before ResidualAction, and step from the env's last output.")
        residual = residual.clamp(-self.bound, self.bound)
        if self.hold > 1:
            decides = (tensordict.get(AGE_KEY) % self.hold == 0).unsqueeze(-1)
            residual = torch.where(decides, residual, tensordict.get(HELD_KEY))
            tensordict.set(EXECUTED_KEY, residual)
        return tensordict.set(self.action_key, base + residual * self.std.to(base.device))

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        if self.hold == 1:
            return tensordict_reset
        lead = tensordict_reset.batch_size
        held = torch.zeros(*lead, self.std.numel(), device=self.std.device)
        age = torch.zeros(lead, dtype=torch.int64, device=self.std.device)
        reset = _get_reset(self.parent.reset_keys[0], tensordict) if tensordict is not None else None
        if reset is not None and not reset.all() and AGE_KEY in tensordict.keys(True):
            # Envs that go on keep their correction and their step count.
            keep = ~reset.reshape(lead)
            held = torch.where(keep.unsqueeze(-1), tensordict.get(HELD_KEY), held)
            age = torch.where(keep, tensordict.get(AGE_KEY), age)
        return tensordict_reset.set(HELD_KEY, held).set(AGE_KEY, age)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        if self.hold == 1:
            return next_tensordict
        next_tensordict.set(HELD_KEY, tensordict.get(EXECUTED_KEY))
        return next_tensordict.set(AGE_KEY, tensordict.get(AGE_KEY) + 1)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if self.hold > 1:
            lead, device = observation_spec.shape, observation_spec.device
            observation_spec[HELD_KEY] = Bounded(low=-self.bound, high=self.bound, shape=(*lead, self.std.numel()),
                                                 device=device)
            observation_spec[AGE_KEY] = Unbounded(shape=lead, dtype=torch.int64, device=device)
        return observation_spec

    def transform_action_spec(self, action_spec: Composite) -> Composite:
        spec = action_spec[self.action_key] if isinstance(action_spec, Composite) else action_spec
        residual = Bounded(low=-self.bound, high=self.bound, shape=spec.shape, dtype=spec.dtype, device=spec.device)
        if isinstance(action_spec, Composite):
            action_spec[self.action_key] = residual
            return action_spec
        return residual


class SuccessReward(Transform):
    """The reward is 1 at the step the task succeeds, 0 elsewhere; the dense staged reward moves to
    ``("next", "dense_reward")``.

    Why not the env's staged reward: an episode ends at success (``end_after_success``), and a
    failure that hovers over the grasp for the whole episode collects more of the staged reward
    (up to 0.99 a step for 100 steps) than a success halfway through it, so a return-maximising
    agent learns to fail slowly. Success alone is what evaluation measures.

    Keyword Args:
        success_key: the env's success flag. Defaults to ``"success"``.
        reward_key: the reward to replace. Defaults to ``"reward"``.
        dense_key: where the env's reward is kept. Defaults to ``"dense_reward"``.
    """

    def __init__(self, *, success_key: NestedKey = SUCCESS_KEY, reward_key: NestedKey = "reward",
                 dense_key: NestedKey = "dense_reward") -> None:
        super().__init__(in_keys=[success_key, reward_key], out_keys=[reward_key, dense_key])
        self.success_key, self.reward_key, self.dense_key = success_key, reward_key, dense_key

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        reward = next_tensordict.get(self.reward_key)
        next_tensordict.set(self.dense_key, reward.clone())
        success = next_tensordict.get(self.success_key).reshape(reward.shape)
        return next_tensordict.set(self.reward_key, success.to(reward.dtype))

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        return next_tensordict

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        # A second reward entry: it appears under "next" only, as the reward does.
        reward_spec[self.dense_key] = reward_spec[self.reward_key].clone()
        return reward_spec


class StandardizedInputs(nn.Module):
    """``cat([features, (base_action - mean) / std])``: what the agent's networks read.

    Args:
        action_mean, action_std: the base action's standardization (the actor's statistics).
    """

    def __init__(self, action_mean: torch.Tensor, action_std: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("action_mean", torch.as_tensor(action_mean, dtype=torch.float32).detach().clone())
        self.register_buffer("action_std", torch.as_tensor(action_std, dtype=torch.float32).detach().clone())

    def forward(self, features: torch.Tensor, base_action: torch.Tensor) -> torch.Tensor:
        return torch.cat([features, (base_action - self.action_mean) / self.action_std], -1)


class ResidualNetwork(nn.Module):
    """``(features, base action) → (loc, scale)`` of the correction: an MLP whose last layer starts at
    zero, so the policy's mean is the base action until it learns otherwise, and a state-independent
    scale (TensorDict's ``AddStateIndependentNormalScale``).

    Args:
        feature_dim: width of ``("base", "features")``.
        action_mean, action_std: the base action's standardization (the actor's statistics).

    Keyword Args:
        hidden: widths of the hidden layers. Defaults to ``(256, 256)``.
        init_scale: the initial standard deviation of the (pre-tanh) correction. Defaults to ``0.3``.
    """

    def __init__(self, feature_dim: int, action_mean: torch.Tensor, action_std: torch.Tensor, *,
                 hidden: Sequence[int] = (256, 256), init_scale: float = 0.3) -> None:
        super().__init__()
        if not init_scale > 0:
            raise ValueError(f"init_scale must be > 0 (a standard deviation); got {init_scale}.")
        action_dim = int(action_std.numel())
        self.inputs = StandardizedInputs(action_mean, action_std)
        self.mlp = MLP(in_features=feature_dim + action_dim, out_features=action_dim, num_cells=list(hidden),
                       activation_class=nn.Tanh)
        nn.init.zeros_(self.mlp[-1].weight)
        nn.init.zeros_(self.mlp[-1].bias)
        self.scale = AddStateIndependentNormalScale(action_dim, init_value=math.log(init_scale))

    def forward(self, features: torch.Tensor, base_action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        return self.scale(self.mlp(self.inputs(features, base_action)))


class ValueNetwork(nn.Module):
    """``(features, base action) → V``: an MLP on the same inputs as :class:`ResidualNetwork`.

    Args:
        feature_dim: width of ``("base", "features")``.
        action_mean, action_std: the base action's standardization.

    Keyword Args:
        hidden: widths of the hidden layers. Defaults to ``(256, 256)``.
    """

    def __init__(self, feature_dim: int, action_mean: torch.Tensor, action_std: torch.Tensor, *,
                 hidden: Sequence[int] = (256, 256)) -> None:
        super().__init__()
        self.inputs = StandardizedInputs(action_mean, action_std)
        self.mlp = MLP(in_features=feature_dim + int(action_std.numel()), out_features=1, num_cells=list(hidden),
                       activation_class=nn.Tanh)

    def forward(self, features: torch.Tensor, base_action: torch.Tensor) -> torch.Tensor:
        return self.mlp(self.inputs(features, base_action))


def residual_actor(feature_dim: int, action_mean: torch.Tensor, action_std: torch.Tensor, *, bound: float = 0.2,
                   hidden: Sequence[int] = (256, 256), init_scale: float = 0.3) -> ProbabilisticActor:
    """TorchRL's ``ProbabilisticActor`` over the correction: a ``TanhNormal`` in ``[-bound, bound]``.

    Its deterministic action (TorchRL's ``DETERMINISTIC`` interaction type, evaluation's) is the
    distribution's mode, zero at initialisation: the base policy itself.

    Keyword Args:
        bound: the correction's bound (the env's :class:`ResidualAction` bound). Defaults to ``0.2``.
        hidden: the MLP's hidden widths. Defaults to ``(256, 256)``.
        init_scale: the initial scale before the tanh. Defaults to ``0.3``.

    Examples:
        >>> actor = residual_actor(16, torch.zeros(8), torch.ones(8), hidden=(32,))
        >>> td = TensorDict({("base", "features"): torch.randn(4, 16), ("base", "action"): torch.randn(4, 8)}, [4])
        >>> from torchrl.envs.utils import ExplorationType, set_exploration_type
        >>> with set_exploration_type(ExplorationType.DETERMINISTIC):
        ...     out = actor(td)
        >>> out["action"].abs().max().item()
        0.0
        >>> with set_exploration_type(ExplorationType.RANDOM):
        ...     out = actor(td)
        >>> bool(out["action"].abs().max() <= 0.2), "action_log_prob" in out.keys()
        (True, True)
    """
    net = ResidualNetwork(feature_dim, action_mean, action_std, hidden=hidden, init_scale=init_scale)
    module = TensorDictModule(net, in_keys=[BASE_FEATURES_KEY, BASE_ACTION_KEY], out_keys=["loc", "scale"])
    spec = Bounded(low=-bound, high=bound, shape=(int(action_std.numel()),))
    return ProbabilisticActor(module, in_keys=["loc", "scale"], out_keys=[ACTION_KEY], spec=spec,
                              distribution_class=TanhNormal,
                              distribution_kwargs={"low": -bound, "high": bound}, return_log_prob=True)


def value_network(feature_dim: int, action_mean: torch.Tensor, action_std: torch.Tensor, *,
                  hidden: Sequence[int] = (256, 256)) -> ValueOperator:
    """TorchRL's ``ValueOperator``: the state value from the same inputs as :func:`residual_actor`.

    Examples:
        >>> critic = value_network(16, torch.zeros(8), torch.ones(8), hidden=(32,))
        >>> td = TensorDict({("base", "features"): torch.randn(4, 16), ("base", "action"): torch.randn(4, 8)}, [4])
        >>> critic(td)["state_value"].shape
        torch.Size([4, 1])
    """
    return ValueOperator(ValueNetwork(feature_dim, action_mean, action_std, hidden=hidden),
                         in_keys=[BASE_FEATURES_KEY, BASE_ACTION_KEY])


def residual_transforms(actor: ActionChunkActor, *, decay: float = 0.01, bound: float = 0.2,
                        hold: int = 1) -> list[Transform]:
    """The transforms that turn a :func:`~rpt_torchrl.policy.policy_env` into the residual agent's env,
    in their order: :class:`BasePolicyTransform`, :class:`ResidualAction`, :class:`SuccessReward`."""
    std = actor.net.tokenizer.action_norm.std
    return [BasePolicyTransform(actor, decay=decay), ResidualAction(std, bound=bound, hold=hold), SuccessReward()]


def deciding_steps(data: TensorDictBase, hold: int) -> torch.Tensor:
    """Which steps' actions were executed (:class:`ResidualAction`'s ``hold``): bool ``data.shape``.
    The others' actions were ignored by the env, so they carry no policy gradient."""
    if hold == 1:
        return torch.ones(data.shape, dtype=torch.bool, device=data.device)
    return data.get(AGE_KEY).reshape(data.shape) % hold == 0
