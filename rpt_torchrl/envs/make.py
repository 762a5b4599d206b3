"""``make_env``: one of the RPT tasks (Franka) or the ALOHA tasks as a TorchRL environment."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from typing import TYPE_CHECKING

import torch
from torchrl.envs import InitTracker, TransformedEnv

from rpt_torchrl.envs import aloha
from rpt_torchrl.envs.simulator_check import check_simulator
from rpt_torchrl.keys import (ACTION_DIM, CAMERAS, CONTROL_HZ, PRIVILEGED, RENDERED_KEY, STATE_DIM, STATE_KEY,
                              SUCCESS_KEY, image_key)

if TYPE_CHECKING:
    from rpt_torchrl.envs.wrapper import ComposerWrapper

_PRIVILEGED_OBSERVABLES = ("object_pos", "object_quat", "object_size", "tcp_pos", "target", "goal_pos")


@dataclasses.dataclass(frozen=True)
class Robot:
    """What a dataset records about the robot of a task.

    Attributes:
        name: ``meta.json``'s ``robot``.
        cameras: every camera it has, in latent-token order.
        default_cameras: the cameras ``make_env`` renders when none are named.
        control_hz: control rate.
        state_dim: size of ``("observation", "state")``.
        action_dim: size of ``action``.
    """

    name: str
    cameras: tuple[str, ...]
    default_cameras: tuple[str, ...]
    control_hz: int
    state_dim: int
    action_dim: int


ROBOTS = {
    "franka": Robot("franka_panda (rpt_torchrl/envs/assets/franka.xml)", CAMERAS, CAMERAS, CONTROL_HZ, STATE_DIM,
                    ACTION_DIM),
    "aloha": Robot("aloha", aloha.ALOHA_CAMERAS, aloha.DEFAULT_CAMERAS, aloha.CONTROL_HZ, aloha.STATE_DIM,
                   aloha.ACTION_DIM),
}


def env_tasks() -> list[str]:
    """Every task :func:`make_env` builds: the Franka tasks (``TASKS``), then the ALOHA tasks."""
    from rpt_torchrl.envs.tasks import TASKS

    return [*TASKS, *aloha.ALOHA_TASKS]


def robot_of(task: str) -> Robot:
    """The :class:`Robot` of ``task``; an unknown task raises a ``ValueError`` naming the known ones.

    Examples:
        >>> robot_of("aloha_insertion").control_hz, robot_of("pick").state_dim
        (50, 8)
    """
    from rpt_torchrl.envs.tasks import TASKS

    if task in aloha.ALOHA_TASKS:
        return ROBOTS["aloha"]
    if task in TASKS:
        return ROBOTS["franka"]
    raise ValueError(f"task={task!r} is unknown; allowed: {sorted(env_tasks())}.")


def _validate(task: str, cameras: Sequence[str] | None, image_size: int, from_pixels: bool,
              max_steps) -> tuple[str, ...]:
    """The checked camera tuple (``None``: the robot's default cameras); one-line ``ValueError`` otherwise."""
    robot = robot_of(task)
    if cameras is None:
        cameras = robot.default_cameras
    if isinstance(cameras, str):
        cameras = tuple(c for c in cameras.split(",") if c)
    cameras = tuple(cameras)
    unknown = [c for c in cameras if c not in robot.cameras]
    if unknown:
        raise ValueError(f"cameras={list(cameras)} contains unknown {unknown}; allowed: {list(robot.cameras)}.")
    if len(set(cameras)) != len(cameras):
        raise ValueError(f"cameras={list(cameras)} names a camera twice.")
    if from_pixels and not cameras:
        raise ValueError("cameras is empty but from_pixels=True: name at least one camera or pass from_pixels=False.")
    if isinstance(image_size, bool) or not isinstance(image_size, int) or image_size <= 0:
        raise ValueError(f"image_size must be a positive int (pixels per side); got {image_size!r}.")
    if max_steps is not None and (not isinstance(max_steps, int) or max_steps <= 0):
        raise ValueError(f"max_steps must be a positive int or None (the task's default); got {max_steps!r}.")
    return cameras


def wrap_env(
    environment,
    *,
    wrapper: type[ComposerWrapper],
    task: str,
    cameras: tuple[str, ...],
    privileged: Sequence[str],
    max_steps: int,
    seed: int | None = None,
    device: torch.device | str = "cpu",
) -> TransformedEnv:
    """Wraps a dm_control environment as an RPT TorchRL env: our keys, ``is_init``, task, cameras, limit.

    :func:`make_env` (the Franka tasks) and :func:`~rpt_torchrl.envs.aloha.env.make_aloha_env`
    (the ALOHA tasks) both end here, so the two robots' envs have the same keys, transforms and
    attributes: the observables ``state``, ``success``, each of ``privileged`` and
    ``image_<cam>`` map to ``("observation", "state")``, ``success``, ``("privileged", name)``
    and ``("observation", "image", cam)``.

    Args:
        environment: the dm_control environment, of the kind ``wrapper`` takes.

    Keyword Args:
        wrapper: the :class:`~rpt_torchrl.envs.ComposerWrapper` class that wraps ``environment``
            (``ComposerWrapper`` for composer, ``SuiteWrapper`` for ``dm_control.rl.control``).
        task: the task name, kept as ``env.task_name``.
        cameras: the cameras it renders (empty when not from pixels), kept as ``env.cameras``.
        privileged: the observables mapped to ``("privileged", name)``.
        max_steps: the episode limit in control steps, kept as ``env.max_steps``.
        seed: passed to ``env.set_seed`` unless ``None``. Defaults to ``None``.
        device: device of the output tensors. Defaults to ``"cpu"``.

    Returns:
        A :class:`~torchrl.envs.TransformedEnv`: the wrapper with an
        :class:`~torchrl.envs.InitTracker` (``is_init`` marks episode starts).
    """
    key_map = {"state": STATE_KEY, "success": SUCCESS_KEY}
    key_map.update({name: (PRIVILEGED, name) for name in privileged})
    key_map.update({f"image_{cam}": image_key(cam) for cam in cameras})
    key_map["rendered"] = RENDERED_KEY  # a task with a FrameSchedule says which steps it rendered
    base = wrapper(environment, key_map=key_map, device=device)
    # is_init marks episode starts for policies that keep state (the expert, chunk actors).
    env = TransformedEnv(base, InitTracker())
    env.task_name = task
    env.cameras = cameras
    env.max_steps = max_steps
    if seed is not None:
        env.set_seed(seed)
    return env


def make_env(
    task: str,
    *,
    cameras: Sequence[str] | None = None,
    image_size: int = 128,
    seed: int | None = None,
    from_pixels: bool = True,
    device: torch.device | str = "cpu",
    max_steps: int | None = None,
    recompile_every_episode: bool = False,
    **task_kwargs,
):
    """Builds an RPT task (``pick``, ``bin_pick``, ``stack``, ``destack``) or an ALOHA task as a TorchRL env.

    ``aloha_transfer_cube`` and ``aloha_insertion`` are built by
    :func:`~rpt_torchrl.envs.aloha.env.make_aloha_env` (the same keys; 14-d state and action at
    50 Hz; its own keyword arguments), which needs gym-aloha (:data:`rpt_torchrl.envs.aloha.INSTALL`).
    What follows describes the Franka tasks.

    Observations follow ``rpt_torchrl.keys``: ``("observation", "image", cam)`` uint8
    ``[H, W, 3]`` per camera, ``("observation", "state")`` float32 ``[8]`` (7 joint positions,
    gripper opening), ``success`` bool ``[1]``, and ``("privileged", name)`` for the scripted
    expert and metrics only (``object_pos [N, 3]``, ``object_quat [N, 4]`` wxyz,
    ``object_size [N, 3]`` half-extents, ``tcp_pos [3]``, ``target [1]`` index of the object
    to pick, ``goal_pos [3]`` where it should go). ``action`` is float32 ``[8]``: absolute
    joint targets and gripper opening at 10 Hz, bounded by the Franka's limits. The episode
    ends with ``truncated`` after ``max_steps`` steps (100; stack 200); ``reward`` is a
    staged dense reward in ``[0, 1]`` that equals 1 on success.

    Args:
        task: the task name.

    Keyword Args:
        cameras: cameras to render, a subset of ``("hand", "left", "right")``; ``None``: all three.
        image_size: side of the square images in pixels.
        seed: seed of the environment's random state (object layout, colours, arm start).
        from_pixels: ``False`` renders nothing (fast expert runs, RL from state).
        device: device of the output tensors.
        max_steps: episode limit in control steps; ``None`` takes the task's default.
        recompile_every_episode: recompile the MJCF into a new physics (and GL context) at
            every reset, as composer does by default. The tasks never edit their MJCF after
            construction, so by default the one physics is reset instead: the same episodes,
            about 0.5 s less per reset with cameras. Pass ``True`` if you edit the task's MJCF
            between episodes.
        **task_kwargs: passed to the composer task (e.g. ``num_cubes`` for pick,
            ``arm_start_noise``, ``cache_cameras``, ``frame_schedule``: render only the steps an
            open-loop executor reads, :class:`~rpt_torchrl.envs.frames.FrameSchedule`, with
            ``("observation", "rendered")`` saying which; the ALOHA tasks take it too).

    Returns:
        A :class:`~torchrl.envs.TransformedEnv`: the :class:`~rpt_torchrl.envs.ComposerWrapper`
        with an :class:`~torchrl.envs.InitTracker` (``is_init`` marks episode starts).
        ``env.base_env`` is the wrapper; ``env.base_env._env`` the composer environment.

    Raises:
        ValueError: on an unknown task or camera, or a non-positive image size or limit.
        MissingExtraError: an ALOHA task without gym-aloha installed.
        UnsupportedSimulatorError: a Franka task on a MuJoCo release that cannot integrate its
            gripper (4.2.0; see :mod:`rpt_torchrl.envs.simulator_check`).

    Examples:
        >>> from rpt_torchrl.envs import make_env
        >>> env = make_env("stack", cameras=("left",), image_size=64, seed=0)
        >>> td = env.reset()
        >>> td["observation", "image", "left"].shape
        torch.Size([64, 64, 3])
        >>> td["privileged", "object_pos"].shape
        torch.Size([2, 3])
    """
    if task in aloha.ALOHA_TASKS:
        return aloha.make_aloha_env(task, cameras=cameras, image_size=image_size, seed=seed, from_pixels=from_pixels,
                                    device=device, max_steps=max_steps, **task_kwargs)
    cameras = _validate(task, cameras, image_size, from_pixels, max_steps)
    check_simulator()
    # The GL backend was chosen when rpt_torchrl.envs was imported, before dm_control.
    from dm_control import composer

    from rpt_torchrl.envs.tasks import EPISODE_STEPS, TASKS
    from rpt_torchrl.envs.wrapper import ComposerWrapper

    rendered = cameras if from_pixels else ()
    composer_task = TASKS[task](cameras=rendered, image_size=image_size, **task_kwargs)
    steps = EPISODE_STEPS[task] if max_steps is None else max_steps
    environment = composer.Environment(
        composer_task,
        # Half a step of slack: the float clock after N steps may read just under N * 0.1 s.
        time_limit=(steps - 0.5) * composer_task.control_timestep,
        random_state=seed,
        strip_singleton_obs_buffer_dim=True,
        raise_exception_on_physics_error=True,
        recompile_mjcf_every_episode=recompile_every_episode,
    )
    return wrap_env(environment, wrapper=ComposerWrapper, task=task, cameras=rendered,
                    privileged=_PRIVILEGED_OBSERVABLES, max_steps=steps, seed=seed, device=device)
