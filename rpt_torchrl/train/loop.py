"""The training loop shared by pre-training and fine-tuning.

AdamW, linear warm-up then cosine decay (per optimizer step), optional bf16 autocast, a
TorchRL logger, a progress bar, per-epoch validation, learning curves, and atomic
checkpoints that hold everything an exact resume needs (model, optimizer, scheduler,
random states of every process, history, logger counters).
"""

from __future__ import annotations

import dataclasses
import logging
import math
import pathlib
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any

import torch
import torch.distributed as dist
from tensordict import TensorDictBase
from torch import nn

from rpt_torchrl.data.format import write_json_atomic
from rpt_torchrl.train.checkpoint import (
    CHECKPOINT_FILE,
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    CheckpointError,
    load_checkpoint,
    rng_state,
    save_atomic,
    set_rng_state,
)
from rpt_torchrl.train.distributed import DistInfo, all_gather_objects, barrier

log = logging.getLogger(__name__)

LOGGERS = ("csv", "tensorboard", "wandb", "none")


@dataclasses.dataclass
class TrainConfig:
    """Optimisation settings (the paper's AdamW, lr 4e-4, weight decay 0.01, warm-up + cosine).

    Attributes:
        epochs: passes over the training windows (paper: 300 for pre-training).
        batch_size: windows per optimizer step, summed over processes (paper: 4096).
        lr: peak learning rate after warm-up.
        weight_decay: AdamW weight decay, applied to weight matrices only (not to biases,
            norms, positional embeddings or mask tokens).
        warmup_epochs: linear warm-up length (paper: 50 of 300 epochs).
        grad_clip: gradient-norm clip (``None``: no clipping).
        val_fraction: share of episodes held out for validation (0: none).
        val_every: epochs between validations (and checkpoints).
        seed: seeds the model initialisation, the split and the sampling.
        bf16: bfloat16 autocast (CPU or GPU); parameters and optimizer stay fp32.
        logger: ``"csv"`` (default), ``"tensorboard"``, ``"wandb"`` (when installed) or ``"none"``.
        log_every: optimizer steps between logged training losses.
    """

    epochs: int = 30
    batch_size: int = 64
    lr: float = 4e-4
    weight_decay: float = 0.01
    warmup_epochs: float = 5.0
    grad_clip: float | None = 1.0
    val_fraction: float = 0.1
    val_every: int = 1
    seed: int = 0
    bf16: bool = False
    logger: str = "csv"
    log_every: int = 10

    def __post_init__(self) -> None:
        for name in ("epochs", "batch_size", "val_every", "log_every"):
            if int(getattr(self, name)) < 1:
                raise ValueError(f"{name} must be >= 1; got {getattr(self, name)}.")
        if self.lr <= 0 or self.weight_decay < 0:
            raise ValueError(f"lr must be > 0 and weight_decay >= 0; got lr={self.lr}, weight_decay={self.weight_decay}.")
        if not 0 <= self.warmup_epochs <= self.epochs:
            raise ValueError(f"warmup_epochs={self.warmup_epochs} must be in [0, epochs={self.epochs}].")
        if not 0.0 <= self.val_fraction < 1.0:
            raise ValueError(f"val_fraction must be in [0, 1); got {self.val_fraction}.")
        if self.grad_clip is not None and self.grad_clip <= 0:
            raise ValueError(f"grad_clip must be > 0 or None; got {self.grad_clip}.")
        if self.logger not in LOGGERS:
            raise ValueError(f"logger={self.logger!r} is unknown; choose one of {LOGGERS}.")

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def warmup_cosine(step: int, *, warmup_steps: int, total_steps: int) -> float:
    """Learning-rate factor: linear from ``1/warmup`` to 1, then cosine down to 0 at ``total_steps``.

    Examples:
        >>> [round(warmup_cosine(s, warmup_steps=2, total_steps=6), 3) for s in range(6)]
        [0.5, 1.0, 1.0, 0.854, 0.5, 0.146]
    """
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    progress = (step - warmup_steps) / max(1, total_steps - warmup_steps)
    return 0.5 * (1.0 + math.cos(math.pi * min(progress, 1.0)))


