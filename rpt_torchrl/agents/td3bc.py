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
from torchrl.data import Bounded, LazyTensorStorage, TensorDictReplayBuffer
from torchrl.modules import MLP, TanhModule, ValueOperator
from torchrl.objectives import SoftUpdate, TD3BCLoss

from rpt_torchrl.keys import ACTION_KEY, CONTEXT_LATENT_KEY, CONTEXT_STATE_KEY, EPISODE_KEY, read_keys
from rpt_torchrl.models.normalization import Standardizer
from rpt_torchrl.models.actor import CONTEXT_FIX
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
        latent, state = read_keys(tensordict, self.in_keys, owner="ObservationFeatures", fix=CONTEXT_FIX)
        latent = self.latent_norm(latent[..., -1, :, :]).flatten(-2)
        state = self.state_norm(state[..., -1, :])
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
               alpha: float = 2.5) -> tuple[TensorDictSequential, ValueOperator, TD3BCLoss]:
    """Actor, twin critic and TorchRL's ``TD3BCLoss`` on ``("agent", "observation")``, standardized actions.

    The actor is an MLP squashed into ``[-bound, bound]`` by TorchRL's :class:`~torchrl.modules.TanhModule`.

    Keyword Args:
        action_dim: action width. Defaults to ``8``.
        hidden: width of the two hidden layers of both networks. Defaults to ``256``.
        bound: the standardized action bound. Defaults to ``5.0``.
        alpha: TD3+BC's weight of the Q term against behaviour cloning. Defaults to ``2.5``.

    Examples:
        >>> actor, qvalue, loss = make_td3bc(6, hidden=16)
        >>> out = actor(TensorDict({AGENT_OBS_KEY: torch.randn(4, 6)}, [4]))
        >>> out[ACTION_KEY].shape, bool(out[ACTION_KEY].abs().max() <= 5.0)
        (torch.Size([4, 8]), True)
    """
    spec = Bounded(-bound, bound, (action_dim,))
    mlp = MLP(in_features=feature_dim, out_features=action_dim, num_cells=[hidden, hidden])
    actor = TensorDictSequential(TensorDictModule(mlp, in_keys=[AGENT_OBS_KEY], out_keys=[ACTION_KEY]),
                                 TanhModule(in_keys=[ACTION_KEY], out_keys=[ACTION_KEY], spec=spec))
    qvalue = ValueOperator(MLP(in_features=feature_dim + action_dim, out_features=1, num_cells=[hidden, hidden]),
                           in_keys=[AGENT_OBS_KEY, ACTION_KEY])
    loss = TD3BCLoss(actor, qvalue, action_spec=spec, alpha=alpha)
    return actor, qvalue, loss


def train_td3bc(loss: TD3BCLoss, transitions: TensorDict, *, steps: int, batch_size: int = 256, lr: float = 3e-4,
                policy_delay: int = 2, tau: float = 0.005,
                callback: Callable[[int, TensorDictBase], None] | None = None,
                progress: bool = False) -> list[dict[str, float]]:
    """Offline TD3+BC from a TorchRL replay buffer, through the project's one training loop.

    Each step updates the critic on a fresh batch; every ``policy_delay`` steps the actor is
    updated on another batch, then the target networks (``SoftUpdate``). Both optimizers are
    Adam at a constant ``lr``, without weight decay or gradient clipping.

    Keyword Args:
        steps: optimizer steps of the critic.
        batch_size: transitions per batch. Defaults to ``256``.
        lr: both optimizers' learning rate. Defaults to ``3e-4``.
        policy_delay: critic steps per actor step. Defaults to ``2``.
        tau: the target networks' soft-update rate. Defaults to ``0.005``.
        callback: called as ``callback(step, losses)`` with each recorded entry. Defaults to ``None``.
        progress: a progress bar. Defaults to ``False``.

    Returns:
        ``{"step", "loss_qvalue", "loss_actor", "bc_loss"}`` every 100 steps and at the last one.

    Examples:
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> _, _, loss = make_td3bc(4, action_dim=2, hidden=8)
        >>> n = 32
        >>> data = TensorDict({AGENT_OBS_KEY: torch.randn(n, 4), ACTION_KEY: torch.randn(n, 2).clamp(-1, 1),
        ...                    ("next", *AGENT_OBS_KEY): torch.randn(n, 4), ("next", "reward"): torch.randn(n, 1),
        ...                    ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
        ...                    ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool)}, [n])
        >>> [h["step"] for h in train_td3bc(loss, data, steps=120, batch_size=8)]
        [0, 100, 119]
    """
    from rpt_torchrl.train.loop import TrainConfig, Update, fit

    for name, value in (("steps", steps), ("policy_delay", policy_delay)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int; got {value!r}.")
    buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(transitions.shape[0]), batch_size=batch_size)
    buffer.extend(transitions)
    updater = SoftUpdate(loss, tau=tau)
    history: list[dict[str, float]] = []

    def record(done: int, out: TensorDictBase) -> None:
        step = done - 1
        if step % 100 == 0 or step == steps - 1:
            history.append({"step": step, "loss_qvalue": out["loss_qvalue"].item(),
                            "loss_actor": out["loss_actor"].item(), "bc_loss": out["bc_loss"].item()})
            if callback is not None:
                callback(step, out)

    # AdamW without weight decay is Adam; a constant schedule and no clipping: TD3+BC's optimizers.
    config = TrainConfig(epochs=1, batch_size=batch_size, lr=lr, weight_decay=0.0, warmup_epochs=0, grad_clip=None,
                         val_fraction=0.0, logger="none", schedule="constant")
    updates = [Update(loss.qvalue_network_params.flatten_keys().items(), loss_keys=["loss_qvalue"], name="qvalue"),
               Update(loss.actor_network_params.flatten_keys().items(), loss_keys=["loss_actor"], every=policy_delay,
                      name="actor", after=updater.step)]
    fit(kind="td3bc", loss_module=loss, updates=updates, sample=buffer.sample, steps_per_epoch=steps, config=config,
        out=None, on_step=record, progress=progress)
    return history


def env_policy(featurize: TensorDictModuleBase, actor: TensorDictModuleBase, action_norm: Standardizer) -> TensorDictSequential:
    """Features of the env's context → the agent's action → absolute joint targets for the env."""
    destandardize = TensorDictModule(action_norm.denormalize, in_keys=[ACTION_KEY], out_keys=[ACTION_KEY])
    return TensorDictSequential(featurize, actor, destandardize)
