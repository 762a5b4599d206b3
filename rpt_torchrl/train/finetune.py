"""Behaviour cloning of an action-chunk actor on encoded demonstrations (``rpt-torchrl finetune``)."""

from __future__ import annotations

import logging
import os
import pathlib
import warnings
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.objectives import BCLoss

from rpt_torchrl.keys import ACTION_IS_PAD_KEY, CHUNK_KEY, EPISODE_KEY, LATENT_KEY
from rpt_torchrl.models import ActionChunkActor, RPTConfig, SensorimotorTransformer, StandardizedSquaredError
from rpt_torchrl.models.freeze import Trainable
from rpt_torchrl.train.checkpoint import load_checkpoint
from rpt_torchrl.train.loop import TrainConfig, fit
from rpt_torchrl.train.pretrain import input_statistics, load_encoded, load_pretrained
from rpt_torchrl.train.windows import context_windows, episode_windows, select_episodes, steps_per_epoch

log = logging.getLogger(__name__)

SCRATCH = "scratch"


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


def build_actor(init: str | os.PathLike, *, latent_dim: int, statistics: dict, trainable: Trainable,
                model_config: RPTConfig | None, chunk_size: int | None,
                mask_past: Sequence[str] = ()) -> tuple[ActionChunkActor, dict[str, Any]]:
    """An actor on a pre-trained trunk (``init`` = a pre-training run) or a fresh one (``"scratch"``)."""
    if str(init) == SCRATCH:
        config = (model_config or RPTConfig()).replace(latent_dim=latent_dim)
        net = SensorimotorTransformer(config)
        net.set_statistics(statistics)
        origin = {"init": SCRATCH}
    else:
        if model_config is not None:
            raise ValueError("model_config applies to --init scratch only: a pre-trained run brings its own.")
        net = load_pretrained(init).net
        if net.config.latent_dim != latent_dim:
            raise ValueError(f"the pre-trained model reads {net.config.latent_dim}-dim latents, the fine-tuning data "
                             f"has {latent_dim}: encode both with the same encoder.")
        origin = {"init": str(pathlib.Path(init).resolve())}
    return ActionChunkActor(net, chunk_size=chunk_size, trainable=trainable, mask_past=mask_past), origin


def bc_loss(actor: ActionChunkActor) -> BCLoss:
    """TorchRL's ``BCLoss`` on the chunk, padded steps excluded, errors in action standard deviations."""
    with warnings.catch_warnings():
        # TorchRL's LossModule warns about a target-network attribute BCLoss never uses.
        warnings.filterwarnings("ignore", message="The name target_actor_network_params")
        loss = BCLoss(actor, loss_function=StandardizedSquaredError(actor.net.tokenizer.action_norm.std))
    loss.set_keys(action=CHUNK_KEY, pad_mask=ACTION_IS_PAD_KEY)
    return loss


@torch.no_grad()
def mean_loss(loss_module: torch.nn.Module, windows: TensorDictBase, *, batch_size: int = 256,
              loss_key: str = "loss_bc") -> float:
    """The loss averaged over every window (in batches of ``batch_size``; the windows are not modified)."""
    total = 0.0
    for start in range(0, windows.shape[0], batch_size):
        batch = windows[start:start + batch_size].clone()
        total += float(loss_module(batch)[loss_key]) * batch.shape[0]
    return total / windows.shape[0]


def load_actor(run: str | os.PathLike) -> tuple[ActionChunkActor, dict[str, Any]]:
    """The fine-tuned actor of a run (in eval mode) and the run's checkpoint fields (``encoder``, ...)."""
    payload = load_checkpoint(run, kind="finetune")
    config = RPTConfig.from_dict(payload["model_config"])
    actor = ActionChunkActor(SensorimotorTransformer(config), chunk_size=payload["chunk_size"],
                             trainable=payload["trainable"], mask_past=payload.get("mask_past", ()))
    actor.load_state_dict(payload["model"])
    return actor.eval(), payload


