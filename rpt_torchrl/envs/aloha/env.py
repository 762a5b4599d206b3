"""``make_aloha_env``: an ALOHA task as the same kind of TorchRL env as the Franka tasks."""

from __future__ import annotations

from collections.abc import Sequence

import torch

from rpt_torchrl.envs.aloha import EPISODE_STEPS, require_gym_aloha
from rpt_torchrl.envs.frames import FrameSchedule
from rpt_torchrl.envs.wrapper import ComposerWrapper

_PRIVILEGED_OBSERVABLES = ("object_pos", "object_quat")


class SuiteWrapper(ComposerWrapper):
    """:class:`~rpt_torchrl.envs.ComposerWrapper` for a ``dm_control.rl.control.Environment``.

    The same key map and float64 -> float32 casts; seeding reseeds the task's random state in
    place (``task.random``, which ``dm_control.suite`` tasks draw their episodes from) without
    the extra reset TorchRL's ``DMControlWrapper`` does, so an
    :class:`~rpt_torchrl.data.EpisodeSeeder` seed takes effect at the reset that follows it.

    Args:
        env: a ``dm_control.rl.control.Environment`` with ``flat_observation=False``.

    Keyword Args:
        key_map, **kwargs: as for :class:`~rpt_torchrl.envs.ComposerWrapper`.
    """

    def _check_kwargs(self, kwargs: dict):
        from dm_control.rl import control

        env = kwargs.get("env")
        if not isinstance(env, control.Environment):
            raise TypeError(f"env must be a dm_control.rl.control.Environment, got {type(env).__name__}.")

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:
            return
        self._env.task.random.seed(seed)


def make_aloha_env(
    task: str,
    *,
    cameras: Sequence[str] | None = None,
    image_size: int = 128,
    seed: int | None = None,
    from_pixels: bool = True,
    device: torch.device | str = "cpu",
    max_steps: int | None = None,
    end_after_success: int | None = None,
    render_quality: str = "fast",
    frame_schedule: FrameSchedule | None = None,
):
    """Builds ``aloha_transfer_cube`` or ``aloha_insertion`` as a TorchRL env.

    :func:`rpt_torchrl.envs.make_env` calls this for the ALOHA tasks; the keys are the Franka
    tasks': ``("observation", "image", cam)`` uint8 ``[H, W, 3]``, ``("observation", "state")``
    float32 ``[14]`` (per arm: 6 joint positions, gripper opening normalized to [0, 1]),
    ``action`` float32 ``[14]`` (absolute joint targets and normalized gripper targets at 50 Hz),
    ``("next", "success")`` (reward 4, ACT's definition), ``reward`` (ACT's stage, 0-4; the Franka
    tasks' is in [0, 1]), ``("privileged", "object_pos")`` ``[N, 3]`` and ``"object_quat"``
    ``[N, 4]`` (wxyz; the cube, or the peg then the socket) and ``is_init``.

    Args:
        task: ``aloha_transfer_cube`` or ``aloha_insertion``.

    Keyword Args:
        cameras: of ``top``, ``angle``, ``left_pillar``, ``right_pillar``, ``front_close``,
            ``left_wrist``, ``right_wrist``; ``None``: ACT's ``top``.
        image_size: side of the square images in pixels.
        seed: seed of the layouts; each reset draws the next one from it. An episode seeded with
            ``s`` (``env.set_seed(s)`` before its reset) has gym-aloha's layout for ``seed=s``.
        from_pixels: ``False`` renders nothing.
        device: device of the output tensors.
        max_steps: episode limit in control steps; ``None``: ACT's 400.
        end_after_success: end the episode (``terminated``) once success has held this many
            steps; ``None`` (the default) runs every episode to its limit, as ACT's demonstrations.
        render_quality: ``"fast"`` (no shadows, no multisampling: ~12 ms a 64 px frame on a CPU)
            or ``"gym_aloha"`` (the MJCF's shadows and 4x multisampling, ~12x slower).
        frame_schedule: render only the steps an open-loop executor reads
            (:class:`~rpt_torchrl.envs.frames.FrameSchedule`; ``("observation", "rendered")`` says
            which). Defaults to ``None`` (every step).

    Raises:
        MissingExtraError: gym-aloha is not installed (the message names the install command).
        ValueError: an unknown task or camera, a non-positive image size or limit.

    Examples:
        >>> from rpt_torchrl.envs import make_env
        >>> env = make_env("aloha_transfer_cube", cameras=("top",), image_size=32, seed=0)  # doctest: +SKIP
        >>> td = env.rollout(3)  # doctest: +SKIP
        >>> td["next", "observation", "state"].shape, td["observation", "image", "top"].shape  # doctest: +SKIP
        (torch.Size([3, 14]), torch.Size([3, 32, 32, 3]))
    """
    from rpt_torchrl.envs.make import _validate, wrap_env

    cameras = _validate(task, cameras, image_size, from_pixels, max_steps)
    require_gym_aloha()
    from rpt_torchrl.envs.aloha.tasks import JOINT_TASKS, control_env

    rendered = cameras if from_pixels else ()
    steps = EPISODE_STEPS[task] if max_steps is None else max_steps
    suite_task = JOINT_TASKS[task](cameras=rendered, image_size=image_size, end_after_success=end_after_success,
                                    render_quality=render_quality, frame_schedule=frame_schedule)
    environment = control_env(task, suite_task, steps=steps)
    return wrap_env(environment, wrapper=SuiteWrapper, task=task, cameras=rendered,
                    privileged=_PRIVILEGED_OBSERVABLES, max_steps=steps, seed=seed, device=device)
