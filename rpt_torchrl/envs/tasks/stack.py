"""Stack (one cube onto the other) and Destack (the stacked cube back onto the table)."""

from __future__ import annotations

import numpy as np

from rpt_torchrl.envs.tasks.base import (
    BLUE,
    CUBE_HALF_SIZE,
    RED,
    STILL_SPEED,
    TABLE_X_RANGE,
    TABLE_Y_RANGE,
    FrankaTask,
)
from rpt_torchrl.envs.tasks.pick import cubes, table_placer

TOP, BASE = 0, 1
"""Object indices: the cube that moves, the cube it is stacked on."""
HEIGHT_TOLERANCE = 0.005


def is_stacked(pos: np.ndarray, h: float = CUBE_HALF_SIZE) -> bool:
    """Top cube's centre over the base cube within h*sqrt(2)+5 mm, resting 2h above it."""
    offset = pos[TOP] - pos[BASE]
    return bool(
        np.linalg.norm(offset[:2]) <= h * np.sqrt(2) + 0.005
        and abs(offset[2] - 2 * h) <= HEIGHT_TOLERANCE
    )


class Stack(FrankaTask):
    """Put the red cube (0) on top of the blue cube (1) and let go."""

    def __init__(self, **kwargs) -> None:
        super().__init__(cubes(2), **kwargs)
        self._placer = table_placer(self.objects)

    def _place_objects(self, physics, random_state) -> None:
        self._placer(physics, random_state)

    def target_index(self, physics) -> int:
        return TOP

    def role_colours(self, physics) -> dict[int, int]:
        return {TOP: RED, BASE: BLUE}

    def goal_position(self, physics) -> np.ndarray:
        base = self.scene_state(physics).object_pos[BASE]
        return base + np.array([0.0, 0.0, 2 * CUBE_HALF_SIZE])

    def is_success(self, physics) -> bool:
        state = self.scene_state(physics)
        return bool(
            is_stacked(state.object_pos)
            and state.object_speed[TOP] < STILL_SPEED
            and not state.touched[TOP]
        )


class Destack(FrankaTask):
    """The red cube (0) starts on the blue cube (1); put it on the table next to it and let go.

    The goal spot (privileged ``goal_pos``) is drawn at reset, on the table and at least
    10 cm from the base cube; success only asks for both cubes on the table, apart and still.
    """

    def __init__(self, **kwargs) -> None:
        super().__init__(cubes(2), **kwargs)
        self._placer = table_placer([self.objects[BASE]])
        self._goal = np.zeros(3)

    def _place_objects(self, physics, random_state) -> None:
        self._placer(physics, random_state)
        base_joint = physics.bind(self._free_joints[BASE])
        base_pos = np.array(base_joint.qpos[:3])
        yaw = random_state.uniform(-np.pi, np.pi)
        top = physics.bind(self._free_joints[TOP])
        offset = random_state.uniform(-0.005, 0.005, size=2)
        top.qpos[:3] = (base_pos[0] + offset[0], base_pos[1] + offset[1], 3 * CUBE_HALF_SIZE + 1e-3)
        top.qpos[3:] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        top.qvel[:] = 0.0
        for _ in range(100):
            goal_xy = random_state.uniform(
                (TABLE_X_RANGE[0], TABLE_Y_RANGE[0]), (TABLE_X_RANGE[1], TABLE_Y_RANGE[1])
            )
            if np.linalg.norm(goal_xy - base_pos[:2]) >= 0.1:
                break
        self._goal = np.array([goal_xy[0], goal_xy[1], CUBE_HALF_SIZE])

    def target_index(self, physics) -> int:
        return TOP

    def role_colours(self, physics) -> dict[int, int]:
        return {TOP: RED, BASE: BLUE}

    def goal_position(self, physics) -> np.ndarray:
        return self._goal.copy()

    def is_success(self, physics) -> bool:
        state = self.scene_state(physics)
        on_table = np.abs(state.object_pos[:, 2] - CUBE_HALF_SIZE) <= HEIGHT_TOLERANCE
        return bool(
            on_table.all()
            and not state.object_contacts[TOP, BASE]
            and (state.object_speed < STILL_SPEED).all()
            and not state.touched.any()
        )
