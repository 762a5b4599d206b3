"""Collecting scripted demonstrations into a dataset directory, resumably.

Episode ``i`` is seeded with ``seed + i`` (:class:`EpisodeSeeder`) and the expert's noise
with ``(seed, i)``, so an episode is a function of its id alone. Every finished episode is
written to ``partial/`` as its own shard (a folder renamed into place) the moment it
completes: Ctrl-C or a killed run loses only the episodes in flight, and rerunning the same
command runs only the ids it lacks. At the end the shards are consolidated into one memmap
and ``meta.json`` is written last.
"""

from __future__ import annotations

import dataclasses
import functools
import json
import logging
import os
import pathlib
import shutil
import sys
import time
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from rpt_torchrl.atomic import write_json_atomic
from rpt_torchrl.data.episodes import EpisodeSeeder
from rpt_torchrl.data.format import DEFAULT_IMAGE_SIZE, FORMAT_VERSION, META_FILE, read_meta, statistics
from rpt_torchrl.data.shards import consolidate, next_shard, prepare_out, read_shards, write_shard
from rpt_torchrl.errors import DatasetError
from rpt_torchrl.expert import DEFAULT_NOISE, ExpertNoise, make_expert
from rpt_torchrl.identity import check_identity
from rpt_torchrl.keys import ACTION_KEY, EPISODE_KEY, STATE_KEY

logger = logging.getLogger(__name__)


_DROPPED_KEYS = (("next", "observation", "image"), ("next", "privileged"), ("next", EPISODE_KEY), "collector")
"""Not stored: next-step images and poses repeat the following row; collector bookkeeping."""


