"""The one training loop: pre-training, fine-tuning, in-domain MAE and TD3+BC all run through it.

AdamW with linear warm-up then cosine decay per optimizer step (:mod:`~rpt_torchrl.train.optim`),
optional bf16 autocast, a TorchRL logger, a progress bar, per-epoch validation, learning curves,
and atomic checkpoints that hold everything an exact resume needs (model, optimizers,
schedulers, random states of every process and device, history, logger counters).

:class:`Trainer` holds the loop's state and its named pieces: :meth:`~Trainer.restore` (resume),
:meth:`~Trainer.train_step`, :meth:`~Trainer.validate` and :meth:`~Trainer.save` (checkpoint);
:func:`fit` builds one and runs it.
"""

from __future__ import annotations

import dataclasses
import logging
import pathlib
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import Any

import torch
import torch.distributed as dist
from torch import nn

from rpt_torchrl.atomic import write_json_atomic
from rpt_torchrl.identity import check_identity
from rpt_torchrl.machine import machine_description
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
from rpt_torchrl.train.optim import SCHEDULES, make_optimizer, make_scheduler, param_groups, warmup_cosine

__all__ = ["LOGGERS", "TrainConfig", "Trainer", "Update", "fit", "param_groups", "warmup_cosine"]

log = logging.getLogger(__name__)

LOGGERS = ("csv", "tensorboard", "wandb", "none")
EMA_POWER = 0.75
"""The EMA's warm-up, Diffusion Policy's: the decay at optimizer step ``k`` is ``1 - (1 + k)^-0.75``, capped."""

_LATER_FIELDS = {"betas": (0.9, 0.999), "schedule": "warmup_cosine", "ema": None, "fused": None}
"""TrainConfig fields added after runs were recorded, with the value those runs had."""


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
        betas: AdamW's moment coefficients. Defaults to ``(0.9, 0.999)`` (MAE uses ``(0.9, 0.95)``).
        schedule: ``"warmup_cosine"`` (default) or ``"constant"`` (TD3+BC).
        ema: keep an exponential moving average of the trained weights, with this decay at most
            (warmed up as :func:`ema_decay` says), as Diffusion Policy does; validation, the
            checkpoint's ``model`` (the weights every loader reads) and the model once the run
            finishes are the average; the raw weights are kept for resume. Defaults to ``None``: no average.
        fused: AdamW's kernel (:func:`~rpt_torchrl.train.optim.make_optimizer`): ``True`` fused,
            ``False`` torch's default (on a CPU the per-tensor loop every run before 2026-12-24 trained
            with, to reproduce one to the bit). A resumed run keeps its checkpoint's kernel. Defaults to
            ``None``: fused where the device has the kernel (CPU, CUDA).

    Examples:
        >>> TrainConfig(epochs=3, warmup_epochs=1).to_dict()["epochs"]
        3
        >>> TrainConfig(warmup_epochs=50)
        Traceback (most recent call last):
        ...
        ValueError: warmup_epochs=50 must be in [0, epochs=30].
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
    betas: tuple[float, float] = (0.9, 0.999)
    schedule: str = "warmup_cosine"
    ema: float | None = None
    fused: bool | None = None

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
        self.betas = tuple(float(b) for b in self.betas)
        if len(self.betas) != 2 or not all(0.0 <= b < 1.0 for b in self.betas):
            raise ValueError(f"betas must be two numbers in [0, 1); got {self.betas}.")
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule={self.schedule!r} is unknown; choose one of {SCHEDULES}.")
        if self.ema is not None and not 0.0 < self.ema < 1.0:
            raise ValueError(f"ema={self.ema} must be a decay in (0, 1), e.g. 0.9999, or None for no average.")

    def to_dict(self) -> dict[str, Any]:
        """The fields, as recorded in a run's identity and checkpoint."""
        fields = dataclasses.asdict(self)
        # Fields added later appear only when set: runs recorded before them keep their identity (and resume).
        for name, default in _LATER_FIELDS.items():
            if fields[name] == default:
                del fields[name]
        return fields


