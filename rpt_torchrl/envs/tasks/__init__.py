"""The four RPT tasks as dm_control composer tasks."""

from rpt_torchrl.envs.tasks.base import FrankaTask, SceneState
from rpt_torchrl.envs.tasks.bin_pick import BinPick
from rpt_torchrl.envs.tasks.pick import Pick
from rpt_torchrl.envs.tasks.stack import Destack, Stack

TASKS = {"pick": Pick, "bin_pick": BinPick, "stack": Stack, "destack": Destack}
"""Task name -> composer task class."""

EPISODE_STEPS = {"pick": 100, "bin_pick": 100, "stack": 200, "destack": 100}
"""Default episode limits at 10 Hz."""

__all__ = ["TASKS", "EPISODE_STEPS", "FrankaTask", "SceneState", "Pick", "BinPick", "Stack", "Destack"]
