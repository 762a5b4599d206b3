"""The Franka Panda as a dm_control composer entity, built from ``assets/franka.xml``."""

from __future__ import annotations

import pathlib

import numpy as np
from dm_control import composer, mjcf

FRANKA_XML = pathlib.Path(__file__).parent / "assets" / "franka.xml"
"""The one model file: MuJoCo and Pinocchio both read it."""

ARM_JOINTS = tuple(f"joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("finger_joint1", "finger_joint2")
HOME_QPOS = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
"""Home arm configuration: TCP at about (0.307, 0, 0.487), pointing down."""
GRIPPER_OPEN = 0.08
"""Maximal opening (m); the gripper command is this width, 0 is closed."""
JOINT_VELOCITY_LIMITS = np.array([2.175, 2.175, 2.175, 2.175, 2.61, 2.61, 2.61])
GRIPPER_SPEED = 0.2
"""Per finger (m/s); the opening changes at twice this."""


class FrankaArm(composer.Entity):
    """A 7-DoF Franka Panda with its parallel-jaw hand, TCP site and hand camera.

    Its joint limits come from the model file; :attr:`action_low` / :attr:`action_high`
    bound the 8-dim action (7 joint targets + gripper opening).
    """

    def _build(self, name: str = "panda") -> None:
        self._mjcf_root = mjcf.from_path(str(FRANKA_XML))
        self._mjcf_root.model = name
        self._arm_joints = [self._mjcf_root.find("joint", j) for j in ARM_JOINTS]
        self._finger_joints = [self._mjcf_root.find("joint", j) for j in FINGER_JOINTS]
        self._actuators = list(self._mjcf_root.find_all("actuator"))
        self._tcp = self._mjcf_root.find("site", "tcp")
        self._hand_camera = self._mjcf_root.find("camera", "hand_camera")
        self._pads = [self._mjcf_root.find("geom", g) for g in ("left_pad", "right_pad")]
        self._geoms = list(self._mjcf_root.find_all("geom"))
        ranges = np.array([j.range for j in self._arm_joints], dtype=np.float64)
        self.action_low = np.concatenate([ranges[:, 0], [0.0]])
        self.action_high = np.concatenate([ranges[:, 1], [GRIPPER_OPEN]])

    @property
    def mjcf_model(self):
        return self._mjcf_root

    @property
    def arm_joints(self) -> list:
        return self._arm_joints

    @property
    def finger_joints(self) -> list:
        return self._finger_joints

    @property
    def actuators(self) -> list:
        """8 actuators: 7 joint servos, then the gripper-opening servo."""
        return self._actuators

    @property
    def tcp_site(self):
        return self._tcp

    @property
    def hand_camera(self):
        return self._hand_camera

    @property
    def finger_pads(self) -> list:
        """The two finger-pad geoms (left, right): contacts with both mean a grasp."""
        return self._pads

    @property
    def geoms(self) -> list:
        return self._geoms

    def state(self, physics) -> np.ndarray:
        """7 joint positions and the gripper opening (sum of the two finger slides)."""
        q = physics.bind(self._arm_joints).qpos
        width = physics.bind(self._finger_joints).qpos.sum()
        return np.concatenate([q, [width]])

    def set_configuration(self, physics, arm_qpos: np.ndarray, width: float) -> None:
        """Puts the arm at rest in a configuration, with matching servo targets."""
        physics.bind(self._arm_joints).qpos = arm_qpos
        physics.bind(self._arm_joints).qvel = 0.0
        physics.bind(self._finger_joints).qpos = width / 2
        physics.bind(self._finger_joints).qvel = 0.0
        physics.bind(self._actuators).ctrl = np.concatenate([arm_qpos, [width]])
