"""Masked sensorimotor pre-training on encoded trajectory datasets (``rpt-torchrl pretrain``)."""

from __future__ import annotations

import dataclasses
import logging
import os
import pathlib
from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from rpt_torchrl.data.encoded import EmbodimentData, input_statistics, load_embodiments
from rpt_torchrl.device import to_device
from rpt_torchrl.errors import CheckpointError
from rpt_torchrl.keys import EPISODE_KEY, LATENT_KEY
from rpt_torchrl.models import (
    Embodiment,
    MaskedSensorimotorModel,
    MultiEmbodimentTransformer,
    RPTConfig,
    SensorimotorTransformer,
    embodiment_config,
)
from rpt_torchrl.objectives import MaskedPredictionLoss, MixedEmbodimentLoss
from rpt_torchrl.train.checkpoint import load_checkpoint
from rpt_torchrl.train.distributed import DistInfo, init_distributed, unwrap, wrap_ddp
from rpt_torchrl.train.loop import TrainConfig, fit
from rpt_torchrl.train.windows import (
    batch_shares,
    num_windows,
    select_episodes,
    split_episodes,
    steps_per_epoch,
    tiled_windows,
    window_buffer,
)

log = logging.getLogger(__name__)

VALIDATION_MASK_SEED = 1234
"""Validation masks are drawn from this seed every time, so epochs compare on the same masks."""


def build_model(config: RPTConfig, statistics: dict | None = None) -> MaskedSensorimotorModel:
    net = SensorimotorTransformer(config)
    if statistics is not None:
        net.set_statistics(statistics)
    return MaskedSensorimotorModel(net)


def pretrained_embodiments(payload: Mapping[str, Any]) -> list[Embodiment]:
    """The robots of a pre-training checkpoint, in order (``payload["embodiments"]``).

    Checkpoints written before pre-training across robots record none: their one robot is
    the one their ``model_config`` describes, named ``"robot"``, its robot unrecorded.
    """
    records = payload.get("embodiments")
    if records:
        return [Embodiment.from_dict(r) for r in records]
    return [Embodiment.of_config(RPTConfig.from_dict(payload["model_config"]))]


def pretrained_views(payload: Mapping[str, Any]) -> dict[str, dict[str, torch.Tensor]]:
    """Each robot's single-robot state dict in a pre-training checkpoint, by embodiment name.

    One robot: the checkpoint's ``model`` itself (a :class:`SensorimotorTransformer`'s state
    dict, as before pre-training across robots). Several: ``model`` is a
    :class:`~rpt_torchrl.models.MultiEmbodimentTransformer`'s, each view under ``views.<name>.``.
    """
    embodiments = pretrained_embodiments(payload)
    if len(embodiments) == 1:
        return {embodiments[0].name: dict(payload["model"])}
    views = {}
    for embodiment in embodiments:
        prefix = f"views.{embodiment.name}."
        views[embodiment.name] = {k[len(prefix):]: v for k, v in payload["model"].items() if k.startswith(prefix)}
    return views


def load_pretrained(run: str | os.PathLike, *, embodiment: str | None = None) -> MaskedSensorimotorModel:
    """The masked model saved in a pre-training run (``RUN/`` or ``RUN/checkpoint.pt``), with its statistics.

    A run pre-trained on several robots holds one model per robot on a shared trunk: name
    the robot (its embodiment name, as :func:`pretrained_embodiments` lists them).

    Keyword Args:
        embodiment: the robot whose model to load. Defaults to ``None`` (the run's only robot).

    Raises:
        CheckpointError: the run holds several robots and ``embodiment`` names none of them.

    Examples:
        >>> model = load_pretrained("runs/pretrain")  # doctest: +SKIP
        >>> model.config.hidden_dim  # doctest: +SKIP
        192
        >>> load_pretrained("runs/two_robots", embodiment="aloha").config.state_dim  # doctest: +SKIP
        14
    """
    return pretrained_model(load_checkpoint(run, kind="pretrain"), embodiment=embodiment, where=run)


def pretrained_model(payload: Mapping[str, Any], *, embodiment: str | None = None,
                     where: Any = "the checkpoint") -> MaskedSensorimotorModel:
    """:func:`load_pretrained` on a checkpoint already read (``where`` names it in errors)."""
    embodiments = {e.name: e for e in pretrained_embodiments(payload)}
    if len(embodiments) == 1 and embodiment in (None, *embodiments):
        model = build_model(RPTConfig.from_dict(payload["model_config"]))  # as before several robots
        model.net.load_state_dict(payload["model"])
        return model
    if embodiment not in embodiments:
        raise CheckpointError(f"{where} was pre-trained on robots {list(embodiments)}, not {embodiment!r}: pass "
                              "embodiment= one of them.")
    model = build_model(embodiments[embodiment].config(RPTConfig.from_dict(payload["model_config"])))
    model.net.load_state_dict(pretrained_views(payload)[embodiment])
    return model


