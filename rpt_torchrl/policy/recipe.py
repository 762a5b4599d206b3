"""Putting an actor in the env: the observation pipeline and the execution wrapper."""

from __future__ import annotations

import functools
from collections.abc import Callable, Iterable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

import torch
from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv, Transform, TransformedEnv
from torchrl.modules import MultiStepActorWrapper

from rpt_torchrl.data.episodes import EpisodeSeeder
from rpt_torchrl.keys import CAMERAS, CHUNK_KEY, LATENT_KEY, RENDERED_KEY, image_key
from rpt_torchrl.policy.context import SensorimotorContext
from rpt_torchrl.policy.ensemble import TemporalEnsembleWrapper

if TYPE_CHECKING:  # importing rpt_torchrl.envs loads dm_control and picks a GL backend: only where envs are made
    from rpt_torchrl.envs.frames import FrameSchedule


def policy_env(
    task: str,
    *,
    encoder: nn.Module | None,
    context_length: int,
    image_mean: Sequence[float] | None = None,
    image_std: Sequence[float] | None = None,
    cameras: Sequence[str] = CAMERAS,
    image_size: int = 64,
    episode_ids: Iterable[int] | None = None,
    seed: int = 0,
    episodes_per_layout: int = 1,
    end_after_success: int | None = 1,
    max_steps: int | None = None,
    env_options: Mapping[str, Any] | None = None,
    transforms: Callable[[], Sequence[Transform]] | None = None,
    frame_schedule: FrameSchedule | None = None,
) -> EnvBase:
    """One env as an RPT policy sees it: ``make_env`` + ``LatentVisionTransform`` + ``SensorimotorContext``.

    Args:
        task: the task name.

    Keyword Args:
        encoder: the frozen vision encoder (``None``: state-only env without latents, for
            actors that do not look, such as :class:`~rpt_torchrl.policy.ExpertChunkOracle`).
        context_length: the actor's ``T``.
        image_mean, image_std: the encoder's input normalization (default ImageNet's); an
            encoded dataset's ``meta["encoder"]`` records them.
        cameras, image_size: rendering (the image size the encoder was trained on).
        episode_ids: ids of the episodes to run; episode ``i`` is seeded ``seed + i``
            (:class:`~rpt_torchrl.data.EpisodeSeeder`); ``None`` seeds the env once with ``seed``.
        episodes_per_layout: consecutive ids that share a layout (``seed + i // episodes_per_layout``).
            Defaults to ``1``.
        end_after_success: end episodes this many steps after success (``None``: never).
        max_steps: episode length (default: the task's).
        env_options: further :func:`~rpt_torchrl.envs.make_env` keyword options (such as
            ``cache_cameras=False``, the old rendering path a benchmark compares against).
            Defaults to ``None``.
        transforms: makes further transforms appended last (an RL agent's). Defaults to ``None``.
        frame_schedule: render and encode only the steps an open-loop executor reads
            (:func:`frame_schedule_for` gives the one of ``make_policy``'s executor); the other
            steps' latents are zeros, which no query reads. Defaults to ``None`` (every step).

    Examples:
        >>> env = policy_env("pick", encoder=None, context_length=4)
        >>> env.reset()["context", "state"].shape
        torch.Size([4, 8])
    """
    env = rendering_env(task, pixels=encoder is not None, cameras=cameras, image_size=image_size,
                        episode_ids=episode_ids, seed=seed, episodes_per_layout=episodes_per_layout,
                        end_after_success=end_after_success, max_steps=max_steps, env_options=env_options,
                        frame_schedule=frame_schedule)
    for transform in policy_transforms(encoder, context_length=context_length, cameras=cameras,
                                       image_mean=image_mean, image_std=image_std,
                                       frames_scheduled=frame_schedule is not None):
        env.append_transform(transform)
    for transform in transforms() if transforms is not None else ():
        env.append_transform(transform)
    return env


