"""Behaviour cloning of an action-chunk actor on encoded demonstrations (``rpt-torchrl finetune``)."""

from __future__ import annotations

import logging
import os
import pathlib
import warnings
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.objectives import BCLoss

from rpt_torchrl.data.encoded import check_same_encoder, input_statistics, load_embodiments
from rpt_torchrl.device import resolve_device, to_device
from rpt_torchrl.keys import ACTION_IS_PAD_KEY, CHUNK_KEY, EPISODE_KEY, LATENT_KEY
from rpt_torchrl.models import (
    ActionChunkActor,
    Embodiment,
    RPTConfig,
    SensorimotorTransformer,
    StandardizedSquaredError,
    embodiment_config,
    transfer_stems,
)
from rpt_torchrl.models.freeze import Trainable
from rpt_torchrl.peers import PEER_CONFIGS, ACTConfig, DiffusionConfig, build_peer, peer_from_record, peer_record
from rpt_torchrl.train.checkpoint import load_checkpoint
from rpt_torchrl.train.distributed import DistInfo
from rpt_torchrl.train.loop import TrainConfig, fit
from rpt_torchrl.train.pretrain import pretrained_embodiments, pretrained_model, pretrained_views
from rpt_torchrl.train.windows import context_windows, episode_windows, select_episodes, steps_per_epoch

log = logging.getLogger(__name__)

SCRATCH = "scratch"
METHODS = ("rpt", *PEER_CONFIGS)
"""The fine-tuning methods: RPT's :class:`~rpt_torchrl.models.ActionChunkActor` (pre-trained or
from scratch) and its peers, TorchRL's ACT and diffusion policy (:mod:`rpt_torchrl.peers`)."""


