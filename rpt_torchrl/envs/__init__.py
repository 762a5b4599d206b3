"""The simulated Franka (MJCF model, composer tasks), the ALOHA tasks (:mod:`rpt_torchrl.envs.aloha`) and ``make_env``.

Rendering needs a headless GL backend chosen before dm_control loads MuJoCo's GL: importing
this package does that (EGL, else OSMesa; a ``MUJOCO_GL`` you set wins).
"""

import warnings

from rpt_torchrl._rendering import select_rendering_backend

select_rendering_backend()

with warnings.catch_warnings():
    # dm_control.composer turns every DeprecationWarning on for the whole process when it is
    # imported (warnings.simplefilter("always", DeprecationWarning)); keep the user's filters.
    import dm_control.composer  # noqa: E402,F401

from rpt_torchrl.envs.aloha import ALOHA_TASKS  # noqa: E402
from rpt_torchrl.envs.make import ROBOTS, Robot, env_tasks, make_env, robot_of  # noqa: E402
from rpt_torchrl.envs.robot import FRANKA_XML, HOME_QPOS, FrankaArm  # noqa: E402
from rpt_torchrl.envs.tasks import EPISODE_STEPS, TASKS  # noqa: E402
from rpt_torchrl.envs.wrapper import ComposerWrapper  # noqa: E402

__all__ = ["make_env", "ComposerWrapper", "FrankaArm", "FRANKA_XML", "HOME_QPOS", "TASKS", "EPISODE_STEPS", "ALOHA_TASKS",
           "ROBOTS", "Robot", "env_tasks", "robot_of"]