def ema_decay(step: int, *, max_decay: float) -> float:
    """The moving average's decay at optimizer step ``step`` (from 0): ``min(max_decay, 1 - (1 + step)^-0.75)``.

    The warm-up (Diffusion Policy's ``EMAModel``) starts at 0, a copy, so the average never holds
    the initialisation for long; it reaches 0.99 after ~460 steps and 0.999 after ~10 000.

    Examples:
        >>> ema_decay(0, max_decay=0.9999), round(ema_decay(1000, max_decay=0.9999), 4), ema_decay(10**9, max_decay=0.99)
        (0.0, 0.9944, 0.99)
    """
    return min(max_decay, 1.0 - (1.0 + step) ** -EMA_POWER)


@dataclasses.dataclass
class Update:
    """One optimizer of a training step: which parameters, which loss entries, how often.

    Each update draws its own batch and steps its own AdamW (built from the run's
    :class:`TrainConfig`); a step runs the updates in order. One update over every ``loss_*``
    entry is pre-training and fine-tuning; TD3+BC has a critic update every step and a delayed
    actor update followed by the target-network update.

    Attributes:
        named_parameters: the parameters it updates (frozen ones are skipped).
        loss_keys: the loss entries it minimises (summed). Defaults to ``None``: every ``loss_*`` entry.
        every: it runs on the steps divisible by this. Defaults to ``1``.
        name: names its optimizer and scheduler in the checkpoint. Defaults to ``"model"``.
        after: called after each of its optimizer steps (e.g. ``SoftUpdate.step``). Defaults to ``None``.

    Examples:
        >>> Update(nn.Linear(2, 1).named_parameters(), loss_keys=["loss_actor"], every=2, name="actor").every
        2
    """

    named_parameters: Iterable[tuple[str, nn.Parameter]]
    loss_keys: Sequence[str] | None = None
    every: int = 1
    name: str = "model"
    after: Callable[[], None] | None = None

    def __post_init__(self) -> None:
        self.named_parameters = list(self.named_parameters)
        if isinstance(self.every, bool) or not isinstance(self.every, int) or self.every < 1:
            raise ValueError(f"every must be a positive int (run on steps divisible by it); got {self.every!r}.")
        if self.loss_keys is not None:
            self.loss_keys = list(self.loss_keys)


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


