"""Franka kinematics with Pinocchio, on the same MJCF file the simulator loads."""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from rpt_torchrl.envs.robot import FRANKA_XML, HOME_QPOS

TOP_DOWN = np.diag([1.0, -1.0, -1.0])
"""TCP orientation pointing straight down (z_tcp = -z_world), fingers closing along world y."""


def top_down_rotation(yaw: float) -> np.ndarray:
    """TCP rotation pointing down, rotated by ``yaw`` about the world z axis."""
    c, s = np.cos(yaw), np.sin(yaw)
    rz = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return rz @ TOP_DOWN


class FrankaKinematics:
    """Forward and inverse kinematics of the TCP site.

    Inverse kinematics is damped least squares on the ``log6`` pose error, with a null-space
    pull toward the home configuration and joint limits enforced after every update.

    Examples:
        >>> kin = FrankaKinematics()
        >>> pos, rot = kin.tcp_pose(kin.home)
        >>> q, err = kin.inverse(pos + [0.05, 0.0, -0.1], rot, kin.home)
        >>> bool(err < 1e-4)
        True
    """

    def __init__(self, *, damping: float = 1e-4, iterations: int = 60, nullspace_gain: float = 0.05) -> None:
        self.model = pin.buildModelFromMJCF(str(FRANKA_XML))
        self.data = self.model.createData()
        self.tcp_frame = self.model.getFrameId("tcp")
        self.lower = self.model.lowerPositionLimit[:7].copy()
        self.upper = self.model.upperPositionLimit[:7].copy()
        self.home = HOME_QPOS.copy()
        self.damping = damping
        self.iterations = iterations
        self.nullspace_gain = nullspace_gain

    def _full(self, arm_q: np.ndarray) -> np.ndarray:
        return np.concatenate([arm_q, np.zeros(self.model.nq - 7)])

    def tcp_pose(self, arm_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """TCP position [3] and rotation [3, 3] in the robot base (= world) frame."""
        pin.framesForwardKinematics(self.model, self.data, self._full(np.asarray(arm_q, float)))
        frame = self.data.oMf[self.tcp_frame]
        return frame.translation.copy(), frame.rotation.copy()

    def inverse(
        self, position: np.ndarray, rotation: np.ndarray, arm_q_init: np.ndarray, *, tolerance: float = 1e-5
    ) -> tuple[np.ndarray, float]:
        """Joint configuration reaching a TCP pose, and the remaining ``log6`` error norm."""
        goal = pin.SE3(np.asarray(rotation, float), np.asarray(position, float))
        q = np.clip(np.asarray(arm_q_init, float).copy(), self.lower, self.upper)
        err_norm = np.inf
        for _ in range(self.iterations):
            full = self._full(q)
            pin.framesForwardKinematics(self.model, self.data, full)
            current = self.data.oMf[self.tcp_frame]
            err = pin.log6(current.actInv(goal)).vector  # in the TCP (local) frame
            err_norm = float(np.linalg.norm(err))
            if err_norm < tolerance:
                break
            jac = pin.computeFrameJacobian(self.model, self.data, full, self.tcp_frame, pin.LOCAL)[:, :7]
            jjt = jac @ jac.T + self.damping * np.eye(6)
            dq = jac.T @ np.linalg.solve(jjt, err)
            null = np.eye(7) - np.linalg.pinv(jac) @ jac
            dq += null @ (self.nullspace_gain * (self.home - q))
            q = np.clip(q + dq, self.lower, self.upper)
        return q, err_norm
