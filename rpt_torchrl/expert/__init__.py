"""Scripted experts: the Franka tasks' (Pinocchio kinematics on the package's Franka) and ACT's for ALOHA."""

from rpt_torchrl.expert.kinematics import FrankaKinematics, top_down_rotation
from rpt_torchrl.expert.planner import DEFAULT_NOISE, ExpertNoise, PickPlacePlanner, grasp_yaw
from rpt_torchrl.expert.aloha import AlohaExpert
from rpt_torchrl.expert.policy import ScriptedExpert, make_expert

__all__ = [
    "FrankaKinematics",
    "top_down_rotation",
    "ExpertNoise",
    "DEFAULT_NOISE",
    "PickPlacePlanner",
    "grasp_yaw",
    "ScriptedExpert",
    "AlohaExpert",
    "make_expert",
]
