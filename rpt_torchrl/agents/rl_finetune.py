"""Online RL fine-tuning of a behaviour-cloned chunk actor: PPO on a residual policy (``rpt-torchrl rl-finetune``).

TorchRL's pieces throughout: a :class:`~torchrl.collectors.Collector` over a ``ParallelEnv`` of
:func:`~rpt_torchrl.policy.policy_env` workers, each with the frozen vision
(``LatentVisionTransform``), the frozen behaviour-cloned actor
(:class:`~rpt_torchrl.agents.residual.BasePolicyTransform`) and the residual action; TorchRL's
``ProbabilisticActor`` (``TanhNormal``) and :class:`~torchrl.objectives.ClipPPOLoss`, with one of two
advantages (``advantage``): ``"gae"``, :class:`~torchrl.objectives.value.GAE` on a
``ValueOperator`` critic, or ``"group"``, GRPO's group-relative advantage
(:class:`~rpt_torchrl.agents.group_advantage.GroupRelativeAdvantage`, TorchRL's ``MCAdvantage``):
``group_size`` episodes per layout, each episode's success against its group's, no critic. The
optimisation runs on the project's one training loop (:class:`~rpt_torchrl.train.loop.Trainer`:
one "epoch" of it is one PPO iteration's updates), so a run checkpoints atomically after every iteration and resumes exactly
where it stopped (``resume=True``), random states included.

Each iteration collects ``frames_per_batch`` env steps with the sampling policy, computes GAE with
the current critic (or takes the steps of the layout groups this batch completed, with their
group-relative advantages: an iteration that completes none makes no update), keeps the steps
whose action was executed (all of them unless ``hold > 1``), then makes ``updates_per_iteration``
minibatch updates on them (``ppo_epochs`` passes' worth of ``frames_per_batch`` steps: over the
fewer steps that group advantages or ``hold`` leave, that is more passes). The first
``critic_warmup`` iterations train the critic alone (the policy stays the behaviour-cloned one
while the critic learns what its states are worth). Progress per iteration: the success rate and
the return of the episodes that ended in it, the env steps so far, steps per second.

Training layouts are seeded from :data:`RL_SEED` on, disjoint from the demonstrations' seeds and
from evaluation's (1 000 000 on); the seeds used are recorded, and ``rpt-torchrl evaluate``
refuses to evaluate on them.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import os
import pathlib
import time
from collections.abc import Callable
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType

from rpt_torchrl.agents.group_advantage import GroupRelativeAdvantage
from rpt_torchrl.agents.residual import deciding_steps, residual_actor, residual_transforms, value_network
from rpt_torchrl.atomic import write_json_atomic
from rpt_torchrl.keys import EPISODE_KEY, SUCCESS_KEY
from rpt_torchrl.machine import machine_description

RL_SEED = 2_000_000
"""Base seed of RL fine-tuning's training layouts (a resumed run moves on by :data:`SEEDS_PER_START`)."""
SEEDS_PER_START = 1_000_000
"""Seeds reserved for one start (or resume) of the collector: its episode ids stay below this."""
ADVANTAGES = ("gae", "group")
"""The advantages :class:`RLConfig` offers."""


