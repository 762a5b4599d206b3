"""``MaskedPredictionLoss``: RPT's pre-training objective as a TorchRL ``LossModule``."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.objectives import LossModule

from rpt_torchrl.keys import ACTION_KEY, LATENT_KEY, STATE_KEY, read_keys
from rpt_torchrl.models.sensorimotor import (
    MASK_KEY,
    PREDICTION_KEY,
    TARGET_KEY,
    MaskedSensorimotorModel,
    _as_tuple,
)


class MaskedPredictionLoss(LossModule):
    """Mean squared error on masked tokens only, one term per modality, weighted.

    For modality ``m`` the error is averaged over its masked tokens in the batch (and over the
    token's dimensions); unmasked positions never enter the loss. The output holds
    ``loss_<modality>`` = ``w_m · mse_m`` for each modality (weights from
    ``RPTConfig.modality_weights``, normalized to sum to one), so summing the ``loss_*`` entries
    (TorchRL's convention) gives the weighted total, also given detached as ``"total"``.
    A modality with no masked token in the batch contributes zero.

    Calling the loss runs the model on a shallow copy of the input (with the input's mask if it
    holds one, else a sampled one) and scores its output: like TorchRL's ``BCLoss``, it never
    changes the input, so one batch can be scored any number of times. :meth:`score` scores
    predictions that are already there (e.g. a baseline's) without running the model.

    Args:
        model: the :class:`~rpt_torchrl.models.MaskedSensorimotorModel` to train.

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
        >>> "rpt" in td.keys()  # the input is left as it was
        False
        >>> loss.set_keys(state="proprio")  # the model now reads it there
        >>> loss.model.in_keys[1]
        'proprio'
    """

    @dataclass
    class _AcceptedKeys:
        """Configurable tensordict keys; setting one sets the model's (:meth:`MaskedSensorimotorModel.set_keys`).

        Attributes:
            latent: latents ``[B, T, C, L]``, read by the model. Defaults to ``("observation", "latent")``.
            state: states ``[B, T, 8]``, read by the model. Defaults to ``("observation", "state")``.
            action: actions ``[B, T, 8]``, read by the model. Defaults to ``"action"``.
            mask: bool ``[B, T, M]``, ``True`` where a token is masked: read by the model when
                present (else sampled), and scored. Defaults to ``("rpt", "mask")``.
            prediction: the model's predictions, one entry per modality under it. Defaults to ``("rpt", "prediction")``.
            target: the standardized targets, one entry per modality under it. Defaults to ``("rpt", "target")``.
        """

        latent: NestedKey = LATENT_KEY
        state: NestedKey = STATE_KEY
        action: NestedKey = ACTION_KEY
        mask: NestedKey = MASK_KEY
        prediction: NestedKey = PREDICTION_KEY
        target: NestedKey = TARGET_KEY

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(self, model: MaskedSensorimotorModel) -> None:
        super().__init__()
        if not isinstance(model, MaskedSensorimotorModel):
            raise TypeError(f"MaskedPredictionLoss takes a MaskedSensorimotorModel, got {type(model).__name__}: "
                            "wrap the network as MaskedSensorimotorModel(net).")
        self.model = model
        self.modalities = model.config.modalities
        self.register_buffer("weights", torch.tensor(model.config.weights))
        self.set_keys(latent=model.latent_key, state=model.state_key, action=model.action_key,
                      mask=model.mask_key, prediction=model.prediction_key, target=model.target_key)

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        # No value estimator: the keys configure the model, so the loss and its model agree.
        keys = self.tensor_keys
        self.model.set_keys(latent=keys.latent, state=keys.state, action=keys.action, mask=keys.mask,
                            prediction=keys.prediction, target=keys.target)

    @property
    def out_keys(self) -> list[str]:
        return [f"loss_{m}" for m in self.modalities] + ["total"] + [f"mse_{m}" for m in self.modalities]

    @property
    def in_keys(self) -> list[NestedKey]:
        return list(self.model.in_keys)

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """The loss of the model on ``tensordict``, which is left unchanged."""
        # A shallow copy: the model writes its mask, predictions and targets there, not into the caller's batch.
        return self.score(self.model(tensordict.copy()))

    def score(self, tensordict: TensorDictBase) -> TensorDict:
        """The loss of the predictions ``tensordict`` holds (mask, predictions and targets), without running the model.

        Examples:
            >>> import torch
            >>> from tensordict import TensorDict
            >>> from rpt_torchrl.models import MaskedSensorimotorModel, RPTConfig
            >>> cfg = RPTConfig(latent_dim=32, hidden_dim=16, num_heads=2, num_blocks=1, context_length=4)
            >>> model = MaskedSensorimotorModel(cfg)
            >>> loss = MaskedPredictionLoss(model)
            >>> td = TensorDict({"observation": {"latent": torch.randn(2, 4, 3, 32), "state": torch.randn(2, 4, 8)},
            ...                  "action": torch.randn(2, 4, 8)}, [2, 4])
            >>> td = model(td)
            >>> for name in cfg.modalities:  # a perfect prediction
            ...     td["rpt", "prediction", name] = td["rpt", "target", name]
            >>> float(loss.score(td)["total"])
            0.0
        """
        fix = "call the loss itself (it runs the model), or run the model first"
        keys = self.tensor_keys
        names = list(self.modalities)
        (mask,) = read_keys(tensordict, [keys.mask], owner="MaskedPredictionLoss.score", fix=fix)  # [B, T, M]
        preds = read_keys(tensordict, [(*_as_tuple(keys.prediction), m) for m in names],
                          owner="MaskedPredictionLoss.score", fix=fix)
        targets = read_keys(tensordict, [(*_as_tuple(keys.target), m) for m in names],
                            owner="MaskedPredictionLoss.score", fix=fix)
        out = {}
        total = torch.zeros((), device=mask.device)
        for m, name in enumerate(names):
            token_error = (preds[m].float() - targets[m].float()).pow(2).mean(-1)  # [B, T]
            selected = mask[..., m]
            # torch.where (not multiplication) so a NaN or inf at an unmasked position cannot leak in.
            masked_sum = torch.where(selected, token_error, torch.zeros_like(token_error)).sum()
            mse = masked_sum / selected.sum().clamp_min(1)
            out[f"loss_{name}"] = self.weights[m] * mse
            out[f"mse_{name}"] = mse.detach()
            total = total + out[f"loss_{name}"]
        out["total"] = total.detach()
        return TensorDict(out, [])
