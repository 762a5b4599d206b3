"""Waypoint plans for top-down pick-and-place, turned into joint targets by IK.

Pure numpy, one planner per environment; :class:`~rpt_torchrl.expert.ScriptedExpert` is the
TorchRL policy around it.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from rpt_torchrl.envs.robot import GRIPPER_OPEN
from rpt_torchrl.expert.kinematics import FrankaKinematics, top_down_rotation

FINGERTIP_BELOW_TCP = 0.01
"""The finger pads end 1 cm below the TCP site."""
TABLE_CLEARANCE = 0.006
HOVER_HEIGHT = 0.10
CRUISE_SPEED = 0.25
"""TCP speed (m/s) used to size the long moves."""
BIN_FLOOR = 0.01
LIFT_HEIGHT = {"pick": 0.10, "stack": 0.12}
"""How far the grasped object is raised; other tasks lift 0.15 m (over the bin, over the base)."""


@dataclasses.dataclass
class ExpertNoise:
    """Diversity of the demonstrations.

    Attributes:
        position: std (m) of the noise added to grasp and place positions.
        yaw: std (rad) of the noise added to grasp yaw.
        timing: phase durations are scaled by a factor uniform in ``[1 - timing, 1 + timing]``.
    """

    position: float = 0.0
    yaw: float = 0.0
    timing: float = 0.0

    def __post_init__(self) -> None:
        for name in ("position", "yaw", "timing"):
            if getattr(self, name) < 0:
                raise ValueError(f"ExpertNoise.{name} must be >= 0; got {getattr(self, name)}.")
        if self.timing >= 1:
            raise ValueError(f"ExpertNoise.timing must be < 1 (a fraction); got {self.timing}.")

    def scaled(self, factor: float) -> ExpertNoise:
        """The same noise with the pose terms (position, yaw) multiplied by ``factor``.

        Timing is left alone: it changes how fast, not whether, the expert succeeds.

        Examples:
            >>> ExpertNoise(position=0.005, yaw=0.1, timing=0.2).scaled(4.0).position
            0.02
        """
        if factor < 0:
            raise ValueError(f"noise scale must be >= 0; got {factor}.")
        return dataclasses.replace(self, position=self.position * factor, yaw=self.yaw * factor)


DEFAULT_NOISE = ExpertNoise(position=0.005, yaw=np.deg2rad(5.0), timing=0.2)
"""5 mm / 5 deg pose noise and ±20% timing: diverse demonstrations that still succeed."""


def min_jerk(tau: float) -> float:
    tau = min(max(tau, 0.0), 1.0)
    return tau**3 * (10 - 15 * tau + 6 * tau**2)


def grasp_yaw(quat_wxyz: np.ndarray, half_extents: np.ndarray) -> tuple[float, float]:
    """Top-down grasp yaw closing the fingers across the object's narrower horizontal side.

    Returns:
        ``(yaw, half_width)``: TCP yaw in ``[-pi/2, pi/2)`` (the gripper is symmetric under a
        half turn; a square side prefers the yaw nearest 0), and the object's half-width
        along the closing direction.
    """
    w, x, y, z = quat_wxyz
    rot = np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )
    up = int(np.argmax(np.abs(rot[2])))
    candidates = []
    for k in range(3):
        if k == up:
            continue
        axis = rot[:2, k]
        if np.linalg.norm(axis) < 1e-6:
            continue
        # Fingers close along the TCP's y axis, (sin yaw, -cos yaw) in the world.
        yaw = np.arctan2(axis[1], axis[0]) + np.pi / 2
        yaw = (yaw + np.pi / 2) % np.pi - np.pi / 2
        candidates.append((half_extents[k], abs(yaw), yaw))
    if not candidates:
        return 0.0, float(half_extents[0])
    narrow = min(c[0] for c in candidates)
    half_width, _, yaw = min(c for c in candidates if c[0] <= narrow + 1e-3)
    return float(yaw), float(half_width)


@dataclasses.dataclass
class Waypoint:
    position: np.ndarray
    yaw: float
    width: float
    steps: int


class PickPlacePlanner:
    """Plans and tracks one episode: hover, descend, close, lift, then the task's ending.

    Endings: ``pick`` and ``bin_pick`` hold the object up; ``stack`` and ``destack`` move over
    the privileged ``goal_pos``, descend, open and retreat. Each phase's goal is computed
    from the privileged observation when the phase starts, so a cube nudged on the way is
    still placed where it should be.

    Args:
        task: the task name.
        noise: demonstration diversity.
        random_state: source of the noise draws.
        kinematics: shared kinematics (IK is seeded from the last solution).
    """

    def __init__(
        self,
        task: str,
        *,
        noise: ExpertNoise = ExpertNoise(),
        random_state: np.random.RandomState | None = None,
        kinematics: FrankaKinematics | None = None,
    ) -> None:
        if task not in ("pick", "bin_pick", "stack", "destack"):
            raise ValueError(f"task={task!r} has no expert; allowed: bin_pick, destack, pick, stack.")
        self.task = task
        self.noise = noise
        self.random = random_state if random_state is not None else np.random.RandomState()
        self.kin = kinematics if kinematics is not None else FrankaKinematics()
        self._phases: list[str] = []
        self._started = False

    # -- episode bookkeeping -------------------------------------------------
    def reset(self, privileged: dict, state: np.ndarray) -> None:
        """Starts a new episode from the arm's joint state and the first privileged poses."""
        phases = ["hover", "descend", "close", "lift"]
        if self.task in ("stack", "destack"):
            phases += ["carry", "lower", "release", "retreat"]
        self._phases = phases + ["hold"]
        self._phase = -1
        self._q = np.asarray(state[:7], float).copy()
        pos, rot = self.kin.tcp_pose(self._q)
        yaw = float(np.arctan2(rot[1, 0], rot[0, 0]))
        self._current = Waypoint(pos, yaw, float(state[7]), 1)
        self._started = True
        self._next_phase(privileged)

    @property
    def phase(self) -> str:
        return self._phases[self._phase]

    def _duration(self, steps: float) -> int:
        scale = self.random.uniform(1 - self.noise.timing, 1 + self.noise.timing) if self.noise.timing else 1.0
        return max(2, int(round(steps * scale)))

    def _travel(self, start: np.ndarray, end: np.ndarray, minimum: int) -> int:
        return self._duration(max(minimum, 10 * np.linalg.norm(end - start) / CRUISE_SPEED))

    def _next_phase(self, privileged: dict) -> None:
        self._phase = min(self._phase + 1, len(self._phases) - 1)
        self._start = self._current
        self._t = 0
        self._goal = self._plan(self.phase, privileged)

    # -- the plan --------------------------------------------------------------
    def _grasp_pose(self, privileged: dict) -> Waypoint:
        i = int(privileged["target"][0])
        pos = np.asarray(privileged["object_pos"][i], float)
        yaw, _ = grasp_yaw(np.asarray(privileged["object_quat"][i], float), np.asarray(privileged["object_size"][i], float))
        floor = BIN_FLOOR if self.task == "bin_pick" else 0.0
        grasp = pos.copy()
        grasp[:2] += self.random.normal(0.0, self.noise.position, 2) if self.noise.position else 0.0
        grasp[2] = max(pos[2], floor + FINGERTIP_BELOW_TCP + TABLE_CLEARANCE)
        yaw += self.random.normal(0.0, self.noise.yaw) if self.noise.yaw else 0.0
        return Waypoint(grasp, yaw, 0.0, 1)

    def _plan(self, phase: str, privileged: dict) -> Waypoint:
        cur = self._current
        if phase == "hover":
            self._grasp = self._grasp_pose(privileged)
            above = self._grasp.position + np.array([0.0, 0.0, HOVER_HEIGHT])
            return Waypoint(above, self._grasp.yaw, GRIPPER_OPEN, self._travel(cur.position, above, 10))
        if phase == "descend":
            return Waypoint(self._grasp.position, self._grasp.yaw, GRIPPER_OPEN, self._duration(8))
        if phase == "close":
            return Waypoint(cur.position, cur.yaw, 0.0, self._duration(5))
        if phase == "lift":
            rise = LIFT_HEIGHT.get(self.task, 0.15)
            return Waypoint(cur.position + np.array([0.0, 0.0, rise]), cur.yaw, 0.0, self._duration(8))
        if phase == "carry":
            goal = np.asarray(privileged["goal_pos"], float).copy()
            goal[:2] += self.random.normal(0.0, self.noise.position, 2) if self.noise.position else 0.0
            self._place = goal
            above = goal + np.array([0.0, 0.0, 0.08])
            return Waypoint(above, cur.yaw, 0.0, self._travel(cur.position, above, 8))
        if phase == "lower":
            # Release 5 mm above resting height: the cube drops gently into place.
            target = self._place + np.array([0.0, 0.0, 0.005])
            return Waypoint(target, cur.yaw, 0.0, self._duration(8))
        if phase == "release":
            return Waypoint(cur.position, cur.yaw, GRIPPER_OPEN, self._duration(4))
        if phase == "retreat":
            return Waypoint(cur.position + np.array([0.0, 0.0, 0.10]), cur.yaw, GRIPPER_OPEN, self._duration(6))
        return Waypoint(cur.position, cur.yaw, cur.width, 1)  # hold

    def act(self, privileged: dict, state: np.ndarray) -> np.ndarray:
        """The next action ``[q (7), gripper opening]`` for the current observation."""
        if not self._started:
            self.reset(privileged, state)
        if self._t >= self._goal.steps and self.phase != "hold":
            self._current = self._goal
            self._next_phase(privileged)
        self._t += 1
        s = min_jerk(self._t / self._goal.steps)
        start, goal = self._start, self._goal
        position = start.position + s * (goal.position - start.position)
        yaw = start.yaw + s * (goal.yaw - start.yaw)
        width = start.width + s * (goal.width - start.width)
        self._q, _ = self.kin.inverse(position, top_down_rotation(yaw), self._q)
        return np.concatenate([self._q, [width]])