def masked_validation(loss: MaskedPredictionLoss, windows: TensorDictBase, *, batch_size: int) -> dict[str, float]:
    """Masked-reconstruction loss on fixed windows and fixed masks, and the same loss when
    every masked token is predicted as the training mean (the baseline to beat)."""
    model = loss.model
    generator = torch.Generator(device=windows.device).manual_seed(VALIDATION_MASK_SEED)
    tokenizer = unwrap(model.net).tokenizer
    sums: dict[str, float] = {}
    for start in range(0, windows.shape[0], batch_size):
        batch = windows[start:start + batch_size].clone()
        batch.set(model.mask_key, model.sample_mask(batch.shape[0], batch.shape[1], batch.device, generator=generator))
        batch = model(batch)  # a clone of the windows: the model may write its outputs into it
        out = loss.score(batch)
        # Baseline: predict the training mean, i.e. the standardized mean inputs, everywhere.
        mean_inputs = tokenizer.normalize(tokenizer.latent_norm.mean.expand_as(batch.get(model.in_keys[0])),
                                          tokenizer.state_norm.mean.expand_as(batch.get(model.in_keys[1])),
                                          tokenizer.action_norm.mean.expand_as(batch.get(model.in_keys[2])))
        for key, value in zip(model.prediction_keys, mean_inputs):
            batch.set(key, value)
        base = loss.score(batch)
        weight = batch.shape[0]
        for name, value in [("masked_loss", out["total"]), ("mean_baseline", base["total"]),
                            *[(f"mse_{m}", out[f"mse_{m}"]) for m in model.config.modalities]]:
            sums[name] = sums.get(name, 0.0) + float(value) * weight
    return {k: v / windows.shape[0] for k, v in sums.items()}


def plot_pretrain(history: dict[str, Any], out: pathlib.Path) -> None:
    from rpt_torchrl.viz import plot_curves, smoothed

    series = {"train (masked loss)": smoothed(history["train"])}
    hlines = {}
    if history["val"]:
        series["validation (masked loss)"] = ([v["step"] for v in history["val"]], [v["masked_loss"] for v in history["val"]])
        hlines["predict the mean"] = history["val"][-1]["mean_baseline"]
    plot_curves(series, out / "curves.png", title="RPT masked sensorimotor pre-training", hlines=hlines)