def param_groups(named: Iterable[tuple[str, nn.Parameter]], weight_decay: float) -> list[dict[str, Any]]:
    """AdamW groups: decay on weight matrices; none on biases, norms, embeddings, mask tokens."""
    decay, no_decay = [], []
    for name, param in named:
        if not param.requires_grad:
            continue
        skip = param.dim() < 2 or "pos_embed" in name or "mask_token" in name
        (no_decay if skip else decay).append(param)
    return [{"params": decay, "weight_decay": weight_decay}, {"params": no_decay, "weight_decay": 0.0}]


def _make_logger(kind: str, config: TrainConfig, out: pathlib.Path, state: Mapping | None):
    if config.logger == "none":
        return None
    from torchrl.record.loggers import get_logger

    try:
        return get_logger(config.logger, logger_name=str(out / "logs"), experiment_name=kind,
                          state_dict=dict(state) if state else None)
    except ImportError as err:
        raise ValueError(f"logger={config.logger!r} needs a package that is not installed ({err}); "
                         "install it or use --logger csv.") from err


def fit(
    *,
    kind: str,
    loss_module: nn.Module,
    named_parameters: Iterable[tuple[str, nn.Parameter]],
    sample: Callable[[], TensorDictBase],
    steps_per_epoch: int,
    config: TrainConfig,
    out: str | pathlib.Path,
    identity: Mapping[str, Any],
    model_state: Callable[[], dict[str, torch.Tensor]],
    load_model_state: Callable[[dict[str, torch.Tensor]], None],
    extra: Mapping[str, Any] | None = None,
    validate: Callable[[], dict[str, float]] | None = None,
    plot: Callable[[dict[str, Any], pathlib.Path], None] | None = None,
    resume: bool = False,
    stop_after: int | None = None,
    progress: bool = True,
    dist_info: DistInfo = DistInfo(),
) -> dict[str, Any]:
    """Runs (or resumes) a training run into ``out`` and returns its summary.

    Keyword Args:
        kind: ``"pretrain"`` or ``"finetune"``; names the checkpoint and the logger experiment.
        loss_module: called on a batch; its ``loss_*`` outputs are summed and minimised.
        named_parameters: the trainable parameters (frozen ones are skipped).
        sample: returns this process's next batch.
        steps_per_epoch: optimizer steps per epoch.
        config: optimisation settings.
        out: the run directory (``checkpoint.pt``, ``summary.json``, ``logs/``, curves).
        identity: what makes two runs the same run (configs, data); a resume with another
            identity is refused, naming the fields that differ.
        model_state / load_model_state: save and restore the (unwrapped) model's state dict.
        extra: more entries for the checkpoint (model config, statistics, ...).
        validate: returns validation figures, run on the main process every ``val_every`` epochs.
        plot: draws the learning curves from the history into ``out``.
        resume: continue the run saved in ``out``; without it an existing run is an error.
        stop_after: stop (with a checkpoint) after this many optimizer steps in this call;
            the schedule is unaffected, so a later ``resume`` continues exactly.
        progress: a tqdm bar on the main process.
        dist_info: the process group (from :func:`~rpt_torchrl.train.distributed.init_distributed`).
    """
    out = pathlib.Path(out)
    ckpt_path = out / CHECKPOINT_FILE
    total_steps = config.epochs * steps_per_epoch
    params = list(named_parameters)
    optimizer = torch.optim.AdamW(param_groups(params, config.weight_decay), lr=config.lr)
    warmup_steps = round(config.warmup_epochs * steps_per_epoch)
    scheduler = torch.optim.lr_scheduler.LambdaLR(
        optimizer, lambda s: warmup_cosine(s, warmup_steps=warmup_steps, total_steps=total_steps)
    )
    history: dict[str, list] = {"train": [], "val": []}
    step, logger_state, elapsed_before = 0, None, 0.0
    if ckpt_path.exists():
        if not resume:
            raise ValueError(f"{out} already holds a {kind} run: pass --resume to continue it, or choose another --out.")
        payload = load_checkpoint(ckpt_path, kind=kind)
        saved = payload["identity"]
        differ = sorted(k for k in set(saved) | set(identity) if saved.get(k) != identity.get(k))
        if differ:
            raise CheckpointError(f"{ckpt_path} was written by a run with other settings ({differ} differ): "
                                  "resume with the same command, or choose another --out.")
        load_model_state(payload["model"])
        optimizer.load_state_dict(payload["optimizer"])
        scheduler.load_state_dict(payload["scheduler"])
        states = payload["rng"]
        if len(states) != dist_info.world_size:
            raise CheckpointError(f"{ckpt_path} was written by {len(states)} processes, this run has "
                                  f"{dist_info.world_size}: resume with the same --nproc_per_node.")
        set_rng_state(states[dist_info.rank])
        history, step = payload["history"], payload["step"]
        logger_state, elapsed_before = payload.get("logger"), payload.get("elapsed_s", 0.0)
        log.info("resuming %s at step %d of %d", out, step, total_steps)
    elif resume:
        log.info("%s holds no checkpoint yet: starting the run", out)
    out.mkdir(parents=True, exist_ok=True)
    logger = _make_logger(kind, config, out, logger_state) if dist_info.is_main else None

    def checkpoint() -> None:
        states = all_gather_objects(rng_state(), dist_info)
        if dist_info.is_main:
            save_atomic({
                "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "kind": kind,
                "identity": dict(identity), "model": model_state(), "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(), "rng": states, "history": history, "step": step,
                "total_steps": total_steps, "train_config": config.to_dict(),
                "logger": logger.state_dict() if logger is not None else None,
                "elapsed_s": elapsed_before + time.perf_counter() - started, **dict(extra or {}),
            }, ckpt_path)
            # Drawing costs ~0.5 s: at most once a minute, and always at the end.
            if plot is not None and (step >= total_steps or time.perf_counter() - last_plot[0] > 60):
                plot(history, out)
                last_plot[0] = time.perf_counter()
        barrier(dist_info)

    def run_validation() -> None:
        if validate is None or not dist_info.is_main:
            return
        loss_module.eval()
        with torch.no_grad(), torch.autocast(dist_info.device.type, dtype=torch.bfloat16, enabled=config.bf16):
            figures = validate()
        loss_module.train()
        history["val"].append({"step": step, "epoch": step / steps_per_epoch, **figures})
        if logger is not None:
            for name, value in figures.items():
                logger.log_scalar(f"val/{name}", value, step=step)

    started = time.perf_counter()
    last_plot = [started]
    bar = None
    if progress and dist_info.is_main:
        from tqdm.auto import tqdm

        bar = tqdm(total=total_steps, initial=step, desc=kind, unit="step", dynamic_ncols=True)
    loss_module.train()
    steps_this_call = 0
    while step < total_steps:
        batch = sample()
        with torch.autocast(dist_info.device.type, dtype=torch.bfloat16, enabled=config.bf16):
            losses = loss_module(batch)
        loss = sum(v for k, v in losses.items() if k.startswith("loss_"))
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        if config.grad_clip is not None:
            torch.nn.utils.clip_grad_norm_([p for _, p in params if p.requires_grad], config.grad_clip)
        optimizer.step()
        scheduler.step()
        value = loss.detach().float()
        if dist_info.enabled:
            dist.all_reduce(value)
            value /= dist_info.world_size
        history["train"].append([step, float(value)])
        step += 1
        steps_this_call += 1
        if bar is not None:
            bar.update(1)
            bar.set_postfix(loss=f"{float(value):.4f}", lr=f"{scheduler.get_last_lr()[0]:.2e}")
        if logger is not None and step % config.log_every == 0:
            logger.log_scalar("train/loss", float(value), step=step)
            logger.log_scalar("train/lr", scheduler.get_last_lr()[0], step=step)
        epoch_end = step % steps_per_epoch == 0
        if epoch_end and ((step // steps_per_epoch) % config.val_every == 0 or step == total_steps):
            run_validation()
            checkpoint()
        elif stop_after is not None and steps_this_call >= stop_after:
            checkpoint()
        if stop_after is not None and steps_this_call >= stop_after:
            break
    if bar is not None:
        bar.close()
    elapsed = elapsed_before + time.perf_counter() - started
    summary = {
        "kind": kind, "finished": step >= total_steps, "step": step, "total_steps": total_steps,
        "epochs": config.epochs, "steps_per_epoch": steps_per_epoch, "elapsed_s": round(elapsed, 1),
        "final_train_loss": history["train"][-1][1] if history["train"] else None,
        "validation": history["val"][-1] if history["val"] else None,
    }
    # Written when the run finishes; a later call on a finished run leaves it (and its time) alone.
    if dist_info.is_main and summary["finished"] and (steps_this_call or not (out / "summary.json").exists()):
        write_json_atomic(out / "summary.json", summary)
    return summary
