"""A behaviour-cloned actor as the data source of ``rpt-torchrl collect``: its own episodes, kept on success.

Success-filtered self-imitation (expert iteration; reward-weighted regression with 0/1 weights)
improves a policy from its reward alone: roll it out on new layouts, keep the episodes that
succeed, and behaviour-clone again on the demonstrations plus those. Every update is supervised
regression on whole successful episodes, so it inherits BC's stability; PPO on this task, at the
episodes two CPU cores afford, estimated a direction that was noise and lowered success in every
setting that moved the policy (``results/rl_finetune/``).

This module is the collection half: the fine-tuned :class:`~rpt_torchrl.models.ActionChunkActor`
runs inside the collection env exactly as it is evaluated (queried every step, its chunks
temporally ensembled, by the same :class:`~rpt_torchrl.agents.BasePolicyTransform` RL fine-tuning
builds on), behind the frozen vision, and :func:`~rpt_torchrl.data.collection.collect` stores its episodes in
the expert's dataset format (frames, state, action, success), so ``rpt-torchrl encode`` and
``rpt-torchrl finetune`` take them as they take demonstrations::

    rpt-torchrl collect --task pick --policy runs/small/finetune --episodes 100 --seed 2000000 --out runs/si/pick
"""

from __future__ import annotations

import functools
import os
import pathlib
from typing import Any

from tensordict.nn import TensorDictModule, TensorDictModuleBase
from torch import nn

from rpt_torchrl.agents.residual import BASE_ACTION_KEY, BasePolicyTransform
from rpt_torchrl.keys import ACTION_KEY, CONTEXT, LATENT_KEY

ROLLOUT_ONLY_KEYS = (LATENT_KEY, CONTEXT, "base")
"""What the policy's observation pipeline adds to a collection row (latents, the context window,
the frozen actor's outputs and ensemble state); not stored, so a rollout dataset has the
expert's keys and is encoded like any other."""


def policy_inputs(policy_run: str | os.PathLike) -> dict[str, Any]:
    """What a fine-tuned run's actor needs from the env: ``cameras`` and ``image_size`` (those its
    encoded data was rendered at), and the checkpoint's identity (``run``, ``sha256``).

    Raises:
        ValueError: the run is a peer's (``act``, ``diffusion``): rollouts build on an RPT or scratch chunk actor.
    """
    from rpt_torchrl.data.format import read_meta
    from rpt_torchrl.train.checkpoint import CHECKPOINT_FILE, load_checkpoint
    from rpt_torchrl.train.finetune import actor_inputs
    from rpt_torchrl.vision.checkpoint import sha256_file

    payload = load_checkpoint(policy_run, kind="finetune")
    if payload.get("method", "rpt") != "rpt":
        raise ValueError(f"policy={policy_run} is a {payload['method']!r} run: rollouts build on an RPT or scratch "
                         "chunk actor (`rpt-torchrl finetune --method rpt`).")
    cameras, _ = actor_inputs(payload)
    image_size = read_meta(payload["data"]["paths"][0]).get("image_size") or 64
    run = pathlib.Path(policy_run)
    checkpoint = run / CHECKPOINT_FILE if run.is_dir() else run
    return {"cameras": tuple(cameras), "image_size": int(image_size),
            "run": str(run.resolve()), "sha256": sha256_file(checkpoint)}


def actor_rollouts(config) -> tuple[TensorDictModuleBase, Any, tuple]:
    """The pieces :func:`~rpt_torchrl.data.collection.collect` runs a ``config.policy`` collection with:
    ``(policy, env factory taking ``episode_ids=``, keys not stored)``.

    The env is :func:`~rpt_torchrl.policy.policy_env` with the frozen actor in it
    (:class:`~rpt_torchrl.agents.BasePolicyTransform`, its decay ``config.decay``); the collector's
    policy only executes the action the actor chose, so the actor's ensemble state travels in the
    observation and the env works under TorchRL's collectors and their worker processes.
    """
    from rpt_torchrl.evaluate import policy_encoder
    from rpt_torchrl.policy import policy_env
    from rpt_torchrl.train.checkpoint import load_checkpoint
    from rpt_torchrl.train.finetune import actor_inputs, load_actor

    payload = load_checkpoint(config.policy, kind="finetune")
    actor, _ = load_actor(config.policy)
    vision, loaded, _ = policy_encoder(payload)
    _, context_length = actor_inputs(payload)
    transforms = functools.partial(_frozen_actor, actor, decay=config.decay)
    make_env = functools.partial(policy_env, config.task, encoder=vision, context_length=context_length,
                                 cameras=config.cameras, image_size=config.image_size, image_mean=loaded["mean"],
                                 image_std=loaded["std"], seed=config.seed,
                                 end_after_success=config.end_after_success, transforms=transforms)
    return execute_base_action(), make_env, ROLLOUT_ONLY_KEYS


def execute_base_action() -> TensorDictModule:
    """The collector's policy in a rollout env: the frozen actor's action, executed as it is.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> execute_base_action()(TensorDict({"base": {"action": torch.ones(2, 8)}}, [2]))["action"].shape
        torch.Size([2, 8])
    """
    return TensorDictModule(nn.Identity(), in_keys=[BASE_ACTION_KEY], out_keys=[ACTION_KEY])


def _frozen_actor(actor, *, decay: float) -> list:
    return [BasePolicyTransform(actor, decay=decay)]