def pretrain(
    data: str | os.PathLike | Sequence[str | os.PathLike],
    out: str | os.PathLike,
    *,
    model_config: RPTConfig | None = None,
    train_config: TrainConfig | None = None,
    resume: bool = False,
    stop_after: int | None = None,
    progress: bool = True,
    dist_info: DistInfo | None = None,
    device: str | torch.device = "auto",
) -> dict[str, Any]:
    """Pre-trains the masked sensorimotor model on encoded datasets; returns the run summary.

    Validation holds out ``val_fraction`` of the episodes. Under ``torchrun`` each process
    trains on its own shard of the training episodes with ``DistributedDataParallel``
    (``batch_size`` is the global batch). ``RUN/checkpoint.pt`` holds the model with its
    normalization statistics; load it with :func:`load_pretrained`.

    Datasets of several robots (``meta.json``'s ``robot``; cameras and sizes read from each
    robot's data) train one :class:`~rpt_torchrl.models.MultiEmbodimentTransformer`: a shared
    trunk, camera stems by camera name, state and action stems and statistics per robot, every
    batch holding every robot in proportion to its data (see :func:`_pretrain_robots`; one process).
    One robot's datasets train a :class:`~rpt_torchrl.models.SensorimotorTransformer` exactly as
    before, its sizes and camera names read from the data.

    Args:
        data: encoded dataset directories (``rpt-torchrl encode``), of one robot or several.
        out: the run directory.

    Keyword Args:
        model_config: the model (``latent_dim`` is taken from the data); default :class:`RPTConfig`.
        train_config: optimisation settings; default :class:`TrainConfig`.
        resume: continue the run in ``out`` exactly.
        stop_after: stop after this many steps (then resume); for time-boxed jobs and tests.
        progress: show a progress bar.
        dist_info: process group and device; ``None`` joins the ``torchrun`` group if there is one,
            on ``device``.
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:K`` (:func:`~rpt_torchrl.device.resolve_device`),
            used when ``dist_info`` is ``None``; recorded in the summary, not in the run's identity.
            Defaults to ``"auto"`` (CUDA when there is one).
    """
    info = dist_info or init_distributed(device)
    model_config = model_config or RPTConfig()
    train_config = train_config or TrainConfig()
    groups = load_embodiments(data, cameras=model_config.cameras)
    latent_dim = groups[0].data.get(LATENT_KEY).shape[-1]
    if model_config.latent_dim not in (None, latent_dim):
        raise ValueError(f"model_config.latent_dim={model_config.latent_dim} but the data's latents have "
                         f"{latent_dim} dims: leave latent_dim unset or encode with the matching encoder.")
    model_config = model_config.replace(latent_dim=latent_dim)
    if train_config.batch_size % info.world_size:
        raise ValueError(f"batch_size={train_config.batch_size} is not divisible by the {info.world_size} processes.")
    if len(groups) > 1:
        return _pretrain_robots(groups, out, model_config=model_config, train_config=train_config, resume=resume,
                                stop_after=stop_after, progress=progress, info=info)
    (embodiment, data_td, data_info), = groups
    model_config = embodiment_config(model_config, embodiment)
    embodiment = dataclasses.replace(embodiment, cameras=model_config.cameras)

    train_ids, val_ids = split_episodes(data_td.get(EPISODE_KEY), train_config.val_fraction, seed=train_config.seed)
    train_td = select_episodes(data_td, train_ids)
    statistics = input_statistics(train_td)
    shard = select_episodes(train_td, train_ids[info.rank::info.world_size])
    context = model_config.context_length

    torch.manual_seed(train_config.seed)  # identical initial weights on every process
    model = build_model(model_config, statistics).to(info.device)
    loss = MaskedPredictionLoss(model).to(info.device)
    torch.manual_seed(train_config.seed + 1000 * info.rank + 1)  # each process samples its own windows and masks
    buffer = window_buffer(shard, context=context, windows_per_batch=train_config.batch_size // info.world_size)
    windows_total = num_windows(train_td, context)
    n_steps = steps_per_epoch(windows_total, train_config.batch_size)
    val_windows = tiled_windows(select_episodes(data_td, val_ids), context).to(info.device) if len(val_ids) else None

    net = model.net
    # Validation runs on the main process only, through a model that shares the weights but not
    # the DDP wrapper (whose forward would wait for the other processes).
    val_loss = MaskedPredictionLoss(MaskedSensorimotorModel(net))
    named = list(net.named_parameters())
    model.net = wrap_ddp(net, info)
    identity = {"model_config": model_config.to_dict(), "train_config": train_config.to_dict(),
                "data": data_info["paths"], "world_size": info.world_size}
    summary = fit(
        kind="pretrain", loss_module=loss, named_parameters=named,
        sample=lambda: to_device(buffer.sample(), info.device),
        steps_per_epoch=n_steps, config=train_config, out=out, identity=identity,
        model_state=lambda: net.state_dict(), load_model_state=net.load_state_dict,
        extra={"model_config": model_config.to_dict(), "data": data_info,
               "split": {"train": train_ids.tolist(), "val": val_ids.tolist()},
               "embodiments": [embodiment.to_dict()]},
        validate=(lambda: masked_validation(val_loss, val_windows, batch_size=train_config.batch_size))
        if val_windows is not None else None,
        plot=plot_pretrain, resume=resume, stop_after=stop_after, progress=progress, dist_info=info,
    )
    model.net = net
    summary.update(windows_per_epoch=windows_total, train_episodes=len(train_ids), val_episodes=len(val_ids),
                   parameters=sum(p.numel() for p in net.parameters()),
                   trunk_parameters=sum(p.numel() for p in net.trunk.parameters()))
    return summary


def _pretrain_robots(groups: Sequence[EmbodimentData], out: str | os.PathLike, *, model_config: RPTConfig,
                     train_config: TrainConfig, resume: bool, stop_after: int | None, progress: bool,
                     info: DistInfo) -> dict[str, Any]:
    """Pre-training on several robots: one :class:`MultiEmbodimentTransformer`, batches grouped by robot.

    Every batch holds windows of every robot, ``batch_size`` split in proportion to each robot's
    training windows (:func:`~rpt_torchrl.train.windows.batch_shares`, at least one each), one
    dense ``[B_robot, T]`` group per robot, and :class:`~rpt_torchrl.objectives.MixedEmbodimentLoss`
    averages over all windows. Why this design, and not one robot per batch or padded token sets:
    each step's gradient is the data's own mix of robots (no swings from robot to robot in the
    loss or in AdamW's moments), every stem gets a gradient at every step, and nothing is spent on
    padding tokens (robots have different numbers of tokens per step); the price is one trunk
    call per robot per step, a handful. Statistics, the train/validation split and validation are
    per robot; the validation figures are window-weighted means, with each robot's beside them.
    """
    if info.world_size > 1:
        raise ValueError(f"pre-training across robots runs in one process ({len(groups)} robots given under torchrun "
                         f"with {info.world_size} processes): run it without torchrun, or one robot's data per run.")
    default = RPTConfig()
    if tuple(model_config.cameras) != default.cameras or model_config.modality_weights is not None or \
            (model_config.state_dim, model_config.action_dim) != (default.state_dim, default.action_dim):
        raise ValueError("with several robots each robot's cameras, state and action sizes come from its data "
                         "(meta.json's cameras, the stored steps) and the modality weights are uniform: drop "
                         "cameras, state_dim, action_dim and modality_weights from --config.")
    context = model_config.context_length
    embodiments = [g.embodiment for g in groups]
    parts: dict[str, dict[str, Any]] = {}
    for group in groups:
        train_ids, val_ids = split_episodes(group.data.get(EPISODE_KEY), train_config.val_fraction,
                                            seed=train_config.seed)
        train_td = select_episodes(group.data, train_ids)
        parts[group.embodiment.name] = {
            "train": train_td, "train_ids": train_ids, "val_ids": val_ids,
            "val": tiled_windows(select_episodes(group.data, val_ids), context).to(info.device) if len(val_ids) else None,
            "windows": num_windows(train_td, context), "statistics": input_statistics(train_td)}

    torch.manual_seed(train_config.seed)
    net = MultiEmbodimentTransformer(model_config, embodiments)
    for name, part in parts.items():
        net.view(name).set_statistics(part["statistics"])
    net.to(info.device)
    loss = MixedEmbodimentLoss(net).to(info.device)
    torch.manual_seed(train_config.seed + 1)
    shares = batch_shares([part["windows"] for part in parts.values()], train_config.batch_size)
    buffers = {name: window_buffer(part["train"], context=context, windows_per_batch=share)
               for (name, part), share in zip(parts.items(), shares)}
    windows_total = sum(part["windows"] for part in parts.values())

    def sample() -> TensorDictBase:
        return to_device(TensorDict({name: buffer.sample() for name, buffer in buffers.items()}, []), info.device)

    val_losses = {name: MaskedPredictionLoss(MaskedSensorimotorModel(net.view(name)))
                  for name, part in parts.items() if part["val"] is not None}

    def validate() -> dict[str, float]:
        figures, counts = {}, {}
        for name, val_loss in val_losses.items():
            windows = parts[name]["val"]
            counts[name] = windows.shape[0]
            for key, value in masked_validation(val_loss, windows, batch_size=train_config.batch_size).items():
                figures[f"{key}_{name}" if not key.startswith("mse_") else f"mse_{name}_{key[4:]}"] = value
        total = sum(counts.values())
        for key in ("masked_loss", "mean_baseline"):
            figures[key] = sum(figures[f"{key}_{name}"] * n for name, n in counts.items()) / total
        return figures

    data_info = {"paths": [p for g in groups for p in g.info["paths"]], "encoder": groups[0].info["encoder"],
                 "tasks": [t for g in groups for t in g.info["tasks"]],
                 "num_episodes": sum(g.info["num_episodes"] for g in groups),
                 "num_steps": sum(g.info["num_steps"] for g in groups),
                 "embodiments": {g.embodiment.name: g.info for g in groups}}
    records = [e.to_dict() for e in embodiments]
    identity = {"model_config": model_config.to_dict(), "train_config": train_config.to_dict(),
                "data": data_info["paths"], "world_size": info.world_size, "embodiments": records}
    summary = fit(
        kind="pretrain", loss_module=loss, named_parameters=list(net.named_parameters()), sample=sample,
        steps_per_epoch=steps_per_epoch(windows_total, train_config.batch_size), config=train_config, out=out,
        identity=identity, model_state=net.state_dict, load_model_state=net.load_state_dict,
        extra={"model_config": model_config.to_dict(), "data": data_info, "embodiments": records,
               "split": {"train": {n: p["train_ids"].tolist() for n, p in parts.items()},
                         "val": {n: p["val_ids"].tolist() for n, p in parts.items()}},
               "batch_shares": dict(zip(parts, shares))},
        validate=validate if val_losses else None, plot=plot_pretrain, resume=resume, stop_after=stop_after,
        progress=progress, dist_info=info,
    )
    summary.update(windows_per_epoch=windows_total, train_episodes=sum(len(p["train_ids"]) for p in parts.values()),
                   val_episodes=sum(len(p["val_ids"]) for p in parts.values()),
                   parameters=sum(p.numel() for p in net.parameters()),
                   trunk_parameters=sum(p.numel() for p in net.trunk.parameters()),
                   embodiments={name: {"windows_per_epoch": part["windows"], "batch_share": share,
                                       "train_episodes": len(part["train_ids"])}
                                for (name, part), share in zip(parts.items(), shares)})
    return summary
