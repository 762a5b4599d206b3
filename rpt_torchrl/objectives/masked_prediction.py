"""``MaskedPredictionLoss``: RPT's pre-training objective as a TorchRL ``LossModule``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from rpt_torchrl.models.sensorimotor import MASK_KEY, PREDICTION_KEY, TARGET_KEY, MaskedSensorimotorModel


def _as_tuple(key: NestedKey) -> tuple:
    return key if isinstance(key, tuple) else (key,)


class MaskedPredictionLoss(LossModule):
    """Mean squared error on masked tokens only, one term per modality, weighted.

    For modality ``m`` the error is averaged over its masked tokens in the batch (and over the
    token's dimensions); unmasked positions never enter the loss. The output holds
    ``loss_<modality>`` = ``w_m · mse_m`` for each modality (weights from
    ``RPTConfig.modality_weights``, normalized to sum to one), so summing the ``loss_*`` entries
    (TorchRL's convention) gives the weighted total, also given detached as ``"total"``.
    A modality with no masked token in the batch contributes zero.

    Args:
        model: the :class:`~rpt_torchrl.models.MaskedSensorimotorModel` to train; it is run on
            the input unless the input already holds its predictions.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from rpt_torchrl.models import MaskedSensorimotorModel, RPTConfig
        >>> cfg = RPTConfig(latent_dim=32, hidden_dim=16, num_heads=2, num_blocks=1, context_length=4)
        >>> loss = MaskedPredictionLoss(MaskedSensorimotorModel(cfg))
        >>> td = TensorDict({"observation": {"latent": torch.randn(2, 4, 3, 32), "state": torch.randn(2, 4, 8)},
        ...                  "action": torch.randn(2, 4, 8)}, [2, 4])
        >>> out = loss(td)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_action', 'loss_hand', 'loss_left', 'loss_right', 'loss_state']
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys.

        Attributes:
            mask: bool ``[B, T, M]``, ``True`` where a token was masked.
            prediction: the model's predictions, one entry per modality under it.
            target: the standardized targets, one entry per modality under it.
        """

        mask: NestedKey = MASK_KEY
        prediction: NestedKey = PREDICTION_KEY
        target: NestedKey = TARGET_KEY

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(self, model: MaskedSensorimotorModel) -> None:
        super().__init__()
        self.model = model
        self.modalities = model.config.modalities
        self.register_buffer("weights", torch.tensor(model.config.weights))
        self.set_keys(mask=model.mask_key, prediction=model.prediction_keys[0][:-1],
                      target=model.target_keys[0][:-1])

    @property
    def out_keys(self) -> list[str]:
        return [f"loss_{m}" for m in self.modalities] + ["total"] + [f"mse_{m}" for m in self.modalities]

    @property
    def in_keys(self) -> list[NestedKey]:
        return list(self.model.in_keys)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        first_prediction = (*_as_tuple(self.tensor_keys.prediction), self.modalities[0])
        if tensordict.get(first_prediction, None) is None:
            tensordict = self.model(tensordict)
        mask = tensordict.get(self.tensor_keys.mask)  # [B, T, M]
        out = {}
        total = torch.zeros((), device=mask.device)
        for m, name in enumerate(self.modalities):
            pred = tensordict.get((*_as_tuple(self.tensor_keys.prediction), name)).float()
            target = tensordict.get((*_as_tuple(self.tensor_keys.target), name)).float()
            token_error = (pred - target).pow(2).mean(-1)  # [B, T]
            selected = mask[..., m]
            # torch.where (not multiplication) so a NaN or inf at an unmasked position cannot leak in.
            masked_sum = torch.where(selected, token_error, torch.zeros_like(token_error)).sum()
            mse = masked_sum / selected.sum().clamp_min(1)
            out[f"loss_{name}"] = self.weights[m] * mse
            out[f"mse_{name}"] = mse.detach()
            total = total + out[f"loss_{name}"]
        out["total"] = total.detach()
        return TensorDict(out, [])