class Trainer:
    """A training run's state and the loop's pieces; :func:`fit` documents the arguments.

    ``restore`` (resume from ``out``), ``train_step`` (one optimizer step of every due
    :class:`Update`), ``validate``, ``save`` (the checkpoint) and ``run`` (the loop, then the
    summary). ``history`` holds ``{"train": [[step, loss], ...], "val": [{...}, ...]}``.

    Examples:
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> net = nn.Linear(2, 1)
        >>> x = torch.randn(8, 2)
        >>> trainer = Trainer(kind="demo", loss_module=lambda b: {"loss_mse": (net(b) - 1).pow(2).mean()},
        ...                   sample=lambda: x, steps_per_epoch=5, updates=[Update(net.named_parameters())],
        ...                   config=TrainConfig(epochs=2, warmup_epochs=0, lr=0.1, logger="none"), progress=False)
        >>> summary = trainer.run()
        >>> summary["step"], len(trainer.history["train"]), summary["final_train_loss"] < trainer.history["train"][0][1]
        (10, 10, True)
    """

    def __init__(
        self,
        *,
        kind: str,
        loss_module: Callable[[Any], Mapping[str, torch.Tensor]],
        sample: Callable[[], Any],
        steps_per_epoch: int,
        config: TrainConfig,
        updates: Sequence[Update],
        out: str | pathlib.Path | None = None,
        identity: Mapping[str, Any] | None = None,
        model_state: Callable[[], Mapping[str, Any]] | None = None,
        load_model_state: Callable[[Mapping[str, Any]], Any] | None = None,
        extra: Mapping[str, Any] | None = None,
        validate: Callable[[], dict[str, float]] | None = None,
        plot: Callable[[dict[str, Any], pathlib.Path], None] | None = None,
        on_step: Callable[[int, Mapping[str, torch.Tensor]], None] | None = None,
        checkpoint_every: int | None = None,
        progress: bool = True,
        dist_info: DistInfo = DistInfo(),
    ) -> None:
        if not updates:
            raise ValueError("updates is empty: give at least one Update (the parameters to train).")
        if all(u.every > 1 for u in updates):
            raise ValueError("no update runs every step: give one Update every=1 (the others may be delayed).")
        names = [u.name for u in updates]
        if len(set(names)) != len(names):
            raise ValueError(f"updates have repeated names {names}: give each Update its own name.")
        if out is not None and (model_state is None or load_model_state is None or identity is None):
            raise ValueError("a run with out= needs identity, model_state and load_model_state (to check and resume it).")
        if checkpoint_every is not None and checkpoint_every < 1:
            raise ValueError(f"checkpoint_every must be >= 1 or None; got {checkpoint_every}.")
        self.kind, self.loss_module, self.sample, self.config = kind, loss_module, sample, config
        self.steps_per_epoch, self.updates = steps_per_epoch, list(updates)
        self.out = None if out is None else pathlib.Path(out)
        self.identity, self.model_state, self.load_model_state = identity, model_state, load_model_state
        self.extra, self.validate_fn, self.plot, self.on_step = dict(extra or {}), validate, plot, on_step
        self.checkpoint_every, self.progress, self.dist_info = checkpoint_every, progress, dist_info
        self.total_steps = config.epochs * steps_per_epoch
        warmup_steps = round(config.warmup_epochs * steps_per_epoch)
        self.optimizers = [make_optimizer(u.named_parameters, lr=config.lr, weight_decay=config.weight_decay,
                                          betas=config.betas, fused=config.fused) for u in self.updates]
        self.schedulers = [make_scheduler(o, schedule=config.schedule, warmup_steps=warmup_steps,
                                          total_steps=self.total_steps) for o in self.optimizers]
        self.history: dict[str, list] = {"train": [], "val": []}
        self.step = 0
        # The moving average's copies of the trained parameters, each once, named "<update>.<parameter>".
        named = {}
        for update in self.updates if config.ema is not None else ():
            for name, param in update.named_parameters:
                if param.requires_grad and all(param is not q for q in named.values()):
                    named[f"{update.name}.{name}"] = param
        self._ema_names, self._ema_params = list(named), list(named.values())
        self._ema_shadow = [p.detach().clone() for p in self._ema_params]
        self._average_in_model = False  # a finished run holds the average in the model, the raw weights aside
        self.logger = None
        self._logger_state: Mapping | None = None
        self._elapsed_before = 0.0
        self._started = time.perf_counter()
        self._last_plot = self._started

    # -- resume -----------------------------------------------------------------------------

    def _optim_state(self) -> tuple[Any, Any]:
        # One update keeps the layout of the checkpoints written before there could be several.
        if len(self.updates) == 1:
            return self.optimizers[0].state_dict(), self.schedulers[0].state_dict()
        return ({u.name: o.state_dict() for u, o in zip(self.updates, self.optimizers)},
                {u.name: s.state_dict() for u, s in zip(self.updates, self.schedulers)})

    def _load_optim_state(self, optimizer: Any, scheduler: Any) -> None:
        if len(self.updates) == 1:
            optimizer, scheduler = [optimizer], [scheduler]
        else:
            optimizer = [optimizer[u.name] for u in self.updates]
            scheduler = [scheduler[u.name] for u in self.updates]
        for opt, sched, opt_state, sched_state in zip(self.optimizers, self.schedulers, optimizer, scheduler):
            opt.load_state_dict(opt_state)
            sched.load_state_dict(sched_state)

    def restore(self, resume: bool = False) -> None:
        """Continues the run saved in ``out`` (``resume``); without ``resume`` an existing run is an error.

        Raises:
            ValueError: ``out`` holds a run and ``resume`` is not set.
            CheckpointError: the saved run has another identity or another number of processes.
        """
        if self.out is None:
            if resume:
                raise ValueError("resume=True needs the run directory: pass out=.")
            return
        out, info = self.out, self.dist_info
        ckpt_path = out / CHECKPOINT_FILE
        if ckpt_path.exists():
            if not resume:
                raise ValueError(f"{out} already holds a {self.kind} run: pass --resume to continue it, or choose "
                                 "another --out.")
            payload = load_checkpoint(ckpt_path, kind=self.kind)
            check_identity(payload["identity"], self.identity, where=ckpt_path,
                           fix="resume with the same command, or choose another --out", error=CheckpointError)
            self.load_model_state(payload["model"])
            self._restore_ema(payload.get("ema_raw"), where=ckpt_path)
            self._load_optim_state(payload["optimizer"], payload["scheduler"])
            states = payload["rng"]
            if len(states) != info.world_size:
                raise CheckpointError(f"{ckpt_path} was written by {len(states)} processes, this run has "
                                      f"{info.world_size}: resume with the same --nproc_per_node.")
            set_rng_state(states[info.rank], where=ckpt_path)
            self.history, self.step = payload["history"], payload["step"]
            self._logger_state, self._elapsed_before = payload.get("logger"), payload.get("elapsed_s", 0.0)
            log.info("resuming %s at step %d of %d", out, self.step, self.total_steps)
        elif resume:
            log.info("%s holds no checkpoint yet: starting the run", out)
        out.mkdir(parents=True, exist_ok=True)
        self.logger = _make_logger(self.kind, self.config, out, self._logger_state) if info.is_main else None

    # -- moving average ---------------------------------------------------------------------

    def _restore_ema(self, raw: Mapping[str, torch.Tensor] | None, *, where: pathlib.Path) -> None:
        # The checkpoint's model is the average: it becomes the shadow, the raw weights go back in training.
        if not self._ema_params:
            if raw is not None:
                raise CheckpointError(f"{where} holds a run with a moving average of its weights: resume it with "
                                      "its --ema, or choose another --out.")
            return
        if raw is None or list(raw) != self._ema_names:
            raise CheckpointError(f"{where} holds no raw weights of these parameters for ema={self.config.ema}: "
                                  "resume with the command that wrote it, or choose another --out.")
        with torch.no_grad():
            for param, shadow, name in zip(self._ema_params, self._ema_shadow, self._ema_names):
                shadow.copy_(param)
                param.copy_(raw[name])

    def _update_ema(self) -> None:
        decay = ema_decay(self.step, max_decay=self.config.ema)
        with torch.no_grad():
            for param, shadow in zip(self._ema_params, self._ema_shadow):
                shadow.lerp_(param.detach(), 1.0 - decay)

    def _swap_ema(self) -> None:
        # Swapping storages (not copying) puts the average in the model and back, at no cost.
        if self._average_in_model:
            return
        for param, shadow in zip(self._ema_params, self._ema_shadow):
            param.data, shadow.data = shadow.data, param.data

    # -- step -------------------------------------------------------------------------------

    def train_step(self) -> float:
        """One optimizer step of every due :class:`Update`; returns the (process-averaged) loss minimised."""
        config, info = self.config, self.dist_info
        total, outputs = None, {}
        for update, optimizer in zip(self.updates, self.optimizers):
            if self.step % update.every:
                continue
            batch = self.sample()
            with torch.autocast(info.device.type, dtype=torch.bfloat16, enabled=config.bf16):
                outputs = self.loss_module(batch)
            wanted = (lambda k: k in update.loss_keys) if update.loss_keys is not None else \
                (lambda k: k.startswith("loss_"))
            terms = [v for k, v in outputs.items() if wanted(k)]
            if not terms:
                raise ValueError(f"the loss returned no entry to minimise for update {update.name!r} "
                                 f"(it returned {list(outputs.keys())}): name its losses loss_* or set loss_keys.")
            loss = sum(terms)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            if config.grad_clip is not None:
                torch.nn.utils.clip_grad_norm_([p for _, p in update.named_parameters if p.requires_grad],
                                               config.grad_clip)
            optimizer.step()
            if update.after is not None:
                update.after()
            value = loss.detach().float()
            total = value if total is None else total + value
        for scheduler in self.schedulers:
            scheduler.step()
        if self._ema_params:
            self._update_ema()
        if info.enabled:
            dist.all_reduce(total)
            total /= info.world_size
        self.history["train"].append([self.step, float(total)])
        self.step += 1
        if self.on_step is not None:
            self.on_step(self.step, outputs)
        return float(total)

    # -- validate ---------------------------------------------------------------------------

    def validate(self) -> None:
        """Runs ``validate`` on the main process (eval mode, no gradients) and records its figures."""
        if self.validate_fn is None or not self.dist_info.is_main:
            return
        self.loss_module.eval()
        self._swap_ema()  # the average is the model validation scores
        try:
            with torch.no_grad(), torch.autocast(self.dist_info.device.type, dtype=torch.bfloat16,
                                                 enabled=self.config.bf16):
                figures = self.validate_fn()
        finally:
            self._swap_ema()
        self.loss_module.train()
        self.history["val"].append({"step": self.step, "epoch": self.step / self.steps_per_epoch, **figures})
        if self.logger is not None:
            for name, value in figures.items():
                self.logger.log_scalar(f"val/{name}", value, step=self.step)

    # -- checkpoint -------------------------------------------------------------------------

    def save(self) -> None:
        """Writes ``out/checkpoint.pt`` atomically (and, at most once a minute and at the end, the curves)."""
        if self.out is None:
            return
        info = self.dist_info
        states = all_gather_objects(rng_state(), info)
        if info.is_main:
            optimizer, scheduler = self._optim_state()
            # The checkpoint's model is the average, the weights every loader reads (written before the
            # next step changes either storage, so no copies).
            raw = self._ema_shadow if self._average_in_model else [p.detach() for p in self._ema_params]
            ema_raw = {"ema_raw": dict(zip(self._ema_names, raw))} if self._ema_params else {}
            self._swap_ema()
            try:
                model = self.model_state()
            finally:
                self._swap_ema()
            save_atomic({
                "format": CHECKPOINT_FORMAT, "version": CHECKPOINT_VERSION, "kind": self.kind,
                "identity": dict(self.identity), "model": model, **ema_raw, "optimizer": optimizer,
                "scheduler": scheduler, "rng": states, "history": self.history, "step": self.step,
                "total_steps": self.total_steps, "train_config": self.config.to_dict(),
                "logger": self.logger.state_dict() if self.logger is not None else None,
                "elapsed_s": self.elapsed, **self.extra,
            }, self.out / CHECKPOINT_FILE)
            # Drawing costs ~0.5 s: at most once a minute, and always at the end.
            if self.plot is not None and (self.step >= self.total_steps or time.perf_counter() - self._last_plot > 60):
                self.plot(self.history, self.out)
                self._last_plot = time.perf_counter()
        barrier(info)

    # -- the loop ---------------------------------------------------------------------------

    @property
    def elapsed(self) -> float:
        """Seconds of training, those of earlier calls of a resumed run included."""
        return self._elapsed_before + time.perf_counter() - self._started

    def run(self, *, stop_after: int | None = None, checkpoint: bool = True) -> dict[str, Any]:
        """Trains to the end (or ``stop_after`` more steps, then checkpoints); returns the summary.

        ``checkpoint=False`` leaves every checkpoint to the caller, which calls :meth:`save` once it has
        added its own records of these steps to ``extra`` (RL fine-tuning: one write per iteration).
        """
        config, info, n = self.config, self.dist_info, self.steps_per_epoch
        self._started = self._last_plot = time.perf_counter()
        bar = None
        if self.progress and info.is_main:
            from tqdm.auto import tqdm

            bar = tqdm(total=self.total_steps, initial=self.step, desc=self.kind, unit="step", dynamic_ncols=True)
        if hasattr(self.loss_module, "train"):
            self.loss_module.train()
        steps_this_call = 0
        while self.step < self.total_steps:
            value = self.train_step()
            steps_this_call += 1
            lr = self.schedulers[0].get_last_lr()[0]
            if bar is not None:
                bar.update(1)
                bar.set_postfix(loss=f"{value:.4f}", lr=f"{lr:.2e}")
            if self.logger is not None and self.step % config.log_every == 0:
                self.logger.log_scalar("train/loss", value, step=self.step)
                self.logger.log_scalar("train/lr", lr, step=self.step)
            stopping = stop_after is not None and steps_this_call >= stop_after
            if self.step % n == 0 and ((self.step // n) % config.val_every == 0 or self.step == self.total_steps):
                self.validate()
                if checkpoint:
                    self.save()
            elif checkpoint and (stopping or (self.checkpoint_every and self.step % self.checkpoint_every == 0)):
                self.save()
            if stopping:
                break
        if bar is not None:
            bar.close()
        if self._ema_params and self.step >= self.total_steps and not self._average_in_model:
            # A finished run leaves the average in the model, as its checkpoint does; the raw weights
            # stay in the shadow, so a later save still writes both.
            self._swap_ema()
            self._average_in_model = True
        return self._summary(steps_this_call)

    def _summary(self, steps_this_call: int) -> dict[str, Any]:
        history = self.history
        summary = {
            "kind": self.kind, "finished": self.step >= self.total_steps, "step": self.step,
            "total_steps": self.total_steps, "epochs": self.config.epochs, "steps_per_epoch": self.steps_per_epoch,
            "elapsed_s": round(self.elapsed, 1),
            "final_train_loss": history["train"][-1][1] if history["train"] else None,
            "validation": history["val"][-1] if history["val"] else None,
            "device": str(self.dist_info.device),  # how the run went, not part of its identity
            # the kernel that trained it (a checkpoint's, when resumed): the same update, other rounding
            "optimizer": "AdamW, fused" if self.optimizers[0].param_groups[0]["fused"] else "AdamW",
            "machine": machine_description(),  # its CPU's extensions and the simulator's release change the run
        }
        # Written when the run finishes; a later call on a finished run leaves it (and its time) alone.
        if (self.out is not None and self.dist_info.is_main and summary["finished"]
                and (steps_this_call or not (self.out / "summary.json").exists())):
            write_json_atomic(self.out / "summary.json", summary)
        return summary


def fit(
    *,
    kind: str,
    loss_module: Callable[[Any], Mapping[str, torch.Tensor]],
    named_parameters: Iterable[tuple[str, nn.Parameter]] | None = None,
    sample: Callable[[], Any],
    steps_per_epoch: int,
    config: TrainConfig,
    out: str | pathlib.Path | None,
    identity: Mapping[str, Any] | None = None,
    model_state: Callable[[], Mapping[str, Any]] | None = None,
    load_model_state: Callable[[Mapping[str, Any]], Any] | None = None,
    extra: Mapping[str, Any] | None = None,
    validate: Callable[[], dict[str, float]] | None = None,
    plot: Callable[[dict[str, Any], pathlib.Path], None] | None = None,
    resume: bool = False,
    stop_after: int | None = None,
    progress: bool = True,
    dist_info: DistInfo = DistInfo(),
    updates: Sequence[Update] | None = None,
    on_step: Callable[[int, Mapping[str, torch.Tensor]], None] | None = None,
    checkpoint_every: int | None = None,
) -> dict[str, Any]:
    """Runs (or resumes) a training run into ``out`` and returns its summary.

    Keyword Args:
        kind: ``"pretrain"``, ``"finetune"``, ``"mae"``, ...; names the checkpoint and the logger experiment.
        loss_module: called on a batch; returns the losses (a mapping or a TensorDict), of
            which the ``loss_*`` entries are summed and minimised.
        named_parameters: the trainable parameters (frozen ones are skipped): one :class:`Update`.
        sample: returns this process's next batch.
        steps_per_epoch: optimizer steps per epoch.
        config: optimisation settings.
        out: the run directory (``checkpoint.pt``, ``summary.json``, ``logs/``, curves);
            ``None``: nothing is written and the run cannot be resumed.
        identity: what makes two runs the same run (configs, data); a resume with another
            identity is refused, naming the fields that differ. Needed with ``out``.
        model_state / load_model_state: save and restore the (unwrapped) model's state dict
            (any tensors, nested mappings allowed). Needed with ``out``.
        extra: more entries for the checkpoint (model config, statistics, ...). Defaults to ``None``.
        validate: returns validation figures, run on the main process every ``val_every`` epochs.
            Defaults to ``None``.
        plot: draws the learning curves from the history into ``out``. Defaults to ``None``.
        resume: continue the run saved in ``out``; without it an existing run is an error.
            Defaults to ``False``.
        stop_after: stop (with a checkpoint) after this many optimizer steps in this call;
            the schedule is unaffected, so a later ``resume`` continues exactly. Defaults to ``None``.
        progress: a tqdm bar on the main process. Defaults to ``True``.
        dist_info: the process group (from :func:`~rpt_torchrl.train.distributed.init_distributed`).
        updates: several optimizers instead of ``named_parameters`` (TD3+BC's critic and
            delayed actor). Defaults to ``None``.
        on_step: called as ``on_step(steps_done, losses)`` after each step (``losses``: the last
            loss output of the step). Defaults to ``None``.
        checkpoint_every: also checkpoint every this many steps (besides the validation epochs).
            Defaults to ``None``.

    Examples:
        >>> import tempfile
        >>> net = nn.Linear(2, 1)
        >>> x = torch.randn(8, 2)
        >>> run = pathlib.Path(tempfile.mkdtemp()) / "run"
        >>> args = dict(kind="demo", loss_module=lambda b: {"loss_mse": net(b).pow(2).mean()},
        ...             named_parameters=list(net.named_parameters()), sample=lambda: x, steps_per_epoch=4,
        ...             config=TrainConfig(epochs=1, warmup_epochs=0, logger="none"), out=run, identity={"demo": 1},
        ...             model_state=net.state_dict, load_model_state=net.load_state_dict, progress=False)
        >>> fit(**args, stop_after=3)["step"]
        3
        >>> fit(**args, resume=True)["finished"]
        True
    """
    if (named_parameters is None) == (updates is None):
        raise ValueError("give either named_parameters (one optimizer) or updates (several), not both or neither.")
    trainer = Trainer(
        kind=kind, loss_module=loss_module, sample=sample, steps_per_epoch=steps_per_epoch, config=config,
        updates=list(updates) if updates is not None else [Update(named_parameters)], out=out, identity=identity,
        model_state=model_state, load_model_state=load_model_state, extra=extra, validate=validate, plot=plot,
        on_step=on_step, checkpoint_every=checkpoint_every, progress=progress, dist_info=dist_info,
    )
    trainer.restore(resume)
    return trainer.run(stop_after=stop_after)