def rendering_env(task: str, *, pixels: bool, cameras: Sequence[str] = CAMERAS, image_size: int = 64,
                  episode_ids: Iterable[int] | None = None, seed: int = 0, episodes_per_layout: int = 1,
                  end_after_success: int | None = 1, max_steps: int | None = None,
                  env_options: Mapping[str, Any] | None = None,
                  frame_schedule: FrameSchedule | None = None) -> EnvBase:
    """The env part of :func:`policy_env`: ``make_env`` (rendering ``cameras`` when ``pixels``) and
    the :class:`~rpt_torchrl.data.EpisodeSeeder`; the other arguments are :func:`policy_env`'s."""
    from rpt_torchrl.envs import make_env

    scheduled = {"frame_schedule": frame_schedule} if frame_schedule is not None and pixels else {}
    env = make_env(task, cameras=cameras if pixels else (), image_size=image_size, from_pixels=pixels,
                   seed=seed if episode_ids is None else None, end_after_success=end_after_success,
                   max_steps=max_steps, **scheduled, **(env_options or {}))
    if episode_ids is not None:
        env.append_transform(EpisodeSeeder(episode_ids, seed=seed, episodes_per_layout=episodes_per_layout))
    return env


def policy_transforms(encoder: nn.Module | None, *, context_length: int, cameras: Sequence[str] = CAMERAS,
                      image_mean: Sequence[float] | None = None, image_std: Sequence[float] | None = None,
                      frames_scheduled: bool = False) -> list[Transform]:
    """The observation part of :func:`policy_env`, in its order: the frames' latents
    (``LatentVisionTransform``, when there is an ``encoder``; with ``frames_scheduled`` only the
    frames the env says it rendered, :data:`~rpt_torchrl.keys.RENDERED_KEY`), then the context
    window of them (``SensorimotorContext`` reads the latents the first one writes)."""
    transforms: list[Transform] = []
    if encoder is not None:
        from rpt_torchrl.vision import LatentVisionTransform

        norm = {k: v for k, v in (("mean", image_mean), ("std", image_std)) if v is not None}
        transforms.append(LatentVisionTransform(encoder, in_keys=[image_key(c) for c in cameras], **norm,
                                                rendered_key=RENDERED_KEY if frames_scheduled else None))
    transforms.append(SensorimotorContext(context_length, latent_key=None if encoder is None else LATENT_KEY))
    return transforms


_OBSERVATION_OPTIONS = ("encoder", "context_length", "image_mean", "image_std", "transforms")
"""The :func:`policy_env` options of :func:`policy_transforms` alone (``cameras`` is both parts')."""


