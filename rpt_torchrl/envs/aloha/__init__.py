"""The bimanual ALOHA simulation (two ViperX 300 arms) ACT was published on, as TorchRL envs.

Built with dm_control from the MJCF files and the task classes of the ``gym-aloha`` package
(:data:`GYM_ALOHA_VERSION`): the joint-space tasks ``TransferCubeTask`` and ``InsertionTask``,
and their mocap variants, which the scripted expert (:class:`~rpt_torchrl.expert.AlohaExpert`)
plans in. gym-aloha's own gym wrapper is not used: it keeps the object pose in a module
global and has no end-effector env.

Facts (ACT's, checked in its ``constants.py`` and ``record_sim_episodes.py``): control at 50 Hz
(:data:`DT` = 0.02 s, 10 physics steps of 2 ms), actions are 14 absolute joint targets (6 joints
and a normalized gripper opening in [0, 1] per arm, left then right), the state is the 14-d
``qpos`` in the same layout, the reward is ACT's stage (0-4) and success is reward 4;
scripted episodes are 400 steps long for both tasks.

gym-aloha is an optional dependency installed without its pins (it declares ``mujoco<3.9``
and ``dm-control<1.1``; its tasks run on the versions this project installs): see
:data:`INSTALL`. This module imports without it; building an env raises
:class:`~rpt_torchrl.errors.MissingExtraError` naming the command.
"""

from __future__ import annotations

import importlib
from types import ModuleType

from rpt_torchrl.errors import MissingExtraError

__all__ = [
    "ALOHA_CAMERAS", "ALOHA_TASKS", "DEFAULT_CAMERAS", "DT", "CONTROL_HZ", "GYM_ALOHA_VERSION", "INSTALL",
    "STATE_DIM", "ACTION_DIM", "EPISODE_STEPS", "make_aloha_env", "require_gym_aloha",
]

GYM_ALOHA_VERSION = "0.1.5"
"""The gym-aloha release whose assets and task classes the envs are built from."""
INSTALL = f'pip install -e ".[aloha]" && pip install --no-deps gym-aloha=={GYM_ALOHA_VERSION}'
"""The install the error names: the extra holds gym-aloha's real run-time needs (gymnasium, which its
``__init__`` imports); ``--no-deps`` keeps its ``mujoco<3.9`` / ``dm-control<1.1`` pins from
downgrading the project's MuJoCo."""

ALOHA_TASKS: dict[str, str] = {"aloha_transfer_cube": "transfer_cube", "aloha_insertion": "insertion"}
"""Our task name -> gym-aloha's (its MJCF files are ``bimanual_viperx_<name>.xml``)."""
EPISODE_STEPS = {"aloha_transfer_cube": 400, "aloha_insertion": 400}
"""ACT's scripted episode lengths (``SIM_TASK_CONFIGS[...]["episode_len"]``) at 50 Hz."""
ALOHA_CAMERAS: tuple[str, ...] = (
    "top", "angle", "left_pillar", "right_pillar", "front_close", "left_wrist", "right_wrist",
)
"""Every camera of the scene, in the fixed order used for latent tokens."""
DEFAULT_CAMERAS: tuple[str, ...] = ("top",)
"""ACT's (``camera_names: ['top']``)."""
DT = 0.02
CONTROL_HZ = 50
STATE_DIM = 14
"""Per arm, left then right: 6 joint positions (rad) and the gripper opening normalized to [0, 1]."""
ACTION_DIM = 14
"""Per arm, left then right: 6 absolute joint targets (rad) and the normalized gripper target (0 closed, 1 open)."""


def require_gym_aloha() -> ModuleType:
    """Imports ``gym_aloha``; missing, it raises a one-line :class:`MissingExtraError` naming :data:`INSTALL`.

    Examples:
        >>> require_gym_aloha().__name__  # doctest: +SKIP
        'gym_aloha'
    """
    try:
        return importlib.import_module("gym_aloha")
    except ImportError as err:
        raise MissingExtraError(
            f"the ALOHA tasks need gym-aloha {GYM_ALOHA_VERSION}, which is not installed: {INSTALL}"
        ) from err


def make_aloha_env(*args, **kwargs):
    """:func:`rpt_torchrl.envs.aloha.env.make_aloha_env`, imported on first use."""
    from rpt_torchrl.envs.aloha.env import make_aloha_env as make

    return make(*args, **kwargs)
