"""``SensorimotorFeatures``: the pre-trained RPT trunk as a feature extractor for any TorchRL agent."""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey

from rpt_torchrl.keys import CONTEXT_ACTION_KEY, CONTEXT_LATENT_KEY, CONTEXT_STATE_KEY, CONTEXT_VALID_KEY
from rpt_torchrl.models.actor import as_network, context_keys, current_action_token, read_context
from rpt_torchrl.models.freeze import Trainable, set_trainable
from rpt_torchrl.models.sensorimotor import MaskedSensorimotorModel, SensorimotorTransformer

FEATURES_KEY: NestedKey = ("rpt", "features")


class SensorimotorFeatures(TensorDictModuleBase):
    """Writes ``[*B, hidden_dim]`` features of a context window: the trunk's output at the
    masked current action (the token RPT's action head reads).

    Put it in front of any TorchRL actor or critic (``TensorDictSequential(features, actor)``);
    the env side is :func:`~rpt_torchrl.policy.policy_env` (latents + ``SensorimotorContext``).

    Args:
        net: the (pre-trained) sensorimotor Transformer (or the ``MaskedSensorimotorModel``
            holding it: its ``.net`` is used).

    Keyword Args:
        trainable: ``0``/``"head"`` frozen, ``k`` the last ``k`` blocks, ``"all"``
            (see :func:`~rpt_torchrl.models.freeze.set_trainable`). Defaults to ``0``.
        latent_key: latents ``[*B, T, C, L]``. Defaults to ``("context", "latent")``.
        state_key: states ``[*B, T, 8]``. Defaults to ``("context", "state")``.
        action_key: actions ``[*B, T, 8]``. Defaults to ``("context", "action")``.
        valid_key: bool ``[*B, T]``, ``False`` at padding (kept out of attention); in
            ``in_keys`` and required. ``None`` declares contexts without padding (nothing is
            read). Defaults to ``("context", "valid")``.
        out_key: where the features go. Defaults to ``("rpt", "features")``.

    Raises:
        KeyError: at the call, naming an input the tensordict lacks.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from rpt_torchrl.models import RPTConfig
        >>> net = SensorimotorTransformer(RPTConfig(latent_dim=8, hidden_dim=16, num_heads=2, context_length=4))
        >>> td = TensorDict({"context": {"latent": torch.randn(2, 4, 3, 8), "state": torch.randn(2, 4, 8),
        ...                              "action": torch.randn(2, 4, 8), "valid": torch.ones(2, 4, dtype=torch.bool)}},
        ...                 [2])
        >>> SensorimotorFeatures(net)(td)["rpt", "features"].shape
        torch.Size([2, 16])
    """

    def __init__(self, net: SensorimotorTransformer | MaskedSensorimotorModel, *, trainable: Trainable = 0,
                 latent_key: NestedKey = CONTEXT_LATENT_KEY, state_key: NestedKey = CONTEXT_STATE_KEY,
                 action_key: NestedKey = CONTEXT_ACTION_KEY, valid_key: NestedKey | None = CONTEXT_VALID_KEY,
                 out_key: NestedKey = FEATURES_KEY) -> None:
        super().__init__()
        self.net = net = as_network(net, "SensorimotorFeatures")
        self.trainable_names = set_trainable(net, trainable)
        self.valid_key = valid_key
        self.in_keys = context_keys(latent_key, state_key, action_key, valid_key)
        self.out_keys = [out_key]

    @property
    def feature_dim(self) -> int:
        return self.net.config.hidden_dim

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        *context, lead = read_context(tensordict, self.in_keys, owner="SensorimotorFeatures", valid_key=self.valid_key)
        token = current_action_token(self.net, *context)
        tensordict.set(self.out_keys[0], token.reshape(*lead, -1))
        return tensordict
