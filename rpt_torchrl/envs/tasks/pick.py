"""Pick: grasp and lift the red cube among K cubes (the others are distractors of other colours)."""

from __future__ import annotations

import numpy as np
from dm_control.composer import initializers
from dm_control.composer.variation import distributions

from rpt_torchrl.envs.props import Prop
from rpt_torchrl.envs.tasks.base import (
    CUBE_HALF_SIZE,
    TABLE_X_RANGE,
    TABLE_Y_RANGE,
    RED,
    FrankaTask,
)

LIFT_HEIGHT = 0.05
"""Success: the target is this far above its start, held by both fingers."""


def random_yaw_quaternion(initial_value=None, current_value=None, random_state=None) -> np.ndarray:
    """A composer variation: rotation about z by a uniform angle in [-pi, pi), as wxyz."""
    yaw = random_state.uniform(-np.pi, np.pi)
    return np.array([np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2)])


def table_placer(props, *, half_height: float = CUBE_HALF_SIZE) -> initializers.PropPlacer:
    """Uniform xy on the table workspace, random yaw, no overlaps.

    Placed 1 mm above the table: at exactly the resting height the table contact counts as a
    collision and every pose would be rejected.
    """
    z = half_height + 1e-3
    return initializers.PropPlacer(
        props=props,
        position=distributions.Uniform(
            low=(TABLE_X_RANGE[0], TABLE_Y_RANGE[0], z), high=(TABLE_X_RANGE[1], TABLE_Y_RANGE[1], z)
        ),
        quaternion=random_yaw_quaternion,
        ignore_collisions=False,
        max_attempts_per_prop=50,
    )


def cubes(n: int) -> list[Prop]:
    return [Prop(f"cube{i}", shape="box", size=(CUBE_HALF_SIZE,) * 3, mass=0.1) for i in range(n)]


class Pick(FrankaTask):
    """Grasp the red cube (one of ``num_cubes``, at a random index) and lift it by 5 cm."""

    def __init__(self, *, num_cubes: int = 3, **kwargs) -> None:
        if num_cubes < 2:
            raise ValueError(f"num_cubes must be >= 2 (one target, distractors); got {num_cubes}.")
        super().__init__(cubes(num_cubes), **kwargs)
        self._placer = table_placer(self.objects)
        self._target = 0

    def _place_objects(self, physics, random_state) -> None:
        self._placer(physics, random_state)
        self._target = int(random_state.randint(len(self.objects)))

    def target_index(self, physics) -> int:
        return self._target

    def role_colours(self, physics) -> dict[int, int]:
        return {self._target: RED}

    def goal_position(self, physics) -> np.ndarray:
        return self._initial_object_pos[self._target] + np.array([0.0, 0.0, 2 * LIFT_HEIGHT])

    def is_success(self, physics) -> bool:
        state = self.scene_state(physics)
        i = self._target
        lifted = state.object_pos[i, 2] >= self._initial_object_pos[i, 2] + LIFT_HEIGHT
        return bool(lifted and state.grasped[i])