def demo_split(data: TensorDictBase, episodes: int | None, val_fraction: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The first ``episodes`` episode ids for training; validation ids from the episodes after them.

    Taking the first ``N`` (not a random ``N``) makes sample-complexity runs nested: the 50-demo
    set is inside the 100-demo set. Validation never takes demonstrations from training: it
    uses ``val_fraction`` of ``N`` from the remaining episodes, when there are any.
    """
    ids = torch.unique(data.get(EPISODE_KEY))
    if episodes is not None:
        if not 1 <= episodes <= len(ids):
            raise ValueError(f"episodes={episodes}: the data has {len(ids)} episodes; use 1..{len(ids)}.")
        train, rest = ids[:episodes], ids[episodes:]
    elif val_fraction > 0 and len(ids) > 1:
        n_val = max(1, round(val_fraction * len(ids)))
        train, rest = ids[:-n_val], ids[-n_val:]
    else:
        train, rest = ids, ids[:0]
    n_val = min(len(rest), max(1, round(val_fraction * len(train)))) if val_fraction > 0 else 0
    return train, rest[:n_val]


def match_embodiment(pretrained: Sequence[Embodiment], target: Embodiment, *, where: Any) -> Embodiment | None:
    """The pre-trained robot that ``target`` is, or ``None`` for a robot the pre-training never saw.

    The robot of the same recorded name; where either side records no robot (datasets and
    checkpoints from before robots were recorded), the first robot with the same state and action
    sizes and as many cameras.

    Raises:
        ValueError: the robot of that name was pre-trained with other state or action sizes.

    Examples:
        >>> franka = Embodiment("franka", ("hand", "left", "right"), 8, 8, robot="franka")
        >>> aloha = Embodiment("aloha", ("top",), 14, 14, robot="aloha")
        >>> match_embodiment([franka, aloha], Embodiment("aloha", ("top", "left_wrist"), 14, 14, robot="aloha"),
        ...                  where="runs/pre").name
        'aloha'
        >>> match_embodiment([franka], aloha, where="runs/pre") is None
        True
    """
    for embodiment in pretrained:
        if embodiment.robot is not None and embodiment.robot == target.robot:
            if embodiment.sizes() != target.sizes():
                raise ValueError(f"{where} pre-trained robot {target.robot!r} with state/action sizes "
                                 f"{embodiment.sizes()}, this data has {target.sizes()}: record another robot name "
                                 "in the data's meta.json, or fine-tune on data of the pre-trained sizes.")
            return embodiment
    for embodiment in pretrained:
        if (embodiment.robot is None or target.robot is None) and embodiment.sizes() == target.sizes() \
                and len(embodiment.cameras) == len(target.cameras):
            return embodiment
    return None


def pretrained_network(payload: Mapping[str, Any], target: Embodiment, *, statistics: dict, trainable: Trainable,
                       where: Any) -> tuple[SensorimotorTransformer, dict[str, Any]]:
    """Robot ``target``'s network from a pre-training run, and which of its stems were pre-trained.

    A robot the run has, with the same cameras: its model as saved (statistics included). Anything
    else (an unseen robot, other cameras): a fresh model for ``target`` with the shared trunk, every
    camera stem the run has by name and, for a seen robot, its state and action stems and
    statistics (:func:`~rpt_torchrl.models.transfer_stems`); the rest starts fresh, with the
    fine-tuning data's ``statistics``.

    Args:
        payload: the pre-training checkpoint (:func:`~rpt_torchrl.train.load_checkpoint`).
        target: the fine-tuning data's robot.

    Keyword Args:
        statistics: the fine-tuning data's input statistics, for fresh stems.
        trainable: what fine-tuning trains (:func:`~rpt_torchrl.models.set_trainable`).
        where: the run, for messages.

    Raises:
        ValueError: a stem would start fresh but ``trainable`` freezes it (it would stay random).
    """
    init = where
    embodiments = pretrained_embodiments(payload)
    matched = match_embodiment(embodiments, target, where=init)
    by_position = matched is not None and matched.robot is None  # a run that named no robot: cameras by position
    if matched is not None and (matched.cameras == target.cameras or by_position):
        net = pretrained_model(payload, embodiment=matched.name if len(embodiments) > 1 else None, where=init).net
        loaded = ["trunk", "positions", *[f"camera:{c}" for c in net.config.cameras], "state", "action", "statistics"]
        return net, {"embodiment": matched.name, "loaded": loaded, "fresh": []}
    config = target.config(RPTConfig.from_dict(payload["model_config"]))
    net = SensorimotorTransformer(config)
    net.set_statistics(statistics)
    stems = transfer_stems(net, pretrained_views(payload), {e.name: e for e in embodiments},
                           same_robot=matched.name if matched is not None else None)
    new = [stem for stem in stems["fresh"] if stem != "statistics"]
    if new and trainable != "all":
        robot = target.robot or target.name
        raise ValueError(f"--trainable {trainable}: {init} has no pre-trained {', '.join(new)} for robot {robot!r} "
                         f"(cameras {list(target.cameras)}), and a frozen new stem stays random: fine-tune with "
                         "--trainable all, or pre-train on this robot's data.")
    if matched is None:
        log.info("%s never saw robot %r: fresh %s on the pre-trained trunk", init, target.robot, ", ".join(new))
    return net, {"embodiment": matched.name if matched is not None else None, **stems}


def build_actor(init: str | os.PathLike, *, latent_dim: int, statistics: dict, trainable: Trainable,
                model_config: RPTConfig | None, chunk_size: int | None, encoder: Mapping[str, Any] | None,
                mask_past: Sequence[str] = (), embodiment: Embodiment | None = None,
                ) -> tuple[ActionChunkActor, dict[str, Any]]:
    """An actor on a pre-trained trunk (``init`` = a pre-training run) or a fresh one (``"scratch"``).

    ``encoder`` is the fine-tuning data's ``meta["encoder"]``: a pre-trained trunk whose run
    recorded another encoder (sha256 or pooling) is refused, even at the same latent width.
    ``embodiment`` is the fine-tuning data's robot (cameras, sizes; default: RPT's Franka, or
    ``model_config``'s): a pre-trained run gives that robot's stems (:func:`pretrained_network`),
    recorded in ``origin["stems"]``.
    """
    if embodiment is None:
        embodiment = Embodiment.of_config(model_config or RPTConfig())
    if str(init) == SCRATCH:
        config = embodiment_config(model_config or RPTConfig(), embodiment).replace(latent_dim=latent_dim)
        net = SensorimotorTransformer(config)
        net.set_statistics(statistics)
        origin = {"init": SCRATCH}
    else:
        if model_config is not None:
            raise ValueError("model_config applies to --init scratch only: a pre-trained run brings its own.")
        payload = load_checkpoint(init, kind="pretrain")
        check_same_encoder(payload.get("data", {}).get("encoder"), encoder, where=init)
        pretrained_latent = RPTConfig.from_dict(payload["model_config"]).latent_dim
        if pretrained_latent != latent_dim:
            raise ValueError(f"the pre-trained model reads {pretrained_latent}-dim latents, the fine-tuning data "
                             f"has {latent_dim}: encode both with the same encoder.")
        net, stems = pretrained_network(payload, embodiment, statistics=statistics, trainable=trainable, where=init)
        origin = {"init": str(pathlib.Path(init).resolve()), "stems": stems}
    return ActionChunkActor(net, chunk_size=chunk_size, trainable=trainable, mask_past=mask_past), origin


def bc_loss(actor) -> BCLoss:
    """TorchRL's ``BCLoss`` on the chunk, padded steps excluded, errors in action standard deviations.

    ``actor`` is any chunk actor of ours (RPT's or a peer's): the common held-out measure of
    every arm, on the chunk the actor executes (a peer's in eval mode: ACT at ``z = 0``, the
    diffusion policy's sampled chunk), under the interaction type it is evaluated with
    (:func:`~rpt_torchrl.evaluate.policy_exploration`: the loss's ``deterministic_sampling_mode``).
    """
    from rpt_torchrl.evaluate import EXPLORATIONS, policy_exploration

    with warnings.catch_warnings():
        # TorchRL's LossModule warns about a target-network attribute BCLoss never uses.
        warnings.filterwarnings("ignore", message="The name target_actor_network_params")
        loss = BCLoss(actor, loss_function=StandardizedSquaredError(action_statistics(actor).std))
    loss.set_keys(action=CHUNK_KEY, pad_mask=ACTION_IS_PAD_KEY)
    loss.deterministic_sampling_mode = EXPLORATIONS[policy_exploration(actor)]
    return loss


def action_statistics(actor) -> torch.nn.Module:
    """The action :class:`~rpt_torchrl.models.normalization.Standardizer` of any chunk actor of ours."""
    if isinstance(actor, ActionChunkActor):
        return actor.net.tokenizer.action_norm
    return actor.net.inputs.action_norm


@torch.no_grad()
def mean_loss(loss_module: torch.nn.Module, windows: TensorDictBase, *, batch_size: int = 256,
              loss_key: str = "loss_bc") -> float:
    """The loss averaged over every window (in batches of ``batch_size``; the windows are not modified)."""
    total = 0.0
    for start in range(0, windows.shape[0], batch_size):
        batch = windows[start:start + batch_size].clone()
        total += float(loss_module(batch)[loss_key]) * batch.shape[0]
    return total / windows.shape[0]


def load_actor(run: str | os.PathLike) -> tuple[torch.nn.Module, dict[str, Any]]:
    """The fine-tuned actor of a run (in eval mode) and the run's checkpoint fields (``encoder``, ...).

    The actor is an :class:`~rpt_torchrl.models.ActionChunkActor` or, for ``method`` ``act`` /
    ``diffusion``, the peer's actor; :func:`actor_inputs` says what its env must provide.
    """
    payload = load_checkpoint(run, kind="finetune")
    method = payload.get("method", "rpt")  # runs from before the peers are RPT's
    if method == "rpt":
        config = RPTConfig.from_dict(payload["model_config"])
        actor = ActionChunkActor(SensorimotorTransformer(config), chunk_size=payload["chunk_size"],
                                 trainable=payload["trainable"], mask_past=payload.get("mask_past", ()))
    else:
        actor = peer_from_record(payload["peer"])
    actor.load_state_dict(payload["model"])
    return actor.eval(), payload


def actor_inputs(payload: Mapping[str, Any]) -> tuple[tuple[str, ...], int]:
    """``(cameras, context_length)`` of a fine-tuned run: the latents and window its env must build."""
    if payload.get("method", "rpt") == "rpt":
        config = RPTConfig.from_dict(payload["model_config"])
        return tuple(config.cameras), config.context_length
    return tuple(payload["cameras"]), int(payload["context_length"])


def finetune(
    data: str | os.PathLike | Sequence[str | os.PathLike],
    out: str | os.PathLike,
    *,
    method: str = "rpt",
    init: str | os.PathLike = SCRATCH,
    trainable: Trainable = "all",
    episodes: int | None = None,
    chunk_size: int | None = None,
    mask_past: Sequence[str] = (),
    model_config: RPTConfig | None = None,
    peer_config: ACTConfig | DiffusionConfig | None = None,
    train_config: TrainConfig | None = None,
    resume: bool = False,
    stop_after: int | None = None,
    progress: bool = True,
    device: str | torch.device = "auto",
) -> dict[str, Any]:
    """Fine-tunes a chunk actor by behaviour cloning on demonstrations; returns the summary.

    ``method="rpt"``: an :class:`~rpt_torchrl.models.ActionChunkActor` (pre-trained with
    ``init=RUN`` or from scratch) with TorchRL's ``BCLoss``. ``"act"`` / ``"diffusion"``: TorchRL's
    ACT (``ACTLoss``) or diffusion policy (``DiffusionBCLoss``) on the same latents and state at
    the current step (:mod:`rpt_torchrl.peers`). Every arm samples the same windows, predicts the
    same chunk and is validated on the same held-out ``bc_loss`` (standardized squared error of
    the chunk it executes); a peer also reports its own objective as ``objective``.

    One sample per demonstration step (targets at every step, the first ``T-1`` included, with
    the context padded as at execution); an epoch is one pass over the training steps.

    The robot is the data's (:func:`~rpt_torchrl.data.encoded.load_embodiments`: its cameras and
    state and action sizes read from the data). From a run pre-trained on several robots the actor
    gets the shared trunk and this robot's stems; a robot or camera the run never saw gets fresh
    stems on the pre-trained trunk (:func:`pretrained_network`), listed in the summary's ``stems``.

    Args:
        data: encoded demonstration datasets, of one robot.
        out: the run directory.

    Keyword Args:
        method: ``"rpt"``, ``"act"`` or ``"diffusion"`` (:data:`METHODS`). Defaults to ``"rpt"``.
        init: a pre-training run directory (of this robot, of several, or of others), or
            ``"scratch"`` (peers: always scratch). Defaults to ``"scratch"``.
        trainable: ``"all"``, ``"head"`` or the number of last blocks to train (RPT only).
            Defaults to ``"all"``.
        episodes: use the first ``N`` demonstrations. Defaults to ``None`` (all but the
            validation share).
        chunk_size: actions per prediction. Defaults to ``None`` (the model config's, 16).
        mask_past: modalities hidden at the past steps of the context (RPT only, see
            :class:`~rpt_torchrl.models.ActionChunkActor`). Defaults to ``()`` (none).
        model_config: the architecture for RPT with ``init="scratch"``. Defaults to ``None``
            (:class:`RPTConfig`'s).
        peer_config: a peer's :class:`~rpt_torchrl.peers.ACTConfig` / :class:`~rpt_torchrl.peers.DiffusionConfig`.
            Defaults to ``None`` (its defaults).
        train_config, resume, stop_after, progress: as in :func:`~rpt_torchrl.train.pretrain`.
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:K`` (:func:`~rpt_torchrl.device.resolve_device`):
            where the actor trains (batches are drawn on the CPU and moved there); recorded in the
            summary, not in the run's identity. Defaults to ``"auto"`` (CUDA when there is one).
    """
    device = resolve_device(device)
    if method not in METHODS:
        raise ValueError(f"method={method!r} is unknown; choose one of {list(METHODS)}.")
    if method != "rpt":
        _check_peer_options(method, init=init, trainable=trainable, mask_past=mask_past, model_config=model_config)
    elif peer_config is not None:
        raise ValueError("peer_config configures --method act|diffusion; RPT's architecture is model_config.")
    train_config = train_config or TrainConfig()
    groups = load_embodiments(data)
    if len(groups) > 1:
        raise ValueError(f"fine-tuning takes one robot's data; the datasets hold robots "
                         f"{[g.embodiment.robot for g in groups]}: fine-tune on each robot's data apart.")
    (embodiment, data_td, data_info), = groups
    train_ids, val_ids = demo_split(data_td, episodes, train_config.val_fraction)
    train_td = select_episodes(data_td, train_ids)
    torch.manual_seed(train_config.seed)
    latent_dim, n_cams = data_td.get(LATENT_KEY).shape[-1], data_td.get(LATENT_KEY).shape[-2]
    statistics = input_statistics(train_td)
    extra: dict[str, Any] = {"method": method}
    if method == "rpt":
        actor, origin = build_actor(init, latent_dim=latent_dim, statistics=statistics, trainable=trainable,
                                    model_config=model_config, chunk_size=chunk_size, mask_past=mask_past,
                                    encoder=data_info["encoder"], embodiment=embodiment)
        config = actor.config
        if n_cams != len(config.cameras):
            raise ValueError(f"the data has {n_cams} cameras, the model {config.cameras}.")
        loss = bc_loss(actor.to(device))
        context = config.context_length
        identity = {"model_config": config.to_dict(), "train_config": train_config.to_dict(),
                    "data": data_info["paths"], "init": origin["init"], "trainable": str(trainable),
                    "episodes": episodes, "chunk_size": actor.chunk_size}
        if actor.mask_past:  # absent when empty: runs from before the option resume unchanged
            identity["mask_past"] = list(actor.mask_past)
        extra.update(model_config=config.to_dict(), mask_past=list(actor.mask_past), embodiment=embodiment.to_dict())
        if "stems" in origin:  # which stems the pre-training gave, which start fresh
            extra.update(stems=origin["stems"])
    else:
        actor, loss = build_peer(method, latent_dim=latent_dim, n_cams=n_cams, state_dim=embodiment.state_dim,
                                 action_dim=embodiment.action_dim, chunk_size=chunk_size or RPTConfig().chunk_size,
                                 statistics=statistics, config=peer_config)
        actor.to(device)
        origin = {"init": SCRATCH}
        context = 1  # a peer reads the current step only
        cameras = (data_info["encoder"] or {}).get("cameras") or list(RPTConfig().cameras[:n_cams])
        identity = {"method": method, "peer": peer_record(actor), "train_config": train_config.to_dict(),
                    "data": data_info["paths"], "episodes": episodes}
        extra.update(peer=peer_record(actor), cameras=list(cameras), context_length=context)
    n = train_td.shape[0]
    loss.to(device)  # its own buffers (the error's scale); its parameters are the actor's, moved above
    if not {id(p) for p in loss.parameters()} <= {id(p) for p in actor.parameters()}:
        raise RuntimeError(f"the {method} loss no longer holds the actor's parameters after the move to {device}.")

    def sample() -> TensorDictBase:
        return to_device(context_windows(train_td, torch.randint(n, (train_config.batch_size,)), context=context,
                                         chunk=actor.chunk_size), device)

    val_windows = episode_windows(data_td, val_ids, context=context, chunk=actor.chunk_size) if len(val_ids) else None
    if val_windows is not None:
        val_windows = val_windows.to(device)
    held_out = loss if method == "rpt" else bc_loss(actor).to(device)

    def validate() -> dict[str, float]:
        if method == "rpt":
            return {"bc_loss": mean_loss(loss, val_windows)}
        # A peer's figures are random (ACT's z, diffusion noise): a fixed stream, apart from training's.
        with torch.random.fork_rng():
            torch.manual_seed(0)
            return {"bc_loss": mean_loss(held_out, val_windows),
                    "objective": mean_loss(loss, val_windows, loss_key=loss.out_keys[0])}

    def plot(history: dict[str, Any], run: pathlib.Path) -> None:
        from rpt_torchrl.viz import plot_curves, smoothed

        name = "BC loss" if method == "rpt" else f"{method} objective"
        series = {f"train ({name})": smoothed(history["train"])}
        if history["val"]:
            series["validation (BC loss)"] = ([v["step"] for v in history["val"]], [v["bc_loss"] for v in history["val"]])
        arm = f"{origin['init']}, trainable={trainable}" if method == "rpt" else method
        plot_curves(series, run / "curves.png", title=f"fine-tuning ({arm})")

    trainable_params = [(name, p) for name, p in actor.named_parameters() if p.requires_grad]
    summary = fit(
        kind="finetune", loss_module=loss, named_parameters=trainable_params, sample=sample,
        steps_per_epoch=steps_per_epoch(n, train_config.batch_size), config=train_config, out=out,
        identity=identity, model_state=actor.state_dict, load_model_state=actor.load_state_dict,
        extra={**extra, "chunk_size": actor.chunk_size, "trainable": trainable, "init": origin["init"],
               "data": data_info, "encoder": data_info["encoder"],
               "demos": {"train": train_ids.tolist(), "val": val_ids.tolist()}},
        validate=validate if val_windows is not None else None, plot=plot, resume=resume,
        stop_after=stop_after, progress=progress, dist_info=DistInfo(device=device),
    )
    summary.update(method=method, train_episodes=len(train_ids), val_episodes=len(val_ids), init=origin["init"],
                   trainable=str(trainable), trainable_parameters=sum(p.numel() for _, p in trainable_params))
    if "stems" in origin:
        summary.update(stems=origin["stems"])
    return summary


def _check_peer_options(method: str, *, init, trainable, mask_past, model_config) -> None:
    """A peer trains from scratch, whole, on the current step: RPT-only options are refused."""
    if str(init) != SCRATCH:
        raise ValueError(f"--init {init}: method={method!r} trains from scratch (pre-training is RPT's); "
                         "drop --init or pass --init scratch.")
    if str(trainable) != "all":
        raise ValueError(f"--trainable {trainable}: method={method!r} trains every parameter; drop --trainable.")
    if tuple(mask_past):
        raise ValueError(f"--mask-past: method={method!r} reads the current step only; drop --mask-past.")
    if model_config is not None:
        raise ValueError(f"--config sets RPT's architecture; method={method!r} takes its own (peer_config).")
