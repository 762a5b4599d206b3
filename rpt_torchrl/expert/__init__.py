"""Scripted experts for the RPT tasks (Pinocchio kinematics on the package's Franka)."""

from rpt_torchrl.expert.kinematics import FrankaKinematics, top_down_rotation

__all__ = ["FrankaKinematics", "top_down_rotation"]
