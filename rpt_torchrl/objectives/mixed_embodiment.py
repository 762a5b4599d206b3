"""``MixedEmbodimentLoss``: RPT's masked prediction over a batch that holds several robots."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import LossModule

from rpt_torchrl.keys import read_keys
from rpt_torchrl.models.embodiment import MultiEmbodimentTransformer
from rpt_torchrl.models.sensorimotor import MaskedSensorimotorModel, _as_tuple
from rpt_torchrl.objectives.masked_prediction import MaskedPredictionLoss


class MixedEmbodimentLoss(LossModule):
    """The masked-prediction loss of every robot of a batch, weighted by its share of the windows.

    A batch is grouped by robot: ``batch[name]`` holds robot ``name``'s windows ``[B_name, T]``
    with the keys a :class:`~rpt_torchrl.models.MaskedSensorimotorModel` reads (latents, states,
    actions, optionally a mask). Each group runs through its robot's view of the
    :class:`~rpt_torchrl.models.MultiEmbodimentTransformer` and is scored by a
    :class:`MaskedPredictionLoss`; the group's terms are weighted by ``B_name / B``, so the
    total is the mean over all windows, whichever robot they come from. The output holds
    ``loss_<name>_<modality>`` (their sum is the loss), ``total`` and ``mse_<name>_<modality>``.

    Like :class:`MaskedPredictionLoss` it never writes into its input. A robot absent from a
    batch contributes nothing.

    Args:
        net: the robots' shared model.

    Examples:
        >>> from rpt_torchrl.models import Embodiment, RPTConfig
        >>> cfg = RPTConfig(latent_dim=8, hidden_dim=16, num_heads=2, num_blocks=1, context_length=4)
        >>> net = MultiEmbodimentTransformer(cfg, [Embodiment("franka", ("hand", "left"), 8, 8),
        ...                                        Embodiment("aloha", ("top",), 14, 14)])
        >>> loss = MixedEmbodimentLoss(net)
        >>> def windows(n, cams, dim):
        ...     return TensorDict({"observation": {"latent": torch.randn(n, 4, cams, 8), "state": torch.randn(n, 4, dim)},
        ...                        "action": torch.randn(n, 4, dim)}, [n, 4])
        >>> batch = TensorDict({"franka": windows(3, 2, 8), "aloha": windows(1, 1, 14)}, [])
        >>> out = loss(batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_aloha"))
        ['loss_aloha_action', 'loss_aloha_state', 'loss_aloha_top']
        >>> "rpt" in batch["aloha"].keys()  # the input is left as it was
        False
        >>> loss.in_keys[0]
        ('franka', 'observation', 'latent')
    """

    def __init__(self, net: MultiEmbodimentTransformer) -> None:
        super().__init__()
        if not isinstance(net, MultiEmbodimentTransformer):
            raise TypeError(f"MixedEmbodimentLoss takes a MultiEmbodimentTransformer, got {type(net).__name__}.")
        self.net = net
        self.losses = nn.ModuleDict({name: MaskedPredictionLoss(MaskedSensorimotorModel(view))
                                     for name, view in net.views.items()})

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator; each robot's keys are its MaskedPredictionLoss's

    @property
    def in_keys(self) -> list[NestedKey]:
        return [(name, *_as_tuple(key)) for name, loss in self.losses.items() for key in loss.in_keys]

    @property
    def out_keys(self) -> list[str]:
        names = [(name, m) for name, loss in self.losses.items() for m in loss.modalities]
        return [f"loss_{n}_{m}" for n, m in names] + ["total"] + [f"mse_{n}_{m}" for n, m in names]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """The window-weighted loss of every robot group in ``tensordict``, which is left unchanged."""
        present = [name for name in self.losses if name in tensordict.keys()]
        if not present:
            raise KeyError(f"MixedEmbodimentLoss reads one group per robot, among {list(self.losses)}; the batch has "
                           f"{list(tensordict.keys())}: sample it grouped by robot (pretrain's grouped sampler).")
        groups = read_keys(tensordict, present, owner="MixedEmbodimentLoss", fix="sample every group")
        for name in present:  # a missing entry is named in full, robot included
            model = self.losses[name].model
            read_keys(tensordict, [(name, *_as_tuple(k)) for k in (model.latent_key, model.state_key, model.action_key)],
                      owner="MixedEmbodimentLoss", fix="sample windows [B, T] of each robot's encoded data")
        total_windows = sum(group.shape[0] for group in groups)
        out, total = {}, None
        for name, group in zip(present, groups):
            scores = self.losses[name](group)  # runs the model on a shallow copy of the group
            weight = group.shape[0] / total_windows
            for m in self.losses[name].modalities:
                out[f"loss_{name}_{m}"] = weight * scores[f"loss_{m}"]
                out[f"mse_{name}_{m}"] = scores[f"mse_{m}"]
            total = weight * scores["total"] if total is None else total + weight * scores["total"]
        out["total"] = total.detach() if isinstance(total, torch.Tensor) else torch.as_tensor(total)
        return TensorDict(out, [])
