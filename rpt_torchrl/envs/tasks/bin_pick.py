"""Bin Pick: lift one object out of a bin of randomly dropped rigid and soft objects."""

from __future__ import annotations

import numpy as np
from dm_control.composer import initializers
from dm_control.composer.variation import distributions, rotations

from rpt_torchrl.envs.arena import TableArena
from rpt_torchrl.envs.props import Bin, Prop
from rpt_torchrl.envs.tasks.base import FrankaTask

BIN_POSITION = (0.5, 0.0, 0.0)
LIFT_ABOVE_RIM = 0.05


def bin_objects() -> list[Prop]:
    """Six objects of four shapes; the last is soft (compliant contacts)."""
    return [
        Prop("cube", shape="box", size=(0.025, 0.025, 0.025), mass=0.1),
        Prop("brick", shape="box", size=(0.03, 0.02, 0.02), mass=0.08),
        # Round shapes get rolling friction (condim 6), or they never come to rest.
        Prop("can", shape="cylinder", size=(0.02, 0.03), mass=0.08, condim=6),
        Prop("ball", shape="sphere", size=(0.025,), mass=0.06, condim=6),
        Prop("pill", shape="capsule", size=(0.018, 0.025), mass=0.05, condim=6),
        Prop("sponge", shape="box", size=(0.03, 0.025, 0.02), mass=0.03, soft=True),
    ]


class BinPick(FrankaTask):
    """Lift any object 5 cm above the bin's rim, held by both fingers.

    The privileged ``target`` is the object that is highest now (the one a top-down grasp
    reaches first); objects are dropped from random poses and left to settle at reset.
    """

    def __init__(self, **kwargs) -> None:
        self._bin = Bin()
        super().__init__(bin_objects(), **kwargs)
        half = self._bin.inner_half_extents - 0.04
        self._placer = initializers.PropPlacer(
            props=self.objects,
            position=distributions.Uniform(
                low=(BIN_POSITION[0] - half[0], BIN_POSITION[1] - half[1], 0.12),
                high=(BIN_POSITION[0] + half[0], BIN_POSITION[1] + half[1], 0.30),
            ),
            quaternion=rotations.UniformQuaternion(),
            ignore_collisions=False,
            settle_physics=True,
            max_settle_physics_time=2.0,
            max_settle_physics_attempts=2,
            # Objects still creeping at < 5 cm/s after 2 s are at rest for our purpose.
            max_qvel_tol=0.05,
        )

    def _add_fixtures(self, arena: TableArena) -> None:
        arena.attach(self._bin).pos = BIN_POSITION

    @property
    def rim_height(self) -> float:
        return BIN_POSITION[2] + self._bin.height

    def _place_objects(self, physics, random_state) -> None:
        self._placer(physics, random_state)

    def target_index(self, physics) -> int:
        return int(np.argmax(self.scene_state(physics).object_pos[:, 2]))

    def goal_position(self, physics) -> np.ndarray:
        return np.array([BIN_POSITION[0], BIN_POSITION[1], self.rim_height + 2 * LIFT_ABOVE_RIM])

    def is_success(self, physics) -> bool:
        state = self.scene_state(physics)
        lifted = state.object_pos[:, 2] >= self.rim_height + LIFT_ABOVE_RIM
        return bool((lifted & state.grasped).any())
