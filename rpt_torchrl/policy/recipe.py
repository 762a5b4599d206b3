"""Putting an actor in the env: the observation pipeline and the execution wrapper."""

from __future__ import annotations

import functools
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

from tensordict.nn import TensorDictModuleBase
from torch import nn
from torchrl.envs import EnvBase, ParallelEnv, SerialEnv
from torchrl.modules import MultiStepActorWrapper

from rpt_torchrl.data.episodes import EpisodeSeeder
from rpt_torchrl.keys import CAMERAS, CHUNK_KEY, LATENT_KEY, image_key
from rpt_torchrl.policy.context import SensorimotorContext
from rpt_torchrl.policy.ensemble import TemporalEnsembleWrapper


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
    end_after_success: int | None = 1,
    max_steps: int | None = None,
    env_options: Mapping[str, Any] | None = None,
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
        end_after_success: end episodes this many steps after success (``None``: never).
        max_steps: episode length (default: the task's).
        env_options: further :func:`~rpt_torchrl.envs.make_env` keyword options (such as
            ``cache_cameras=False``, the old rendering path a benchmark compares against).
            Defaults to ``None``.

    Examples:
        >>> env = policy_env("pick", encoder=None, context_length=4)
        >>> env.reset()["context", "state"].shape
        torch.Size([4, 8])
    """
    from rpt_torchrl.envs import make_env

    env = make_env(task, cameras=cameras if encoder is not None else (), image_size=image_size,
                   from_pixels=encoder is not None, seed=seed if episode_ids is None else None,
                   end_after_success=end_after_success, max_steps=max_steps, **(env_options or {}))
    if episode_ids is not None:
        env.append_transform(EpisodeSeeder(episode_ids, seed=seed))
    if encoder is not None:
        from rpt_torchrl.vision import LatentVisionTransform

        norm = {k: v for k, v in (("mean", image_mean), ("std", image_std)) if v is not None}
        env.append_transform(LatentVisionTransform(encoder, in_keys=[image_key(c) for c in cameras], **norm))
    env.append_transform(SensorimotorContext(context_length, latent_key=None if encoder is None else LATENT_KEY))
    return env


def batched_policy_env(task: str, *, num_envs: int, episodes: int, seed: int, parallel: bool = True,
                       **kwargs) -> EnvBase:
    """``num_envs`` :func:`policy_env` workers sharing episodes ``0 … episodes-1`` round-robin.

    Worker ``w`` runs episodes ``w, w + num_envs, …``; once its share is done it runs surplus
    episodes with negative ids, which evaluation ignores. ``ParallelEnv`` (one process per
    worker, each with its own copy of the encoder) or ``SerialEnv``.
    """
    factories = [functools.partial(policy_env, task, episode_ids=range(w, episodes, num_envs), seed=seed, **kwargs)
                 for w in range(num_envs)]
    cls = ParallelEnv if parallel and num_envs > 1 else SerialEnv
    if cls is ParallelEnv:
        return ParallelEnv(num_envs, factories, mp_start_method="spawn")
    return SerialEnv(num_envs, factories)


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
