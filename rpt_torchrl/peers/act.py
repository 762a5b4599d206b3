"""ACT (Zhao et al., 2023) on RPT's inputs: TorchRL's ``ACTModel`` and ``ACTLoss`` behind our adapter.

TorchRL's: :class:`~torchrl.modules.models.ACTModel` (the CVAE + DETR-style decoder) and
:class:`~torchrl.objectives.ACTLoss` (L1 reconstruction + ``kl_weight`` · KL). Ours: the
config, the input adapter (:class:`~rpt_torchrl.peers.inputs.PeerInputs`), the TensorDict
actor and the loss wrapper that feeds ``ACTLoss`` the fine-tuning batches with the padded
chunk steps excluded.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules.models import ACTModel
from torchrl.objectives import ACTLoss

from rpt_torchrl.keys import ACTION_DIM, CHUNK_KEY, CONTEXT_LATENT_KEY, CONTEXT_STATE_KEY, STATE_DIM
from rpt_torchrl.peers.inputs import PeerChunkActor, PeerChunkLoss, PeerInputs, check_positive



@dataclasses.dataclass
class ACTConfig:
    """ACT's hyper-parameters; the defaults fit a 2-core CPU (~1M weights on 3 × 192-dim latents).

    The defaults held up against lr 1e-4 / 1e-3, ``kl_weight=1`` and a 256-wide, 4 + 4-layer
    model on held-out BC loss (``experiments/peer_search.py``, ``results/peer_search/pick/``).

    The paper's values (ACT, Zhao et al. 2023, appendix): ``hidden_dim=512``, ``nheads=8``,
    ``num_encoder_layers=4``, ``num_decoder_layers=7``, ``dim_feedforward=3200``,
    ``latent_dim=32``, ``kl_weight=10``, ``dropout=0.1`` (chunk 100, lr 1e-5, batch 8).

    Attributes:
        hidden_dim: Transformer width (even: ACT's sinusoidal encoding). Defaults to ``128``.
        nheads: attention heads, dividing ``hidden_dim``. Defaults to ``4``.
        num_encoder_layers: CVAE encoder depth (training only). Defaults to ``2``.
        num_decoder_layers: action decoder depth. Defaults to ``2``.
        latent_dim: size of the CVAE style variable ``z`` (not the camera latents).
            Defaults to ``32``.
        kl_weight: β on the KL term. Defaults to ``10.0`` (ACT's).
        dropout: dropout in every Transformer layer. Defaults to ``0.1``.
        dim_feedforward: feed-forward width. Defaults to ``None`` (``4 * hidden_dim``).

    Examples:
        >>> ACTConfig(hidden_dim=64).nheads
        4
        >>> ACTConfig(hidden_dim=30, nheads=4)
        Traceback (most recent call last):
        ...
        ValueError: hidden_dim=30 is not divisible by nheads=4: choose nheads dividing hidden_dim.
    """

    hidden_dim: int = 128
    nheads: int = 4
    num_encoder_layers: int = 2
    num_decoder_layers: int = 2
    latent_dim: int = 32
    kl_weight: float = 10.0
    dropout: float = 0.1
    dim_feedforward: int | None = None

    def __post_init__(self) -> None:
        check_positive(hidden_dim=self.hidden_dim, nheads=self.nheads, num_encoder_layers=self.num_encoder_layers,
                       num_decoder_layers=self.num_decoder_layers, latent_dim=self.latent_dim)
        if self.dim_feedforward is not None:
            check_positive(dim_feedforward=self.dim_feedforward)
        if self.hidden_dim % self.nheads:
            raise ValueError(f"hidden_dim={self.hidden_dim} is not divisible by nheads={self.nheads}: "
                             "choose nheads dividing hidden_dim.")
        if self.hidden_dim % 2:
            raise ValueError(f"hidden_dim={self.hidden_dim} must be even (ACTModel's sinusoidal position encoding).")
        if not self.kl_weight >= 0:
            raise ValueError(f"kl_weight must be >= 0; got {self.kl_weight}.")
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"dropout must be in [0, 1); got {self.dropout}.")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready fields (for checkpoints)."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, fields: dict[str, Any]) -> ACTConfig:
        """The inverse of :meth:`to_dict`; unknown fields are an error that names them."""
        unknown = sorted(set(fields) - {f.name for f in dataclasses.fields(cls)})
        if unknown:
            raise ValueError(f"unknown ACTConfig fields {unknown}.")
        return cls(**fields)


class ACTChunkNet(nn.Module):
    """ACT as a plain module: RPT's current-step inputs → absolute action chunk.

    ``inputs`` (ours) standardizes and flattens the latents and state; ``model`` is TorchRL's
    :class:`~torchrl.modules.models.ACTModel`, untouched, which predicts standardized chunks.

    Args:
        config: the hyper-parameters. Defaults to ``None`` (:class:`ACTConfig`'s defaults).

    Keyword Args:
        latent_dim: one camera latent's size.
        n_cams: cameras per step.
        state_dim: state size. Defaults to ``8``.
        action_dim: action size. Defaults to ``8``.
        chunk_size: actions per prediction ``H``. Defaults to ``16`` (RPT's).

    Examples:
        >>> net = ACTChunkNet(ACTConfig(hidden_dim=16, nheads=2), latent_dim=4, n_cams=3, chunk_size=5)
        >>> net(torch.randn(2, 1, 3, 4), torch.randn(2, 1, 8)).shape
        torch.Size([2, 5, 8])
    """

    def __init__(self, config: ACTConfig | None = None, *, latent_dim: int, n_cams: int,
                 state_dim: int = STATE_DIM, action_dim: int = ACTION_DIM, chunk_size: int = 16) -> None:
        super().__init__()
        check_positive(chunk_size=chunk_size)
        self.config = config or ACTConfig()
        self.chunk_size = chunk_size
        self.inputs = PeerInputs(latent_dim=latent_dim, n_cams=n_cams, state_dim=state_dim, action_dim=action_dim)
        c = self.config
        self.model = ACTModel(obs_dim=self.inputs.obs_dim, action_dim=action_dim, chunk_size=chunk_size,
                              hidden_dim=c.hidden_dim, nheads=c.nheads, num_encoder_layers=c.num_encoder_layers,
                              num_decoder_layers=c.num_decoder_layers, latent_dim=c.latent_dim, dropout=c.dropout,
                              dim_feedforward=c.dim_feedforward)

    def forward(self, latent: torch.Tensor, state: torch.Tensor) -> torch.Tensor:
        """Absolute chunk ``[*B, H, A]`` from windows ``[*B, T, n_cams, D]``, ``[*B, T, S]``.

        Without a chunk ``ACTModel`` decodes with ``z = 0``, the prior mean (ACT's inference),
        so the output is deterministic in eval mode.
        """
        standardized, _, _ = self.model(self.inputs(latent, state))
        return self.inputs.denormalize_actions(standardized)


class ACTChunkActor(PeerChunkActor):
    """The TensorDict actor of :class:`ACTChunkNet`: reads RPT's context, writes RPT's chunk.

    Reads the windows at ``latent_key`` and ``state_key`` (their last step) and writes the
    absolute chunk at ``chunk_key`` ``[*B, H, A]``, so it runs under
    :func:`~rpt_torchrl.policy.make_policy` (``MultiStepActorWrapper`` or
    :class:`~rpt_torchrl.policy.TemporalEnsembleWrapper`) like
    :class:`~rpt_torchrl.models.ActionChunkActor`. Call ``eval()`` before a rollout (dropout).

    Args:
        net: the module to run.

    Keyword Args:
        latent_key: the latent window. Defaults to ``("context", "latent")``.
        state_key: the state window. Defaults to ``("context", "state")``.
        chunk_key: where the chunk is written. Defaults to ``("vla_action", "chunk")``.

    Examples:
        >>> from tensordict import TensorDict
        >>> actor = ACTChunkActor(ACTChunkNet(ACTConfig(hidden_dim=16, nheads=2), latent_dim=4, n_cams=3,
        ...                                   chunk_size=5)).eval()
        >>> td = TensorDict({"context": {"latent": torch.randn(2, 4, 3, 4), "state": torch.randn(2, 4, 8)}}, [2])
        >>> actor(td)["vla_action", "chunk"].shape
        torch.Size([2, 5, 8])
    """

    method = "act"

    def __init__(self, net: ACTChunkNet, *, latent_key: NestedKey = CONTEXT_LATENT_KEY,
                 state_key: NestedKey = CONTEXT_STATE_KEY, chunk_key: NestedKey = CHUNK_KEY) -> None:
        super().__init__(net, latent_key=latent_key, state_key=state_key, chunk_key=chunk_key)

    @property
    def config(self) -> ACTConfig:
        return self.net.config


class _PadMaskedACT(nn.Module):
    """``ACTModel`` whose prediction at padded steps is the (detached) target.

    ``ACTLoss`` has no padding mask; this makes its L1 zero at the padded steps (no value, no
    gradient) while the mean still counts them: ``(|pred - target| · valid).mean()``, exactly
    the masked L1 of ACT's reference implementation.
    """

    def __init__(self, model: ACTModel) -> None:
        super().__init__()
        self.model = model

    def forward(self, observation: torch.Tensor, is_pad: torch.Tensor,
                action_chunk: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        prediction, mu, log_var = self.model(observation, action_chunk)
        prediction = torch.where(is_pad.unsqueeze(-1), action_chunk.detach(), prediction)
        return prediction, mu, log_var


_OBSERVATION = "peer_observation"  # internal: the sub-TensorDict ACTLoss hands to the network


class ACTChunkLoss(PeerChunkLoss):
    """TorchRL's :class:`~torchrl.objectives.ACTLoss` on RPT's fine-tuning batches.

    Consumes the batches of :func:`~rpt_torchrl.train.windows.context_windows` as they are:
    the context windows, the absolute target chunk ``("vla_action", "chunk")`` ``[*B, H, A]``
    and ``action_is_pad`` ``[*B, H]``. Targets are standardized with the actor's action
    statistics; ``ACTLoss`` then computes L1 + ``kl_weight`` · KL on the actor's own
    ``ACTModel`` parameters (shared, not copied).

    Padding: ``ACTLoss`` takes no mask, so padded steps are (1) replaced by the last valid
    action before they reach the CVAE encoder (what ``ActionChunkTransform`` writes there
    anyway; ``ACTModel`` has no key-padding mask) and (2) given an L1 of zero: the
    reconstruction is ``(|pred - target| · valid).mean()`` over all ``B·H·A`` entries, as in
    ACT's reference code (TorchRL's ``BCLoss`` would divide by the valid count instead). What a
    padded step holds cannot change the loss.

    Output: ``"loss_act"`` (the objective, differentiable; the only ``loss_*`` entry, so summing
    ``loss_*`` entries gives it) and, detached for logging, ``"reconstruction"`` and ``"kl"``
    (unweighted). The input is never written to.

    Args:
        actor: the :class:`ACTChunkActor` to train.

    Keyword Args:
        kl_weight: β. Defaults to ``None`` (the actor's ``config.kl_weight``, 10 by default).

    Examples:
        >>> from rpt_torchrl.peers import unit_statistics
        >>> from tensordict import TensorDict
        >>> net = ACTChunkNet(ACTConfig(hidden_dim=16, nheads=2), latent_dim=4, n_cams=3, chunk_size=5)
        >>> net.inputs.set_statistics(unit_statistics(latent_dim=4))
        >>> loss = ACTChunkLoss(ACTChunkActor(net))
        >>> batch = TensorDict({"context": {"latent": torch.randn(2, 1, 3, 4), "state": torch.randn(2, 1, 8)},
        ...                     "vla_action": {"chunk": torch.randn(2, 5, 8)},
        ...                     "action_is_pad": torch.zeros(2, 5, dtype=torch.bool)}, [2])
        >>> out = loss(batch)
        >>> out["loss_act"].backward()
        >>> sorted(out.keys())
        ['kl', 'loss_act', 'reconstruction']
    """

    def __init__(self, actor: ACTChunkActor, *, kl_weight: float | None = None) -> None:
        super().__init__(actor)
        kl_weight = actor.config.kl_weight if kl_weight is None else float(kl_weight)
        if not kl_weight >= 0:
            raise ValueError(f"kl_weight must be >= 0; got {kl_weight}.")
        network = TensorDictModule(_PadMaskedACT(actor.net.model),
                                   in_keys=[("observation", "vector"), ("observation", "is_pad"), "action_chunk"],
                                   out_keys=["action_pred", "mu", "log_var"])
        self.act_loss = ACTLoss(network, kl_weight=kl_weight)
        self.act_loss.set_keys(observation=_OBSERVATION, action_chunk=CHUNK_KEY)

    @property
    def kl_weight(self) -> float:
        return self.act_loss.kl_weight

    @property
    def out_keys(self) -> list[str]:
        return ["loss_act", "reconstruction", "kl"]

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        observation, target, is_pad = self.standardized_batch(tensordict)
        batch = observation.shape[:-1]
        inner = TensorDict({_OBSERVATION: TensorDict({"vector": observation, "is_pad": is_pad}, batch),
                            CHUNK_KEY: target}, batch)
        out = self.act_loss(inner)
        return TensorDict({"loss_act": out["loss_act"], "reconstruction": out["loss_reconstruction"],
                           "kl": out["loss_kl"]}, [])
