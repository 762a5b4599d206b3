"""RPT's peers: TorchRL's ACT and diffusion policy on RPT's inputs and outputs, for comparisons.

Both read what RPT's actor reads at the current step (the frozen camera latents and the state
of ``("context", …)``), standardized with the dataset's statistics, and write what it writes
(the absolute chunk ``("vla_action", "chunk")`` ``[*B, H, 8]``); both losses consume the same
fine-tuning batches (:func:`~rpt_torchrl.train.windows.context_windows`). So the three arms
differ only in the method. :func:`build_peer` makes an (actor, loss) pair;
:func:`peer_record` and :func:`peer_from_record` save and rebuild an actor's architecture.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import torch
from torchrl.objectives import LossModule

from rpt_torchrl.keys import ACTION_DIM, STATE_DIM
from rpt_torchrl.peers.act import ACTChunkActor, ACTChunkLoss, ACTChunkNet, ACTConfig
from rpt_torchrl.peers.diffusion import (
    ChunkScoreNetwork,
    DiffusionChunkActor,
    DiffusionChunkLoss,
    DiffusionChunkNet,
    DiffusionConfig,
)
from rpt_torchrl.peers.inputs import PeerChunkActor, PeerChunkLoss, PeerInputs, hold_last_valid, unit_statistics

PEER_CONFIGS: dict[str, type] = {"act": ACTConfig, "diffusion": DiffusionConfig}
"""The peer methods and their config classes."""

STEP_BUDGETS: dict[str, int] = {"act": 1, "diffusion": 16}
"""How many times the RPT arms' fine-tuning steps each peer trains where the arms are compared
(``rpt-torchrl pipeline``; the experiment grids' ``--diffusion-budget``): the budget searches' choice,
so that no peer is compared at a budget tuned for RPT. ACT at its defaults and RPT's steps (held-out
BC loss 0.117 against RPT's 0.087, ``results/peer_search/pick/``); the diffusion policy 16× (16 128
steps on 100 pick demos: held-out 0.097 sampled, as it runs, against 2.14 at 1× and 0.232 at 4×, and 20/50
validation layouts: ``results/peer_search/pick/rescored/``, ``results/diffusion_sampler/pick_16x/``)."""

PeerActor = ACTChunkActor | DiffusionChunkActor


def _parts(method: str) -> tuple[type, type, type]:
    if method == "act":
        return ACTChunkNet, ACTChunkActor, ACTChunkLoss
    if method == "diffusion":
        return DiffusionChunkNet, DiffusionChunkActor, DiffusionChunkLoss
    raise ValueError(f"method={method!r} is not a peer; choose one of {sorted(PEER_CONFIGS)} "
                     "(RPT itself is rpt_torchrl.models.ActionChunkActor).")


def build_peer(
    method: str,
    *,
    latent_dim: int,
    n_cams: int,
    state_dim: int = STATE_DIM,
    action_dim: int = ACTION_DIM,
    chunk_size: int = 16,
    statistics: Mapping[str, Mapping[str, torch.Tensor]] | None,
    config: ACTConfig | DiffusionConfig | None = None,
) -> tuple[PeerActor, LossModule]:
    """A peer actor and its loss, sharing parameters and statistics.

    Args:
        method: ``"act"`` or ``"diffusion"``.

    Keyword Args:
        latent_dim: one camera latent's size (the encoded dataset's ``D``).
        n_cams: cameras per step.
        state_dim: state size. Defaults to ``8``.
        action_dim: action size. Defaults to ``8``.
        chunk_size: actions per prediction ``H``. Defaults to ``16`` (RPT's).
        statistics: ``{"latent"|"state"|"action": {"mean", "std"}}`` of the training data
            (:func:`~rpt_torchrl.data.encoded.input_statistics`), stored in the actor's state
            dict; ``None`` leaves the identity, for an actor whose state dict is loaded next.
        config: the method's :class:`ACTConfig` or :class:`DiffusionConfig`. Defaults to
            ``None`` (its defaults).

    Returns:
        ``(actor, loss)``: the actor is in training mode (``eval()`` it for rollouts); the
        loss trains the actor's parameters (``actor.parameters()`` are the ones to optimize).

    Examples:
        >>> stats = unit_statistics(latent_dim=4)
        >>> actor, loss = build_peer("act", latent_dim=4, n_cams=3, chunk_size=5, statistics=stats,
        ...                          config=ACTConfig(hidden_dim=16, nheads=2))
        >>> type(actor).__name__, type(loss).__name__, actor.in_keys
        ('ACTChunkActor', 'ACTChunkLoss', [('context', 'latent'), ('context', 'state')])
        >>> build_peer("bc", latent_dim=4, n_cams=3, statistics=stats)  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        ValueError: method='bc' is not a peer; choose one of ['act', 'diffusion'] ...
    """
    net_cls, actor_cls, loss_cls = _parts(method)
    config = PEER_CONFIGS[method]() if config is None else config
    if not isinstance(config, PEER_CONFIGS[method]):
        raise TypeError(f"method={method!r} takes a {PEER_CONFIGS[method].__name__}, got {type(config).__name__}.")
    net = net_cls(config, latent_dim=latent_dim, n_cams=n_cams, state_dim=state_dim, action_dim=action_dim,
                  chunk_size=chunk_size)
    if statistics is not None:
        net.inputs.set_statistics(statistics)
    actor = actor_cls(net)
    return actor, loss_cls(actor)


def peer_record(actor: PeerActor) -> dict[str, Any]:
    """JSON-ready fields that rebuild ``actor``'s architecture (a checkpoint's ``"peer"`` entry).

    The weights and statistics are in ``actor.state_dict()``.

    Examples:
        >>> actor, _ = build_peer("diffusion", latent_dim=4, n_cams=3, chunk_size=5, statistics=None)
        >>> record = peer_record(actor)
        >>> record["method"], record["chunk_size"], record["config"]["num_steps"]
        ('diffusion', 5, 100)
    """
    if not isinstance(actor, (ACTChunkActor, DiffusionChunkActor)):
        raise TypeError(f"peer_record takes an ACTChunkActor or DiffusionChunkActor, got {type(actor).__name__}.")
    inputs = actor.net.inputs
    return {"method": actor.method, "config": actor.config.to_dict(), "latent_dim": inputs.latent_dim,
            "n_cams": inputs.n_cams, "state_dim": inputs.state_dim, "action_dim": inputs.action_dim,
            "chunk_size": actor.chunk_size}


def peer_from_record(record: Mapping[str, Any]) -> PeerActor:
    """The actor of a :func:`peer_record`, with identity statistics: load its state dict next.

    Examples:
        >>> actor, _ = build_peer("act", latent_dim=4, n_cams=3, chunk_size=5, statistics=unit_statistics(latent_dim=4),
        ...                       config=ACTConfig(hidden_dim=16, nheads=2))
        >>> again = peer_from_record(peer_record(actor))
        >>> again.load_state_dict(actor.state_dict())
        <All keys matched successfully>
    """
    fields = dict(record)
    method = fields.pop("method", None)
    _parts(method)
    config = PEER_CONFIGS[method].from_dict(fields.pop("config"))
    net_cls, actor_cls, _ = _parts(method)
    return actor_cls(net_cls(config, **fields))


__all__ = [
    "ACTChunkActor", "ACTChunkLoss", "ACTChunkNet", "ACTConfig", "ChunkScoreNetwork", "DiffusionChunkActor",
    "DiffusionChunkLoss", "DiffusionChunkNet", "DiffusionConfig", "PEER_CONFIGS", "PeerActor", "PeerChunkActor", "PeerChunkLoss",
    "PeerInputs", "STEP_BUDGETS",
    "build_peer", "hold_last_valid", "peer_from_record", "peer_record", "unit_statistics",
]