@dataclasses.dataclass
class RLConfig:
    """Settings of residual PPO fine-tuning.

    Attributes:
        total_frames: env steps to train for (all workers together).
        frames_per_batch: env steps collected per iteration (all workers together).
        workers: env processes (``ParallelEnv``), each with its own frozen encoder and actor.
        ppo_epochs: passes over an iteration's steps.
        minibatch_size: steps per optimizer step.
        lr: Adam's learning rate (constant; no weight decay).
        gamma: discount. At 10 Hz, 0.99 looks about 10 s ahead, a whole pick episode.
        lmbda: GAE's lambda.
        clip_epsilon: PPO's ratio clip.
        entropy_coeff: weight of the entropy bonus (0: none).
        critic_coeff: weight of the value loss.
        grad_clip: gradient-norm clip.
        critic_warmup: iterations that train the critic alone, before the policy moves
            (``None``: 1 with ``"gae"``, 0 with ``"group"``, which has no critic).
        bound: the largest correction per action dimension, in demonstration standard deviations.
        hold: steps each sampled correction is executed for (temporally correlated exploration,
            :class:`~rpt_torchrl.agents.residual.ResidualAction`); only the steps that sample one
            are trained on.
        init_scale: the correction's initial (pre-tanh) standard deviation.
        hidden: hidden widths of the residual and value MLPs.
        decay: the base actor's temporal-ensemble exponent (as ``evaluate --temporal-ensemble``).
        max_steps: episode length (``None``: the task's).
        advantage: ``"gae"`` (a critic) or ``"group"`` (group-relative, no critic).
        group_size: episodes per layout with ``"group"``.
        seed: seeds the networks, the sampling and the minibatches.

    Examples:
        >>> RLConfig(total_frames=2000, frames_per_batch=500).iterations
        4
        >>> RLConfig(frames_per_batch=0)
        Traceback (most recent call last):
        ...
        ValueError: frames_per_batch must be a positive int; got 0.
        >>> RLConfig(advantage="group").critic_warmup
        0
    """

    total_frames: int = 20_000
    frames_per_batch: int = 1000
    workers: int = 2
    ppo_epochs: int = 4
    minibatch_size: int = 250
    lr: float = 3e-4
    gamma: float = 0.99
    lmbda: float = 0.95
    clip_epsilon: float = 0.2
    entropy_coeff: float = 0.0
    critic_coeff: float = 0.5
    grad_clip: float = 0.5
    critic_warmup: int | None = None
    bound: float = 0.2
    hold: int = 1
    init_scale: float = 0.5
    hidden: tuple[int, ...] = (256, 256)
    decay: float = 0.01
    max_steps: int | None = None
    advantage: str = "gae"
    group_size: int = 4
    seed: int = 0

    def __post_init__(self) -> None:
        if self.advantage not in ADVANTAGES:
            raise ValueError(f"advantage must be one of {ADVANTAGES}; got {self.advantage!r}.")
        if self.critic_warmup is None:
            self.critic_warmup = 1 if self.advantage == "gae" else 0
        if self.advantage == "group" and self.critic_warmup:
            raise ValueError(f"critic_warmup={self.critic_warmup}, but advantage='group' has no critic: "
                             "leave critic_warmup unset (or 0).")
        if isinstance(self.hold, bool) or not isinstance(self.hold, int) or self.hold < 1:
            raise ValueError(f"hold must be a positive int (steps a correction is executed for); got {self.hold!r}.")
        if isinstance(self.group_size, bool) or not isinstance(self.group_size, int) or self.group_size < 2:
            raise ValueError(f"group_size must be an int >= 2 (episodes per layout); got {self.group_size!r}.")
        for name in ("total_frames", "frames_per_batch", "workers", "ppo_epochs", "minibatch_size"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int; got {value!r}.")
        if self.frames_per_batch % self.workers:
            raise ValueError(f"frames_per_batch={self.frames_per_batch} must be a multiple of workers={self.workers} "
                             "(each worker collects the same number of steps).")
        if self.minibatch_size > self.frames_per_batch:
            raise ValueError(f"minibatch_size={self.minibatch_size} exceeds frames_per_batch={self.frames_per_batch}: "
                             "a minibatch is drawn from one iteration's steps.")
        for name in ("lr", "clip_epsilon", "grad_clip", "bound", "init_scale", "critic_coeff"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0; got {getattr(self, name)}.")
        for name in ("gamma", "lmbda"):
            if not 0 < getattr(self, name) <= 1:
                raise ValueError(f"{name} must be in (0, 1]; got {getattr(self, name)}.")
        if self.entropy_coeff < 0 or self.decay < 0:
            raise ValueError(f"entropy_coeff and decay must be >= 0; got {self.entropy_coeff}, {self.decay}.")
        if isinstance(self.critic_warmup, bool) or not isinstance(self.critic_warmup, int) or self.critic_warmup < 0:
            raise ValueError(f"critic_warmup must be an int >= 0 (iterations); got {self.critic_warmup!r}.")
        if self.max_steps is not None and self.max_steps < 1:
            raise ValueError(f"max_steps must be a positive int or None (the task's); got {self.max_steps}.")
        self.hidden = tuple(int(h) for h in self.hidden)

    @property
    def iterations(self) -> int:
        """PPO iterations: ``total_frames / frames_per_batch``, rounded up."""
        return math.ceil(self.total_frames / self.frames_per_batch)

    @property
    def updates_per_iteration(self) -> int:
        return self.ppo_epochs * math.ceil(self.frames_per_batch / self.minibatch_size)

    def to_dict(self) -> dict[str, Any]:
        fields = dataclasses.asdict(self)
        fields["hidden"] = list(self.hidden)
        return fields


def agent_networks(actor, config: RLConfig) -> tuple[torch.nn.Module, torch.nn.Module]:
    """The residual ``ProbabilisticActor`` and the ``ValueOperator`` for a behaviour-cloned actor."""
    norm = actor.net.tokenizer.action_norm
    dims = actor.config.hidden_dim
    policy = residual_actor(dims, norm.mean, norm.std, bound=config.bound, hidden=config.hidden,
                            init_scale=config.init_scale)
    critic = value_network(dims, norm.mean, norm.std, hidden=config.hidden)
    return policy, critic


def _base_fields(base_payload: dict[str, Any], run: str | os.PathLike) -> dict[str, Any]:
    """What the RL checkpoint keeps of the behaviour-cloned run: enough to rebuild its actor and
    check evaluation like any fine-tuned run's (encoder, data, demos)."""
    keep = ("method", "init", "trainable", "model_config", "chunk_size", "mask_past", "model", "encoder", "data",
            "demos")
    return {"run": str(pathlib.Path(run).resolve()), **{k: base_payload[k] for k in keep if k in base_payload}}


def _base_actor(base: dict[str, Any]):
    from rpt_torchrl.models import ActionChunkActor, RPTConfig, SensorimotorTransformer

    actor = ActionChunkActor(SensorimotorTransformer(RPTConfig.from_dict(base["model_config"])),
                             chunk_size=base["chunk_size"], trainable=base["trainable"],
                             mask_past=base.get("mask_past", ()))
    actor.load_state_dict(base["model"])
    return actor.eval()


def load_rl_policy(payload: dict[str, Any], *, replan_interval: int | None = None,
                   temporal_ensemble: float | None = None) -> tuple[Any, Any, Callable, dict[str, Any]]:
    """An RL run's pieces for evaluation: ``(base actor, residual policy, its env transforms' factory,
    the payload as evaluation reads a fine-tuned run's)``.

    The base actor executes as it was trained (temporal ensembling with the run's decay): another
    ``replan_interval`` or ``temporal_ensemble`` is refused.
    """
    rl, base = payload["rl"], payload["base"]
    if replan_interval not in (None, 1) or temporal_ensemble not in (None, rl["decay"]):
        raise ValueError(f"an RL fine-tuned run executes as it was trained (temporal ensemble {rl['decay']}): "
                         "leave --replan-interval and --temporal-ensemble unset.")
    actor = _base_actor(base)
    config = RLConfig(**{**rl["config"], "hidden": tuple(rl["config"]["hidden"])})
    policy, _ = agent_networks(actor, config)
    policy.load_state_dict(payload["model"]["policy"])
    transforms = functools.partial(residual_transforms, actor, decay=config.decay, bound=config.bound,
                                   hold=config.hold)
    fields = {**{k: v for k, v in base.items() if k != "run"}, "rl": {**rl, "base_run": base["run"]}}
    return actor, policy.eval(), transforms, fields


def rl_finetune(
    policy_run: str | os.PathLike,
    out: str | os.PathLike,
    *,
    task: str,
    config: RLConfig | None = None,
    encoder: str | None = None,
    resume: bool = False,
    stop_after: int | None = None,
    on_iteration: Callable[[dict[str, Any]], None] | None = None,
) -> dict[str, Any]:
    """Improves a behaviour-cloned actor in the env with PPO on a residual policy; returns the summary.

    Args:
        policy_run: an ``rpt-torchrl finetune`` run (RPT or scratch; the peers' actors are not
            chunk actors of ours).
        out: the RL run directory: ``checkpoint.pt`` (after every iteration), ``progress.json``
            (one entry per iteration), ``progress.png``, ``summary.json`` at the end.

    Keyword Args:
        task: the task to train on.
        config: the settings. Defaults to ``RLConfig()``.
        encoder: the encoder file if it moved since encoding. Defaults to ``None``.
        resume: continue the run in ``out``. Defaults to ``False``.
        stop_after: stop (with a checkpoint) after this many iterations in this call. Defaults to ``None``.
        on_iteration: called with each iteration's record. Defaults to ``None``.
    """
    from torchrl.collectors import Collector
    from torchrl.objectives import ClipPPOLoss
    from torchrl.objectives.value import GAE

    from rpt_torchrl.data.format import read_meta
    from rpt_torchrl.envs import env_tasks
    from rpt_torchrl.evaluate import policy_encoder
    from rpt_torchrl.policy import batched_policy_env
    from rpt_torchrl.train.checkpoint import CHECKPOINT_FILE, load_checkpoint
    from rpt_torchrl.train.finetune import actor_inputs, load_actor
    from rpt_torchrl.train.loop import TrainConfig, Trainer, Update
    from rpt_torchrl.viz.curves import plot_curves

    config = config or RLConfig()
    if task not in env_tasks():
        raise ValueError(f"--task {task!r} is unknown; choose one of {list(env_tasks())}.")
    if stop_after is not None and stop_after < 1:
        raise ValueError(f"stop_after must be >= 1 (iterations) or None; got {stop_after}.")
    base_payload = load_checkpoint(policy_run, kind="finetune")
    if base_payload.get("method", "rpt") != "rpt":
        raise ValueError(f"{policy_run} is a {base_payload['method']!r} run: RL fine-tuning builds on an RPT or scratch "
                         "chunk actor (`rpt-torchrl finetune --method rpt`).")
    actor, _ = load_actor(policy_run)
    vision, loaded, _ = policy_encoder(base_payload, encoder=encoder)
    cameras, context_length = actor_inputs(base_payload)
    image_size = read_meta(base_payload["data"]["paths"][0]).get("image_size", loaded.get("image_size", 64))
    out = pathlib.Path(out)

    torch.manual_seed(config.seed)
    policy, critic = agent_networks(actor, config)
    grouped = config.advantage == "group"
    # Group advantages arrive normalized within their group: normalizing them again over a
    # minibatch would mix groups.
    loss = ClipPPOLoss(policy, None if grouped else critic, clip_epsilon=config.clip_epsilon,
                       entropy_bonus=config.entropy_coeff > 0, entropy_coeff=config.entropy_coeff or None,
                       critic_coeff=None if grouped else config.critic_coeff, loss_critic_type="l2",
                       normalize_advantage=not grouped)
    advantage = (GroupRelativeAdvantage(config.group_size) if grouped
                 else GAE(gamma=config.gamma, lmbda=config.lmbda, value_network=critic, average_gae=False))
    batch: dict[str, TensorDictBase] = {}
    order: list[torch.Tensor] = []
    iteration = {"index": 0}

    def sample() -> TensorDictBase:
        # Epochs of shuffled minibatches over this iteration's steps.
        if not order:
            n = batch["data"].shape[0]
            for _ in range(config.ppo_epochs):
                order.extend(torch.randperm(n).split(config.minibatch_size))
        return batch["data"][order.pop(0)]

    def loss_module(minibatch: TensorDictBase) -> dict[str, torch.Tensor]:
        terms = loss(minibatch)
        if iteration["index"] < config.critic_warmup:  # the critic learns first; the policy stays put
            return {"loss_critic": terms["loss_critic"]}
        return {k: v for k, v in terms.items() if k.startswith("loss_")}

    identity = {"policy_run": str(pathlib.Path(policy_run).resolve()), "task": task, "rl": config.to_dict(),
                "encoder": base_payload.get("encoder")}
    train_config = TrainConfig(epochs=config.iterations, batch_size=config.minibatch_size, lr=config.lr,
                               weight_decay=0.0, warmup_epochs=0, grad_clip=config.grad_clip, val_fraction=0.0,
                               logger="none", seed=config.seed, schedule="constant")
    modules = torch.nn.ModuleDict({"policy": policy} if grouped else {"policy": policy, "critic": critic})
    trainer = Trainer(kind="rl_finetune", loss_module=loss_module, sample=sample,
                      steps_per_epoch=config.updates_per_iteration, config=train_config,
                      updates=[Update(modules.named_parameters())], out=out, identity=identity,
                      model_state=lambda: {k: m.state_dict() for k, m in modules.items()},
                      load_model_state=lambda s: [modules[k].load_state_dict(v) for k, v in s.items()],
                      progress=False)  # one line per iteration instead (on_iteration)
    trainer.restore(resume)
    saved = load_checkpoint(out / CHECKPOINT_FILE) if (out / CHECKPOINT_FILE).exists() else {}
    record = dict(saved.get("rl", {"history": [], "seed_ranges": [], "frames": 0}))
    record.update(config=config.to_dict(), decay=config.decay, task=task)
    trainer.extra.update(rl=record, base=_base_fields(base_payload, policy_run))
    iteration["index"] = len(record["history"])  # an iteration's entry is saved with its weights
    if iteration["index"] >= config.iterations:
        return _summary(out, record, config, finished=True)

    seed = RL_SEED + len(record["seed_ranges"]) * SEEDS_PER_START  # a fresh block of layouts per start
    env = batched_policy_env(
        task, num_envs=config.workers, episodes=SEEDS_PER_START, seed=seed, parallel=config.workers > 1,
        encoder=vision, context_length=context_length, cameras=cameras, image_size=image_size,
        image_mean=loaded["mean"], image_std=loaded["std"], max_steps=config.max_steps,
        episodes_per_layout=config.group_size if grouped else 1,
        transforms=functools.partial(residual_transforms, actor, decay=config.decay, bound=config.bound,
                                     hold=config.hold))
    record["seed_ranges"].append([seed, seed])
    collector = Collector(env, policy, frames_per_batch=config.frames_per_batch,
                          total_frames=config.frames_per_batch * (config.iterations - iteration["index"]),
                          exploration_type=ExplorationType.RANDOM)
    running_return: dict[int, float] = {}
    done_this_call = 0
    started = time.perf_counter()
    try:
        for data in collector:
            collected = time.perf_counter()
            episodes = _finished_episodes(data, running_return)
            with torch.no_grad():
                trained = advantage(data) if grouped else advantage(data).reshape(-1)
            if trained is not None:  # advantages come from whole episodes; gradients from the steps that decided
                trained = trained[deciding_steps(trained, config.hold)]
            order.clear()
            record["frames"] += data.numel()
            record["seed_ranges"][-1][1] = seed + int(data.get(EPISODE_KEY).max())
            entry = {
                "iteration": iteration["index"] + 1, "frames": record["frames"], "episodes": len(episodes),
                "success_rate": (sum(s for s, _ in episodes) / len(episodes)) if episodes else None,
                "mean_return": (sum(r for _, r in episodes) / len(episodes)) if episodes else None,
                "critic_only": iteration["index"] < config.critic_warmup,
                **_policy_drift(data, config.bound),
                "collect_s": round(collected - started, 2),
                "steps_per_s": round(data.numel() / max(collected - started, 1e-9), 1),
                "trained_steps": 0 if trained is None else trained.numel(),
                **({"groups": advantage.stats, "pending_episodes": advantage.pending_episodes} if grouped else {}),
            }
            record["history"].append(entry)  # saved with this iteration's weights, in its one checkpoint below
            if trained is not None:
                batch["data"] = trained
                trainer.run(stop_after=config.updates_per_iteration, checkpoint=False)
            iteration["index"] += 1
            done_this_call += 1
            entry.update(update_s=round(time.perf_counter() - collected, 2),
                         loss=trainer.history["train"][-1][1] if trained is not None else None)
            trainer.save()
            write_json_atomic(out / "progress.json", record["history"])
            _plot_progress(record["history"], out / "progress.png", plot_curves)
            if on_iteration is not None:
                on_iteration(entry)
            started = time.perf_counter()
            if stop_after is not None and done_this_call >= stop_after:
                break
    finally:
        collector.shutdown()
    return _summary(out, record, config, finished=iteration["index"] >= config.iterations)


def _policy_drift(data: TensorDictBase, bound: float) -> dict[str, float]:
    """How far the sampling policy is from the behaviour-cloned one on this iteration's states, in
    demonstration standard deviations: the mean size of its deterministic correction
    ``bound * tanh(loc)`` (0 at the start), and its exploration scale (before the tanh)."""
    loc, scale = data.get("loc"), data.get("scale")
    return {"correction": round(float((bound * torch.tanh(loc)).abs().mean()), 5),
            "exploration_scale": round(float(scale.mean()), 4)}


def _finished_episodes(data: TensorDictBase, running: dict[int, float]) -> list[tuple[bool, float]]:
    """``(success, return)`` of the episodes that ended in ``data`` ``[workers, T]``; ``running`` carries
    the return of episodes still going from one batch to the next."""
    ids = data.get(EPISODE_KEY).reshape(*data.shape)
    reward = data.get(("next", "reward")).reshape(*data.shape)
    done = data.get(("next", "done")).reshape(*data.shape)
    success = data.get(("next", SUCCESS_KEY)).reshape(*data.shape)
    finished = []
    for w in range(data.shape[0]):
        for t in range(data.shape[1]):
            ep = int(ids[w, t])
            running[ep] = running.get(ep, 0.0) + float(reward[w, t])
            if bool(done[w, t]):
                finished.append((bool(success[w, t]), running.pop(ep)))
    return finished


def _plot_progress(history: list[dict[str, Any]], path: pathlib.Path, plot_curves) -> None:
    points = [(h["frames"], h["success_rate"]) for h in history if h["success_rate"] is not None]
    if points:
        frames, rates = zip(*points)
        plot_curves({"success rate of the iteration's episodes": (list(frames), list(rates))}, path,
                    xlabel="env steps", ylabel="success rate", title="RL fine-tuning", log_y=False)


def _summary(out: pathlib.Path, record: dict[str, Any], config: RLConfig, *, finished: bool) -> dict[str, Any]:
    history = record["history"]
    summary = {"kind": "rl_finetune", "finished": finished, "iterations": len(history),
               "total_iterations": config.iterations, "frames": record["frames"],
               "first": history[0] if history else None, "last": history[-1] if history else None,
               "seed_ranges": record["seed_ranges"],
               "machine": machine_description()}  # as every training summary: steps per second depend on it
    if finished:
        write_json_atomic(out / "summary.json", summary)
    return summary