def finetune(
    data: str | os.PathLike | Sequence[str | os.PathLike],
    out: str | os.PathLike,
    *,
    init: str | os.PathLike = SCRATCH,
    trainable: Trainable = "all",
    episodes: int | None = None,
    chunk_size: int | None = None,
    mask_past: Sequence[str] = (),
    model_config: RPTConfig | None = None,
    train_config: TrainConfig | None = None,
    resume: bool = False,
    stop_after: int | None = None,
    progress: bool = True,
) -> dict[str, Any]:
    """Fine-tunes an :class:`~rpt_torchrl.models.ActionChunkActor` with ``BCLoss``; returns the summary.

    One sample per demonstration step (targets at every step, the first ``T-1`` included, with
    the context padded as at execution); an epoch is one pass over the training steps.

    Args:
        data: encoded demonstration datasets.
        out: the run directory.

    Keyword Args:
        init: a pre-training run directory, or ``"scratch"``.
        trainable: ``"all"``, ``"head"`` or the number of last blocks to train.
        episodes: use the first ``N`` demonstrations (``None``: all but the validation share).
        chunk_size: actions per prediction (default: the model config's, 16).
        mask_past: modalities hidden at the past steps of the context (see
            :class:`~rpt_torchrl.models.ActionChunkActor`); ``()`` (RPT): none.
        model_config: the architecture for ``init="scratch"`` (default :class:`RPTConfig`).
        train_config, resume, stop_after, progress: as in :func:`~rpt_torchrl.train.pretrain`.
    """
    train_config = train_config or TrainConfig()
    data_td, data_info = load_encoded(data)
    train_ids, val_ids = demo_split(data_td, episodes, train_config.val_fraction)
    train_td = select_episodes(data_td, train_ids)
    torch.manual_seed(train_config.seed)
    actor, origin = build_actor(init, latent_dim=data_td.get(LATENT_KEY).shape[-1],
                                statistics=input_statistics(train_td), trainable=trainable,
                                model_config=model_config, chunk_size=chunk_size, mask_past=mask_past)
    config = actor.config
    if data_td.get(LATENT_KEY).shape[-2] != len(config.cameras):
        raise ValueError(f"the data has {data_td.get(LATENT_KEY).shape[-2]} cameras, the model {config.cameras}.")
    loss = bc_loss(actor)
    context = config.context_length
    n = train_td.shape[0]

    def sample() -> TensorDictBase:
        return context_windows(train_td, torch.randint(n, (train_config.batch_size,)), context=context,
                               chunk=actor.chunk_size)

    val_windows = episode_windows(data_td, val_ids, context=context, chunk=actor.chunk_size) if len(val_ids) else None

    def validate() -> dict[str, float]:
        return {"bc_loss": mean_loss(loss, val_windows)}

    def plot(history: dict[str, Any], run: pathlib.Path) -> None:
        from rpt_torchrl.viz import plot_curves, smoothed

        series = {"train (BC loss)": smoothed(history["train"])}
        if history["val"]:
            series["validation (BC loss)"] = ([v["step"] for v in history["val"]], [v["bc_loss"] for v in history["val"]])
        plot_curves(series, run / "curves.png", title=f"fine-tuning ({origin['init']}, trainable={trainable})")

    trainable_params = [(name, p) for name, p in actor.named_parameters() if p.requires_grad]
    identity = {"model_config": config.to_dict(), "train_config": train_config.to_dict(), "data": data_info["paths"],
                "init": origin["init"], "trainable": str(trainable), "episodes": episodes, "chunk_size": actor.chunk_size}
    if actor.mask_past:  # absent when empty: runs from before the option resume unchanged
        identity["mask_past"] = list(actor.mask_past)
    summary = fit(
        kind="finetune", loss_module=loss, named_parameters=trainable_params, sample=sample,
        steps_per_epoch=steps_per_epoch(n, train_config.batch_size), config=train_config, out=out,
        identity=identity, model_state=actor.state_dict, load_model_state=actor.load_state_dict,
        extra={"model_config": config.to_dict(), "chunk_size": actor.chunk_size, "trainable": trainable,
               "mask_past": list(actor.mask_past),
               "init": origin["init"], "data": data_info, "encoder": data_info["encoder"],
               "demos": {"train": train_ids.tolist(), "val": val_ids.tolist()}},
        validate=validate if val_windows is not None else None, plot=plot, resume=resume,
        stop_after=stop_after, progress=progress,
    )
    summary.update(train_episodes=len(train_ids), val_episodes=len(val_ids), init=origin["init"],
                   trainable=str(trainable), trainable_parameters=sum(p.numel() for _, p in trainable_params))
    return summary
