"""``SensorimotorFeatures``: the pre-trained RPT trunk as a feature extractor for any TorchRL agent."""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from rpt_torchrl.keys import CONTEXT_ACTION_KEY, CONTEXT_LATENT_KEY, CONTEXT_STATE_KEY, CONTEXT_VALID_KEY
from rpt_torchrl.models.actor import current_action_token
from rpt_torchrl.models.freeze import Trainable, set_trainable
from rpt_torchrl.models.sensorimotor import SensorimotorTransformer

FEATURES_KEY: NestedKey = ("rpt", "features")


class SensorimotorFeatures(TensorDictModuleBase):
    """Writes ``[*B, hidden_dim]`` features of a context window: the trunk's output at the
    masked current action (the token RPT's action head reads).

    Put it in front of any TorchRL actor or critic (``TensorDictSequential(features, actor)``);
    the env side is :func:`~rpt_torchrl.policy.policy_env` (latents + ``SensorimotorContext``).

    Args:
        net: the (pre-trained) sensorimotor Transformer.

    Keyword Args:
        trainable: ``0``/``"head"`` frozen (default), ``k`` the last ``k`` blocks, ``"all"``
            (see :func:`~rpt_torchrl.models.freeze.set_trainable`).
        latent_key, state_key, action_key, valid_key: the context entries.
        out_key: where the features go.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from rpt_torchrl.models import RPTConfig
        >>> net = SensorimotorTransformer(RPTConfig(latent_dim=8, hidden_dim=16, num_heads=2, context_length=4))
        >>> td = TensorDict({"context": {"latent": torch.randn(2, 4, 3, 8), "state": torch.randn(2, 4, 8),
        ...                              "action": torch.randn(2, 4, 8)}}, [2])
        >>> SensorimotorFeatures(net)(td)["rpt", "features"].shape
        torch.Size([2, 16])
    """

    def __init__(self, net: SensorimotorTransformer, *, trainable: Trainable = 0,
                 latent_key: NestedKey = CONTEXT_LATENT_KEY, state_key: NestedKey = CONTEXT_STATE_KEY,
                 action_key: NestedKey = CONTEXT_ACTION_KEY, valid_key: NestedKey = CONTEXT_VALID_KEY,
                 out_key: NestedKey = FEATURES_KEY) -> None:
        super().__init__()
        self.net = net
        self.trainable_names = set_trainable(net, trainable)
        self.valid_key = valid_key
        self.in_keys = [latent_key, state_key, action_key]
        self.out_keys = [out_key]

    @property
    def feature_dim(self) -> int:
        return self.net.config.hidden_dim

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        latent, state, action = (tensordict.get(k) for k in self.in_keys)
        valid = tensordict.get(self.valid_key, None)
        lead = state.shape[:-2]
        flat = lambda x: x.reshape(-1, *x.shape[len(lead):]) if x is not None else None  # noqa: E731
        token = current_action_token(self.net, flat(latent), flat(state), flat(action), flat(valid))
        tensordict.set(self.out_keys[0], token.reshape(*lead, -1))
        return tensordict