def batched_policy_env(task: str, *, num_envs: int, episodes: int | Sequence[int], seed: int,
                       parallel: bool = True, device: str | torch.device | None = None, **kwargs) -> EnvBase:
    """``num_envs`` :func:`policy_env` workers sharing the episodes round-robin.

    Worker ``w`` runs the ``w``-th, ``(w + num_envs)``-th, … of the episode ids; once its share is
    done it runs surplus episodes with negative ids, which evaluation ignores. ``ParallelEnv``
    (one process per worker) or ``SerialEnv``.

    Keyword Args:
        num_envs: workers.
        episodes: the episodes to share: a count ``n`` (ids ``0 … n-1``) or the ids themselves
            (a resumed evaluation runs only the ones it has not finished).
        seed: episode ``i`` is seeded ``seed + i``.
        parallel: ``ParallelEnv`` (``False``, or one worker: ``SerialEnv``). Defaults to ``True``.
        device: where the observation transforms run. Defaults to ``None``: in each worker, on
            its CPU, each worker with its own copy of the encoder (on a CPU the workers encode in
            parallel). A device (a GPU): the workers only render, the batched env's outputs move
            to ``device``, and ``LatentVisionTransform`` then ``SensorimotorContext`` (then
            ``transforms``) run there on the batched env (``TransformedEnv(ParallelEnv(...), ...)``), so one encoder call
            takes the frames of all workers.
        **kwargs: the other :func:`policy_env` options.
    """
    cls = ParallelEnv if parallel and num_envs > 1 else SerialEnv
    options = {"mp_start_method": "spawn"} if cls is ParallelEnv else {}
    ids = list(range(episodes)) if isinstance(episodes, int) else list(episodes)
    shares = [ids[w::num_envs] for w in range(num_envs)]
    if device is None:
        factories = [functools.partial(policy_env, task, episode_ids=shares[w], seed=seed, **kwargs)
                     for w in range(num_envs)]
        return cls(num_envs, factories, **options)
    observation = {k: kwargs.pop(k) for k in _OBSERVATION_OPTIONS if k in kwargs}
    encoder, transforms = observation.pop("encoder"), observation.pop("transforms", None)
    observation["frames_scheduled"] = kwargs.get("frame_schedule") is not None
    cameras = kwargs.get("cameras", CAMERAS)
    factories = [functools.partial(rendering_env, task, pixels=encoder is not None,
                                   episode_ids=shares[w], seed=seed, **kwargs)
                 for w in range(num_envs)]
    env = TransformedEnv(cls(num_envs, factories, device=device, **options))
    for transform in policy_transforms(encoder, cameras=cameras, **observation):
        env.append_transform(transform.to(device))
    for transform in transforms() if transforms is not None else ():
        env.append_transform(transform.to(device))
    return env


def make_policy(actor: TensorDictModuleBase, *, chunk_size: int, replan_interval: int | None = None,
                temporal_ensemble: float | None = None) -> TensorDictModuleBase:
    """The executor around a chunk actor, for batched envs.

    Keyword Args:
        chunk_size: the actor's ``H``.
        replan_interval: execute this many actions of each chunk before re-querying
            (``MultiStepActorWrapper``; default ``H``, as in the paper; 1 re-plans every step).
        temporal_ensemble: query every step and ensemble overlapping chunks with this decay
            (:class:`TemporalEnsembleWrapper`, whose history travels in the tensordict at
            ``("ensemble", "chunks"|"valid")``) instead.
    """
    if temporal_ensemble is not None:
        if replan_interval not in (None, 1):
            raise ValueError("temporal_ensemble queries the actor at every step: leave replan_interval unset.")
        return TemporalEnsembleWrapper(actor, decay=temporal_ensemble)
    return MultiStepActorWrapper(actor, n_steps=chunk_size, chunk_keys=[CHUNK_KEY],
                                 replan_interval=replan_interval or chunk_size)


def frame_schedule_for(policy: TensorDictModuleBase, *, context_length: int) -> FrameSchedule | None:
    """The :class:`~rpt_torchrl.envs.frames.FrameSchedule` of the steps ``policy`` reads, or ``None``
    when it reads every step (a :class:`TemporalEnsembleWrapper`, ``replan_interval`` 1, or a
    context at least as long as the replan interval).

    Only ``MultiStepActorWrapper`` queries on a fixed schedule (every ``replan_interval`` steps from
    each reset); any other policy gets ``None``, so nothing it might read goes unrendered.

    Examples:
        >>> from tensordict.nn import TensorDictModule
        >>> from torch import nn
        >>> actor = TensorDictModule(nn.Linear(1, 16 * 8), in_keys=["x"], out_keys=[CHUNK_KEY])
        >>> frame_schedule_for(make_policy(actor, chunk_size=16), context_length=8)
        FrameSchedule(interval=16, context=8)
        >>> frame_schedule_for(make_policy(actor, chunk_size=16, temporal_ensemble=0.01), context_length=8) is None
        True
    """
    if type(policy) is not MultiStepActorWrapper:
        return None
    from rpt_torchrl.envs.frames import FrameSchedule

    schedule = FrameSchedule(interval=int(policy.replan_interval), context=int(context_length))
    return None if schedule.every_step else schedule
