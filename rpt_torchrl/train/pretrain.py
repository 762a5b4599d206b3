"""Masked sensorimotor pre-training on encoded trajectory datasets (``rpt-torchrl pretrain``)."""

from __future__ import annotations

import logging
import os
import pathlib
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase

from rpt_torchrl.data.encoded import input_statistics, load_encoded
from rpt_torchrl.device import to_device
from rpt_torchrl.keys import EPISODE_KEY, LATENT_KEY
from rpt_torchrl.models import MaskedSensorimotorModel, RPTConfig, SensorimotorTransformer
from rpt_torchrl.objectives import MaskedPredictionLoss
from rpt_torchrl.train.checkpoint import load_checkpoint
from rpt_torchrl.train.distributed import DistInfo, init_distributed, unwrap, wrap_ddp
from rpt_torchrl.train.loop import TrainConfig, fit
from rpt_torchrl.train.windows import (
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


def load_pretrained(run: str | os.PathLike) -> MaskedSensorimotorModel:
    """The masked model saved in a pre-training run (``RUN/`` or ``RUN/checkpoint.pt``), with its statistics.

    Examples:
        >>> model = load_pretrained("runs/pretrain")  # doctest: +SKIP
        >>> model.config.hidden_dim  # doctest: +SKIP
        192
    """
    payload = load_checkpoint(run, kind="pretrain")
    model = build_model(RPTConfig.from_dict(payload["model_config"]))
    model.net.load_state_dict(payload["model"])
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

    Args:
        data: encoded dataset directories (``rpt-torchrl encode``).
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
    data_td, data_info = load_encoded(data)
    latent_dim = data_td.get(LATENT_KEY).shape[-1]
    if model_config.latent_dim not in (None, latent_dim):
        raise ValueError(f"model_config.latent_dim={model_config.latent_dim} but the data's latents have "
                         f"{latent_dim} dims: leave latent_dim unset or encode with the matching encoder.")
    model_config = model_config.replace(latent_dim=latent_dim)
    n_cams = data_td.get(LATENT_KEY).shape[-2]
    if n_cams != len(model_config.cameras):
        raise ValueError(f"the data has {n_cams} cameras per step, model_config.cameras={model_config.cameras}: "
                         "give one camera name per latent token.")
    if train_config.batch_size % info.world_size:
        raise ValueError(f"batch_size={train_config.batch_size} is not divisible by the {info.world_size} processes.")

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
               "split": {"train": train_ids.tolist(), "val": val_ids.tolist()}},
        validate=(lambda: masked_validation(val_loss, val_windows, batch_size=train_config.batch_size))
        if val_windows is not None else None,
        plot=plot_pretrain, resume=resume, stop_after=stop_after, progress=progress, dist_info=info,
    )
    model.net = net
    summary.update(windows_per_epoch=windows_total, train_episodes=len(train_ids), val_episodes=len(val_ids),
                   parameters=sum(p.numel() for p in net.parameters()),
                   trunk_parameters=sum(p.numel() for p in net.trunk.parameters()))
    return summary
