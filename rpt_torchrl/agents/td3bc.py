"""TD3+BC (TorchRL's ``TD3BCLoss``) on RPT features: the pre-trained trunk under another algorithm.

The agent sees ``("agent", "observation")``: either :class:`~rpt_torchrl.models.SensorimotorFeatures`
(the frozen or partly trainable RPT trunk over a context window) or, for the baseline, the
current step's standardized latents and state (:class:`ObservationFeatures`) — the same agent
without RPT. Offline transitions come from an encoded dataset with the env's reward; actions
are standardized (the agent acts in ``[-bound, bound]``) and de-standardized for the env.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MLP, Actor, ValueOperator
from torchrl.objectives import SoftUpdate, TD3BCLoss

from rpt_torchrl.keys import ACTION_KEY, CONTEXT_LATENT_KEY, CONTEXT_STATE_KEY, EPISODE_KEY
from rpt_torchrl.models.normalization import Standardizer
from rpt_torchrl.models.sensorimotor import SensorimotorTransformer
from rpt_torchrl.train.windows import context_windows

AGENT_OBS_KEY: NestedKey = ("agent", "observation")


class ObservationFeatures(TensorDictModuleBase):
    """The baseline's input: the current step's latents (flattened) and state, standardized with
    the same statistics as the RPT model, and no sensorimotor pre-training."""

    def __init__(self, net: SensorimotorTransformer, *, out_key: NestedKey = AGENT_OBS_KEY) -> None:
        super().__init__()
        self.latent_norm, self.state_norm = net.tokenizer.latent_norm, net.tokenizer.state_norm
        self.feature_dim = len(net.config.cameras) * net.config.latent_dim + net.config.state_dim
        self.in_keys, self.out_keys = [CONTEXT_LATENT_KEY, CONTEXT_STATE_KEY], [out_key]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        latent = self.latent_norm(tensordict.get(CONTEXT_LATENT_KEY)[..., -1, :, :]).flatten(-2)
        state = self.state_norm(tensordict.get(CONTEXT_STATE_KEY)[..., -1, :])
        return tensordict.set(self.out_keys[0], torch.cat([latent, state], -1))


def offline_transitions(data: TensorDictBase, episodes: torch.Tensor, *, featurize: TensorDictModuleBase,
                        action_norm: Standardizer, context: int, batch_size: int = 256) -> TensorDict:
    """``(observation, action, reward, next observation)`` of every non-final step of ``episodes``.

    Observations are ``featurize`` applied to context windows (built as the env builds them);
    final steps are left out because the dataset holds no latents after the last step.
    """
    ids = data.get(EPISODE_KEY)
    rows = torch.nonzero(torch.isin(ids, episodes)).flatten()
    rows = rows[(rows + 1 < len(ids))]
    rows = rows[ids[rows + 1] == ids[rows]]

    def features(index: torch.Tensor) -> torch.Tensor:
        parts = []
        with torch.no_grad():
            for start in range(0, len(index), batch_size):
                window = context_windows(data, index[start:start + batch_size], context=context, chunk=1)
                parts.append(featurize(window).get(featurize.out_keys[0]))
        return torch.cat(parts)

    n = len(rows)
    return TensorDict({
        AGENT_OBS_KEY: features(rows),
        ACTION_KEY: action_norm(data.get(ACTION_KEY)[rows]),
        ("next", *AGENT_OBS_KEY): features(rows + 1),
        ("next", "reward"): data.get(("next", "reward"))[rows].reshape(n, 1),
        ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
        ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool),
    }, [n])


def make_td3bc(feature_dim: int, *, action_dim: int = 8, hidden: int = 256, bound: float = 5.0,
               alpha: float = 2.5) -> tuple[Actor, ValueOperator, TD3BCLoss]:
    """Actor, twin critic and TorchRL's ``TD3BCLoss`` on ``("agent", "observation")``, standardized actions."""
    spec = Bounded(-bound, bound, (action_dim,))
    actor_net = nn.Sequential(MLP(in_features=feature_dim, out_features=action_dim, num_cells=[hidden, hidden]),
                              nn.Tanh())
    actor = Actor(_Scaled(actor_net, bound), in_keys=[AGENT_OBS_KEY], out_keys=[ACTION_KEY], spec=spec)
    qvalue = ValueOperator(MLP(in_features=feature_dim + action_dim, out_features=1, num_cells=[hidden, hidden]),
                           in_keys=[AGENT_OBS_KEY, ACTION_KEY])
    loss = TD3BCLoss(actor, qvalue, action_spec=spec, alpha=alpha)
    return actor, qvalue, loss


class _Scaled(nn.Module):
    def __init__(self, net: nn.Module, scale: float) -> None:
        super().__init__()
        self.net, self.scale = net, scale

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.scale * self.net(x)


def train_td3bc(loss: TD3BCLoss, transitions: TensorDict, *, steps: int, batch_size: int = 256, lr: float = 3e-4,
                policy_delay: int = 2, tau: float = 0.005,
                callback: Callable[[int, TensorDictBase], None] | None = None) -> list[dict[str, float]]:
    """Offline TD3+BC from a TorchRL replay buffer; returns the losses every 100 steps."""
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(transitions.shape[0]), batch_size=batch_size)
    buffer.extend(transitions)
    updater = SoftUpdate(loss, tau=tau)
    actor_opt = torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=lr)
    critic_opt = torch.optim.Adam(loss.qvalue_network_params.flatten_keys().values(), lr=lr)
    history = []
    for step in range(steps):
        out = loss(buffer.sample())
        critic_opt.zero_grad()
        out["loss_qvalue"].backward()
        critic_opt.step()
        if step % policy_delay == 0:
            out = loss(buffer.sample())
            actor_opt.zero_grad()
            out["loss_actor"].backward()
            actor_opt.step()
            updater.step()
        if step % 100 == 0 or step == steps - 1:
            history.append({"step": step, "loss_qvalue": out["loss_qvalue"].item(),
                            "loss_actor": out["loss_actor"].item(), "bc_loss": out["bc_loss"].item()})
            if callback is not None:
                callback(step, out)
    return history


def env_policy(featurize: TensorDictModuleBase, actor: Actor, action_norm: Standardizer) -> TensorDictSequential:
    """Features of the env's context → the agent's action → absolute joint targets for the env."""
    destandardize = TensorDictModule(action_norm.denormalize, in_keys=[ACTION_KEY], out_keys=[ACTION_KEY])
    return TensorDictSequential(featurize, actor, destandardize)