@dataclasses.dataclass
class CollectConfig:
    """What ``rpt-torchrl collect`` collects.

    Attributes:
        task: ``pick``, ``bin_pick``, ``stack``, ``destack``, ``aloha_transfer_cube`` or ``aloha_insertion``.
        episodes: episodes to store (successful ones, unless ``keep_failures``; for ALOHA, ACT's
            rule: the ones whose joint-space replay succeeds).
        workers: environment processes (1: in this process).
        image_size: camera image side in pixels.
        cameras: cameras to record; empty with ``from_pixels=False``; ``None``: the robot's
            default (Franka ``hand, left, right``; ALOHA ``top``, ACT's).
        seed: base seed; episode ``i`` uses ``seed + i``.
        keep_failures: store failed episodes too (``("next", "success")`` tells them apart).
        from_pixels: record images (``False``: state-only datasets, much faster).
        noise: the expert's diversity noise; ``None``: the task's default (Franka
            ``DEFAULT_NOISE``; ALOHA none, as ACT's scripted demonstrations).
        end_after_success: steps an episode continues once solved (then ``terminated``);
            ``None``: the task's default (Franka 5; ALOHA never: ACT's demonstrations run their 400 steps).
        policy: a fine-tuned RPT or scratch run (``rpt-torchrl finetune --method rpt``) whose
            actor acts instead of the scripted expert, as it is evaluated, behind its frozen
            vision (:mod:`rpt_torchrl.agents.self_imitation`); its episodes are stored in the same
            format (successes only, unless ``keep_failures``). ``cameras`` and ``image_size`` are
            then the run's. ``None``: the scripted expert.
        decay: the policy's temporal-ensemble decay (ACT's ``m``; ``policy`` only). Defaults to ``0.01``.

    Examples:
        >>> config = CollectConfig("pick", 10)
        >>> config.cameras, config.image_size
        (('hand', 'left', 'right'), 128)
        >>> CollectConfig("pick", 10, cameras="hand,top")
        Traceback (most recent call last):
        ...
        ValueError: cameras=['hand', 'top'] contains unknown ['top']; allowed: ['hand', 'left', 'right'].
    """

    task: str
    episodes: int
    workers: int = 1
    image_size: int | None = None
    """``None``: :data:`DEFAULT_IMAGE_SIZE`, or the ``policy``'s."""
    cameras: tuple[str, ...] | None = None
    seed: int = 0
    keep_failures: bool = False
    from_pixels: bool = True
    noise: ExpertNoise | None = None
    end_after_success: int | None = None
    policy: str | None = None
    decay: float = 0.01
    _policy_identity: dict[str, Any] | None = dataclasses.field(default=None, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        from rpt_torchrl.envs.make import _validate, robot_of

        aloha = robot_of(self.task).name == "aloha"
        if isinstance(self.cameras, str):
            self.cameras = tuple(c for c in self.cameras.split(",") if c)
        if self.policy is not None:
            self._take_policy_inputs()
        if self.image_size is None:
            self.image_size = DEFAULT_IMAGE_SIZE
        if self.cameras is None:
            self.cameras = robot_of(self.task).default_cameras
        self.cameras = tuple(self.cameras) if self.from_pixels else ()
        _validate(self.task, self.cameras, self.image_size, self.from_pixels, None)
        if self.noise is None:
            self.noise = ExpertNoise() if aloha else DEFAULT_NOISE
        if self.end_after_success is None and not aloha:
            self.end_after_success = 5
        for name in ("episodes", "workers") + (() if self.end_after_success is None else ("end_after_success",)):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive int; got {value!r}.")

    def _take_policy_inputs(self) -> None:
        """The policy's cameras and image size (a different one asked for is an error) and identity."""
        from rpt_torchrl.agents.self_imitation import policy_inputs

        if not self.from_pixels:
            raise ValueError("policy: a fine-tuned actor looks at camera frames; collect with from_pixels=True.")
        inputs = policy_inputs(self.policy)
        asked = {"cameras": None if self.cameras is None else tuple(self.cameras), "image_size": self.image_size}
        for name, value in asked.items():
            if value is not None and value != inputs[name]:
                raise ValueError(f"{name}={value!r}: policy {self.policy} sees {inputs[name]!r}; leave "
                                 f"--{name.replace('_', '-')} unset to use the policy's.")
        self.cameras, self.image_size = inputs["cameras"], inputs["image_size"]
        if not self.decay > 0:
            raise ValueError(f"decay must be > 0 (the temporal ensemble's weight exponent); got {self.decay}.")
        self._policy_identity = {"run": inputs["run"], "sha256": inputs["sha256"], "decay": self.decay}

    def identity(self) -> dict[str, Any]:
        """The fields that make two collections the same dataset (``episodes`` may grow): the
        expert's noise, or the policy's checkpoint (by sha256) and execution."""
        source = ({"noise": dataclasses.asdict(self.noise)} if self.policy is None
                  else {"policy": self._policy_identity})
        return {
            "task": self.task,
            "cameras": list(self.cameras),
            "image_size": self.image_size if self.from_pixels else None,
            "seed": self.seed,
            "keep_failures": self.keep_failures,
            "from_pixels": self.from_pixels,
            **source,
            "end_after_success": self.end_after_success,
        }


def collection_env(config: CollectConfig, episode_ids: range):
    """One worker's env: the task, ending shortly after success, running ``episode_ids``.

    ``functools.partial(collection_env, config, range(start + w, 2**62, num_workers))`` for
    worker ``w`` is what :func:`collect` hands to TorchRL's collectors; pass the same
    factories to ``torchrl.collectors.distributed.DistributedSyncDataCollector`` (with
    ``ScriptedExpert``) to spread workers over machines: ids stay disjoint, so the episodes
    gathered anywhere can be stored together.
    """
    from rpt_torchrl.envs import make_env

    env = make_env(
        config.task,
        cameras=config.cameras or None,
        image_size=config.image_size,
        from_pixels=config.from_pixels,
        end_after_success=config.end_after_success,
    )
    env.append_transform(EpisodeSeeder(episode_ids, seed=config.seed))
    return env


class _Progress:
    def __init__(self, total: int, done: int, enabled: bool) -> None:
        from tqdm.auto import tqdm

        self.bar = tqdm(total=total, initial=done, unit="ep", disable=not enabled, desc="collect")
        self.start = time.perf_counter()
        self.steps = 0
        self.attempts = 0
        self.successes = 0

    def update(self, stored: int, steps: int, success: bool) -> None:
        self.steps += steps
        self.attempts += 1
        self.successes += int(success)
        self.bar.update(stored)
        rate = self.steps / max(time.perf_counter() - self.start, 1e-9)
        self.bar.set_postfix(success=f"{self.successes}/{self.attempts}", steps_per_s=f"{rate:.0f}")

    def close(self) -> None:
        self.bar.close()


class CollectionInterrupted(KeyboardInterrupt):
    """Ctrl-C stopped :func:`collect`; the finished episodes are on disk and ``str(err)`` says so.

    A ``KeyboardInterrupt``, so code that stops on Ctrl-C still stops; ``rpt-torchrl collect``
    prints the message as its last line and exits with 130.

    Attributes:
        kept: episodes stored in ``out`` (consolidated or in ``partial/`` shards).
        wanted: the episodes asked for.
        out: the dataset directory.
    """

    def __init__(self, *, kept: int, wanted: int, out: pathlib.Path) -> None:
        super().__init__(f"interrupted: {kept} of {wanted} episodes kept in {out}; rerun the same command to finish")
        self.kept, self.wanted, self.out = kept, wanted, out


def _check_same(config: CollectConfig, recorded: dict, where: pathlib.Path) -> None:
    mine = config.identity()
    check_identity(recorded, mine, where=where, fields=mine, error=DatasetError,
                   fix="use another --out directory, or the settings it was collected with")


def _shutdown(collector, bar: _Progress) -> None:
    """Stops the collector; while Ctrl-C propagates, its workers may already be gone: errors are moot then."""
    interrupted = isinstance(sys.exc_info()[1], KeyboardInterrupt)
    try:
        collector.shutdown()
    except Exception:
        if not interrupted:
            raise
    finally:
        bar.close()


def collect(config: CollectConfig, out: str | os.PathLike, *, command: str | None = None,
            progress: bool = True) -> dict:
    """Collects ``config.episodes`` expert episodes into ``out`` (or tops it up), returns meta.

    Each finished episode is on disk as soon as it completes. Rerunning with the same config
    resumes an interrupted collection or, with more ``episodes``, appends to a finished one.

    Args:
        config: what to collect.
        out: the dataset directory (created if missing).

    Keyword Args:
        command: the command line, recorded in ``meta.json``. Defaults to ``None``.
        progress: show a tqdm bar. Defaults to ``True``.

    Raises:
        DatasetError: ``out`` is a file, or was collected with another config.
        CollectionInterrupted: on Ctrl-C, after the finished episodes are safely stored.

    Examples:
        >>> import tempfile
        >>> meta = collect(CollectConfig("pick", 1, from_pixels=False), tempfile.mkdtemp(), progress=False)
        >>> meta["num_episodes"], meta["episodes"][0]["seed"]
        (1, 0)
    """
    out = pathlib.Path(out)
    prepare_out(out, command="collect")
    partial = out / "partial"
    try:
        return _collect(config, out, partial, command=command, progress=progress)
    except KeyboardInterrupt:
        meta = read_meta(out) if (out / META_FILE).exists() else None
        prior = [a for a in meta["attempts"] if a["stored"]] if meta else []
        shard_attempts, _ = read_shards(partial, {a["episode"] for a in prior})
        kept = len(prior) + sum(a["stored"] for a in shard_attempts)
        raise CollectionInterrupted(kept=kept, wanted=config.episodes, out=out) from None


def _collect(config: CollectConfig, out: pathlib.Path, partial: pathlib.Path, *, command: str | None,
             progress: bool) -> dict:
    from torchrl.collectors import Collector, MultiSyncCollector

    started = time.perf_counter()
    old_meta = read_meta(out) if (out / META_FILE).exists() else None
    if old_meta is not None:
        _check_same(config, old_meta["collection"], out)
    if partial.exists() and (partial / "config.json").exists():
        _check_same(config, json.loads((partial / "config.json").read_text()), partial)
    partial.mkdir(exist_ok=True)
    write_json_atomic(partial / "config.json", config.identity())

    prior_attempts = list(old_meta["attempts"]) if old_meta else []
    known = {a["episode"] for a in prior_attempts}
    shard_attempts, shard_dirs = read_shards(partial, known)
    attempts = prior_attempts + shard_attempts
    stored = sum(a["stored"] for a in attempts)
    next_id = max((a["episode"] for a in attempts), default=-1) + 1

    if stored < config.episodes:
        if config.policy is None:
            policy = make_expert(config.task, noise=config.noise, seed=config.seed)
            make_env, not_stored = functools.partial(collection_env, config), ()
        else:
            from rpt_torchrl.agents.self_imitation import actor_rollouts

            policy, make_env, not_stored = actor_rollouts(config)
        w = config.workers
        env_fns = [functools.partial(make_env, episode_ids=range(next_id + i, 2**62, w)) for i in range(w)]
        frames = 64 * w
        bar = _Progress(config.episodes, stored, progress)
        collector = None
        shard_index = next_shard(partial)
        pending: dict[int, list[TensorDictBase]] = {}
        try:
            if w == 1:
                collector = Collector(env_fns[0], policy, frames_per_batch=frames, total_frames=-1)
            else:
                collector = MultiSyncCollector(env_fns, policy, frames_per_batch=frames, total_frames=-1)
            # Not trajs_per_batch: it hides batch ends (attempts end with them) and orders workers by racy traj_ids.
            for batch in collector:
                for rows in _episode_runs(batch):
                    episode = int(rows[EPISODE_KEY][0])
                    if episode < 0:
                        continue  # surplus ids
                    pending.setdefault(episode, []).append(rows.exclude(*_DROPPED_KEYS, *not_stored,
                                                                         *(("next", k) for k in not_stored)))
                    if not bool(rows["next", "done"][-1]):
                        continue
                    steps = torch.cat(pending.pop(episode), 0)
                    success = bool(steps["next", "success"].any())
                    keep = (success or config.keep_failures) and stored < config.episodes
                    record = {"episode": episode, "success": success, "length": steps.shape[0], "stored": keep}
                    write_shard(partial, shard_index, steps if keep else None, record)
                    shard_index += 1
                    stored += int(keep)
                    bar.update(int(keep), steps.shape[0], success)
                if stored >= config.episodes:
                    break
        finally:
            if collector is not None:
                _shutdown(collector, bar)
            else:
                bar.close()
        shard_attempts, shard_dirs = read_shards(partial, known)
        attempts = prior_attempts + shard_attempts
    elif not shard_dirs and old_meta is not None:
        logger.info("%s already holds %d episodes; nothing to collect.", out, stored)
        shutil.rmtree(partial)
        return old_meta

    seconds = (old_meta or {}).get("collect_seconds", 0.0) + time.perf_counter() - started
    meta = _consolidate(out, config, old_meta, shard_dirs, attempts, command, seconds=seconds)
    shutil.rmtree(partial)
    return meta


def _episode_runs(batch: TensorDictBase):
    """Consecutive rows of one episode in a collector batch (any batch shape)."""
    if batch.ndim > 1:
        # [workers, time]: keep each worker's rows in time order.
        for worker in batch.unbind(0):
            yield from _episode_runs(worker)
        return
    flat = batch
    ids = flat[EPISODE_KEY]
    _, counts = torch.unique_consecutive(ids, return_counts=True)
    start = 0
    for count in counts.tolist():
        yield flat[start : start + count]
        start += count


def _consolidate(out, config, old_meta, shard_dirs, attempts, command, *, seconds: float) -> dict:
    """One memmap of all stored episodes in id order (:func:`~rpt_torchrl.data.shards.consolidate`),
    then ``meta.json``, then cleanup."""
    if old_meta is None and not shard_dirs:
        raise DatasetError(
            f"no episode of {config.task} succeeded in {len(attempts)} attempts; nothing to store "
            "(use --keep-failures to keep failed episodes)."
        )
    version = (old_meta["data_version"] + 1) if old_meta else 0
    previous = out / old_meta["data_dir"] if old_meta is not None else None
    data_dir, lengths = consolidate(out, list(shard_dirs), previous=previous, version=version)
    data = TensorDict.load_memmap(data_dir)

    from rpt_torchrl.envs.make import robot_of

    robot = robot_of(config.task)
    stored = sorted((a for a in attempts if a["stored"]), key=lambda a: a["episode"])
    meta = {
        "format_version": FORMAT_VERSION,
        "task": config.task,
        "robot": robot.name,
        "cameras": list(config.cameras),
        "image_size": config.image_size if config.from_pixels else None,
        "control_hz": robot.control_hz,
        "state_dim": robot.state_dim,
        "action_dim": robot.action_dim,
        "num_episodes": len(stored),
        "num_steps": sum(lengths),
        "min_episode_length": min(lengths),
        "max_episode_length": max(lengths),
        "success_rate": sum(a["success"] for a in attempts) / len(attempts),
        "num_attempts": len(attempts),
        "episodes": [
            {"episode": a["episode"], "success": a["success"], "length": a["length"], "seed": config.seed + a["episode"]}
            for a in stored
        ],
        "attempts": attempts,
        "seeds": {"base": config.seed, "episode_seed": "base + episode", "expert_noise_seed": "(base, episode)"},
        "collection": config.identity(),
        "command": command,
        "collect_seconds": round(seconds, 1),  # over every call that added episodes (an interrupted one's lost)
        "statistics": {
            "state": statistics(data.get(STATE_KEY)),
            "action": statistics(data.get(ACTION_KEY)),
        },
        "data_dir": data_dir.name,
        "data_version": version,
    }
    write_json_atomic(out / META_FILE, meta)
    if old_meta is not None and old_meta["data_dir"] != data_dir.name:
        shutil.rmtree(out / old_meta["data_dir"], ignore_errors=True)
    return meta
