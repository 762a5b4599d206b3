"""What every Franka task shares: the scene, 10 Hz joint-position control, observables,
the privileged object poses, the success flag and a staged dense reward."""

from __future__ import annotations

import abc
import dataclasses

import numpy as np
from dm_control import composer
from dm_control.composer.observation import observable
from dm_env import specs

from rpt_torchrl.envs.arena import TableArena
from rpt_torchrl.envs.camera import CachedMJCFCamera
from rpt_torchrl.envs.frames import FrameSchedule
from rpt_torchrl.envs.props import Prop
from rpt_torchrl.envs.robot import (
    GRIPPER_OPEN,
    GRIPPER_SPEED,
    HOME_QPOS,
    JOINT_VELOCITY_LIMITS,
    FrankaArm,
)
from rpt_torchrl.keys import CAMERAS

CONTROL_TIMESTEP = 0.1
PHYSICS_TIMESTEP = 0.002
TABLE_X_RANGE = (0.4, 0.65)
TABLE_Y_RANGE = (-0.2, 0.2)
CUBE_HALF_SIZE = 0.025
STILL_SPEED = 0.01
"""An object moving slower than this (m/s) counts as still."""

MIN_COLOUR_DISTANCE = 0.5
"""RGB distance a distractor keeps from every role colour (orange is 0.36 from red)."""
RED, BLUE = 0, 2
"""Rows of :data:`CUBE_COLOURS` given to objects with a role (the target is always red)."""
CUBE_COLOURS = np.array(
    [
        [0.85, 0.15, 0.15], [0.15, 0.65, 0.2], [0.15, 0.3, 0.85], [0.9, 0.75, 0.1],
        [0.7, 0.2, 0.75], [0.1, 0.75, 0.75], [0.95, 0.5, 0.1], [0.95, 0.95, 0.95],
    ]
)


@dataclasses.dataclass
class SceneState:
    """What the success predicate and the reward read, computed once per control step."""

    object_pos: np.ndarray  # [N, 3]
    object_quat: np.ndarray  # [N, 4] wxyz
    object_speed: np.ndarray  # [N] linear speed, m/s
    left_touch: np.ndarray  # [N] bool: left finger pad touches object n
    right_touch: np.ndarray  # [N] bool
    object_contacts: np.ndarray  # [N, N] bool: objects touch each other
    tcp_pos: np.ndarray  # [3]

    @property
    def grasped(self) -> np.ndarray:
        """[N] bool: touched by both finger pads."""
        return self.left_touch & self.right_touch

    @property
    def touched(self) -> np.ndarray:
        """[N] bool: touched by either finger pad."""
        return self.left_touch | self.right_touch


class FrankaTask(composer.Task, abc.ABC):
    """Base class of the four RPT tasks.

    Actions are 8 absolute targets (7 joint positions in rad, gripper opening in m) at 10 Hz.
    Each control step the target moves toward the action at most as fast as the Franka's
    joint-velocity limits allow, and is ramped linearly across the 50 physics substeps, like
    the real robot's controller interpolates.

    Args:
        objects: the free props, in the order of the privileged observations.
        cameras: which cameras to render (subset of ``hand``, ``left``, ``right``).
        image_size: square image side in pixels.
        arm_start_noise: half-width (rad) of the uniform noise added to the home pose.
        end_after_success: end the episode (``terminated``) once success has held for this
            many consecutive control steps; ``None`` runs every episode to its time limit.
        cache_cameras: render each camera through one reused ``engine.Camera``
            (:class:`~rpt_torchrl.envs.camera.CachedMJCFCamera`, ~40% faster per frame, same
            pixels); ``False`` builds one per frame as ``MJCFCamera`` does (for benchmarks).
        frame_schedule: render only the steps an open-loop executor reads
            (:class:`~rpt_torchrl.envs.frames.FrameSchedule`); the others' frames are zeros and the
            observable ``rendered`` says which. Needs ``cache_cameras``. ``None`` renders every step.
    """

    def __init__(
        self,
        objects: list[Prop],
        *,
        cameras: tuple[str, ...] = CAMERAS,
        image_size: int = 128,
        arm_start_noise: float = 0.1,
        end_after_success: int | None = None,
        cache_cameras: bool = True,
        frame_schedule: FrameSchedule | None = None,
    ) -> None:
        if end_after_success is not None and end_after_success < 1:
            raise ValueError(f"end_after_success must be >= 1 or None; got {end_after_success}.")
        if frame_schedule is not None and not cache_cameras:
            raise ValueError("frame_schedule needs cache_cameras=True (the cached cameras are the ones that can "
                             "skip a frame): drop one of the two.")
        self._frame_schedule = frame_schedule
        self._observation_step = 0  # observations since the reset's: what frame_schedule counts
        self._end_after_success = end_after_success
        self._success_streak = 0
        self._arena = TableArena(render_size=image_size)
        self._robot = FrankaArm()
        self._arena.attach(self._robot)
        self._objects = list(objects)
        self._free_joints = [self._arena.add_free_entity(obj).freejoint for obj in self._objects]
        self._add_fixtures(self._arena)
        self.set_timesteps(CONTROL_TIMESTEP, PHYSICS_TIMESTEP)
        self._arm_start_noise = float(arm_start_noise)
        self._cameras = tuple(cameras)
        self._image_size = int(image_size)
        self._cache_cameras = bool(cache_cameras)
        self._applied_target = np.concatenate([HOME_QPOS, [GRIPPER_OPEN]])
        self._step_start_target = self._applied_target.copy()
        self._substep = 0
        self._ctrl_ramp = np.empty((0, 8))  # [n, 8] ctrl per substep, made by before_step
        self._ctrl: np.ndarray | None = None  # physics.data.ctrl of the step in progress
        self._ctrl_index: slice | np.ndarray = slice(0, 8)
        self._state_cache: tuple[float, SceneState] | None = None
        self._compiled_contacts: tuple[np.ndarray, np.ndarray] | None = None
        self._initial_object_pos = np.zeros((len(self._objects), 3))
        self._task_observables = self._build_observables()

    # ------------------------------------------------------------------ structure
    def _add_fixtures(self, arena: TableArena) -> None:
        """Hook for static scene parts (the bin)."""

    @property
    def root_entity(self):
        return self._arena

    @property
    def robot(self) -> FrankaArm:
        return self._robot

    @property
    def objects(self) -> list[Prop]:
        return self._objects

    @property
    def free_joints(self) -> list:
        """The objects' free joints (MJCF elements), in object order."""
        return self._free_joints

    @property
    def task_observables(self):
        return self._task_observables

    def _camera_element(self, camera: str):
        if camera == "hand":
            return self._robot.hand_camera
        return self._arena.cameras[camera]

    def _build_observables(self) -> dict:
        obs = {
            "state": observable.Generic(self._robot.state),
            "object_pos": observable.Generic(lambda p: self.scene_state(p).object_pos.astype(np.float32)),
            "object_quat": observable.Generic(lambda p: self.scene_state(p).object_quat.astype(np.float32)),
            "object_size": observable.Generic(lambda p: self.object_half_extents()),
            "tcp_pos": observable.Generic(lambda p: self.scene_state(p).tcp_pos.astype(np.float32)),
            "target": observable.Generic(lambda p: np.array([self.target_index(p)], dtype=np.int64)),
            "goal_pos": observable.Generic(lambda p: self.goal_position(p).astype(np.float32)),
            "success": observable.Generic(lambda p: np.array([self.is_success(p)], dtype=bool)),
        }
        camera_observable = CachedMJCFCamera if self._cache_cameras else observable.MJCFCamera
        gate = {} if self._frame_schedule is None else {"renders": self.renders_frame}
        for cam in self._cameras:
            obs[f"image_{cam}"] = camera_observable(
                self._camera_element(cam), height=self._image_size, width=self._image_size, **gate
            )
        if self._frame_schedule is not None and self._cameras:
            obs["rendered"] = observable.Generic(lambda p: np.array([self.renders_frame()], dtype=bool))
        for item in obs.values():
            item.enabled = True
        return obs

    def renders_frame(self) -> bool:
        """Whether the current observation's frames are rendered (always, without a frame schedule)."""
        return self._frame_schedule is None or self._frame_schedule.renders(self._observation_step)

    def object_half_extents(self) -> np.ndarray:
        """[N, 3] bounding half-extents of each object in its own frame."""
        return np.stack([o.half_extents for o in self._objects]).astype(np.float32)

    # ------------------------------------------------------------------ control
    def action_spec(self, physics):
        names = [a.name for a in self._robot.actuators]
        return specs.BoundedArray(
            shape=(8,), dtype=np.float64, minimum=self._robot.action_low,
            maximum=self._robot.action_high, name="\t".join(names),
        )

    def before_step(self, physics, action, random_state):
        self._observation_step += 1  # the observation this step ends with
        action = np.asarray(action, dtype=np.float64)
        if action.shape != (8,) or not np.all(np.isfinite(action)):
            raise ValueError(
                f"action must be 8 finite numbers (7 joint targets, gripper opening); got {action!r}."
            )
        action = np.clip(action, self._robot.action_low, self._robot.action_high)
        max_delta = np.concatenate(
            [JOINT_VELOCITY_LIMITS, [2 * GRIPPER_SPEED]]
        ) * CONTROL_TIMESTEP
        self._step_start_target = self._applied_target.copy()
        self._applied_target = self._step_start_target + np.clip(
            action - self._step_start_target, -max_delta, max_delta
        )
        self._substep = 0
        # The whole ramp of this control step at once: row k-1 is the ctrl of substep k, with
        # the same float64 operations per element as ``start + alpha * (target - start)`` with
        # alpha = min(k / n, 1), so the values are bit-identical; n is read from the MJCF once
        # per control step rather than at each substep.
        n = self.physics_steps_per_control_step
        alpha = np.minimum(np.arange(1, n + 1) / n, 1.0)
        start = self._step_start_target
        self._ctrl_ramp = start + alpha[:, None] * (self._applied_target - start)
        # Where ``physics.bind(actuators).ctrl = row`` writes, looked up once per control step.
        ids = np.asarray(physics.bind(self._robot.actuators).element_id)
        contiguous = np.array_equal(ids, np.arange(ids[0], ids[0] + len(ids)))
        self._ctrl_index = slice(int(ids[0]), int(ids[0]) + len(ids)) if contiguous else ids
        self._ctrl = physics.data.ctrl

    def before_substep(self, physics, action, random_state):
        self._substep = k = self._substep + 1
        ramp = self._ctrl_ramp
        if k <= len(ramp):
            ctrl = ramp[k - 1]
        else:  # a substep the ramp does not cover (no before_step, or more than n substeps)
            alpha = min(k / self.physics_steps_per_control_step, 1.0)
            ctrl = self._step_start_target + alpha * (self._applied_target - self._step_start_target)
            physics.bind(self._robot.actuators).ctrl = ctrl
            return
        # What the binding's setter does for ctrl: write the row, mark the physics dirty (the
        # next read of a derived quantity, e.g. a site's xpos, then runs mj_forward as before).
        self._ctrl[self._ctrl_index] = ctrl
        physics.mark_as_dirty()

    # ------------------------------------------------------------------ episodes
    def after_compile(self, physics, random_state):
        # The contact flags as compiled. The prop placer zeroes the flags of the props it has
        # not placed yet and leaves them so when it gives up (EpisodeInitializationError, then
        # composer retries the reset): with the physics reused across episodes (make_env's
        # default) the retry would cache and keep the zeros, so each episode restores these.
        self._compiled_contacts = (
            np.array(physics.model.geom_contype), np.array(physics.model.geom_conaffinity)
        )

    def initialize_episode(self, physics, random_state):
        if self._compiled_contacts is not None:
            physics.model.geom_contype[:], physics.model.geom_conaffinity[:] = self._compiled_contacts
        noise = random_state.uniform(-self._arm_start_noise, self._arm_start_noise, size=7)
        low, high = self._robot.action_low[:7], self._robot.action_high[:7]
        arm_q = np.clip(HOME_QPOS + noise, low, high)
        self._robot.set_configuration(physics, arm_q, GRIPPER_OPEN)
        self._applied_target = np.concatenate([arm_q, [GRIPPER_OPEN]])
        self._step_start_target = self._applied_target.copy()
        # The last episode's ramp (and maybe physics) is not this one's: before_step makes both.
        self._ctrl_ramp, self._ctrl = np.empty((0, 8)), None
        self._place_objects(physics, random_state)
        for obj, rgb in zip(self._objects, self._colours(physics, random_state)):
            physics.bind(obj.geom).rgba = (*rgb, 1.0)
        self._state_cache = None
        self._success_streak = 0
        self._observation_step = 0
        self._initial_object_pos = self.scene_state(physics).object_pos.copy()

    @abc.abstractmethod
    def _place_objects(self, physics, random_state) -> None:
        """Puts the objects at a random initial layout."""

    def role_colours(self, physics) -> dict[int, int]:
        """Object index → :data:`CUBE_COLOURS` row for the objects whose role the policy must see.

        The policy sees only images and proprioception, so an object with a role (the cube to
        pick, the cube to put on top) always has the same colour; the others draw theirs at
        random from the remaining colours. Default: no roles, every colour random.
        """
        return {}

    def _colours(self, physics, random_state) -> np.ndarray:
        """[N, 3] rgb per object: role colours fixed, the rest a random draw of the others."""
        roles = self.role_colours(physics)
        # Distractors never take a colour a 64 px camera could confuse with a role's (orange vs red).
        free = [c for c in random_state.permutation(len(CUBE_COLOURS))
                if all(np.linalg.norm(CUBE_COLOURS[c] - CUBE_COLOURS[r]) > MIN_COLOUR_DISTANCE for r in roles.values())]
        rows = [roles[i] if i in roles else free.pop() for i in range(len(self._objects))]
        return CUBE_COLOURS[rows]

    # ------------------------------------------------------------------ scene reading
    def scene_state(self, physics, *, refresh: bool = False) -> SceneState:
        """Object poses and contacts, cached per simulation time.

        Pass ``refresh=True`` after editing the physics state by hand (then ``physics.forward()``).
        """
        t = float(physics.data.time)
        if not refresh and self._state_cache is not None and self._state_cache[0] == t:
            return self._state_cache[1]
        geoms = [o.geom for o in self._objects]
        free = physics.bind(self._free_joints)
        qpos = np.array(free.qpos, dtype=np.float64).reshape(-1, 7)
        qvel = np.array(free.qvel, dtype=np.float64).reshape(-1, 6)
        pos, quat = qpos[:, :3], qpos[:, 3:] / np.linalg.norm(qpos[:, 3:], axis=1, keepdims=True)
        speed = np.linalg.norm(qvel[:, :3], axis=1)
        geom_ids = np.array(physics.bind(geoms).element_id)
        pad_ids = np.array(physics.bind(self._robot.finger_pads).element_id)
        n = len(geoms)
        left = np.zeros(n, bool)
        right = np.zeros(n, bool)
        touching = np.zeros((n, n), bool)
        index = {int(g): i for i, g in enumerate(geom_ids)}
        contact = physics.data.contact
        for g1, g2 in zip(contact.geom1[: physics.data.ncon], contact.geom2[: physics.data.ncon]):
            g1, g2 = int(g1), int(g2)
            for a, b in ((g1, g2), (g2, g1)):
                if a in index:
                    if b == pad_ids[0]:
                        left[index[a]] = True
                    elif b == pad_ids[1]:
                        right[index[a]] = True
                    elif b in index:
                        touching[index[a], index[b]] = True
        state = SceneState(
            object_pos=pos,
            object_quat=quat,
            object_speed=speed,
            left_touch=left,
            right_touch=right,
            object_contacts=touching,
            tcp_pos=np.array(physics.bind(self._robot.tcp_site).xpos, dtype=np.float64),
        )
        self._state_cache = (t, state)
        return state

    @abc.abstractmethod
    def target_index(self, physics) -> int:
        """Index of the object the task is about (the one to pick up)."""

    @abc.abstractmethod
    def goal_position(self, physics) -> np.ndarray:
        """[3] where the target object's centre should end up."""

    @abc.abstractmethod
    def is_success(self, physics) -> bool:
        """The task's success predicate (FRANKA_ENV.md's criteria)."""

    # ------------------------------------------------------------------ episode end
    def after_step(self, physics, random_state):
        self._success_streak = self._success_streak + 1 if self.is_success(physics) else 0

    def should_terminate_episode(self, physics) -> bool:
        return self._end_after_success is not None and self._success_streak >= self._end_after_success

    def get_discount(self, physics) -> float:
        # Discount 0 makes the wrapper report ``terminated`` rather than ``truncated``.
        return 0.0 if self.should_terminate_episode(physics) else 1.0

    # ------------------------------------------------------------------ reward
    def get_reward(self, physics) -> float:
        """Staged dense reward in [0, 1]; exactly 1 on success.

        ``0.2 reach + 0.2 grasp + 0.2 lift + 0.4 goal`` where reach is ``1 - tanh(10 d)`` of
        the TCP-to-target distance, grasp is the both-finger contact flag, lift the lifted
        fraction of 5 cm and goal ``1 - tanh(10 d)`` of the target-to-goal distance.
        """
        if self.is_success(physics):
            return 1.0
        state = self.scene_state(physics)
        i = self.target_index(physics)
        reach = 1.0 - np.tanh(10.0 * np.linalg.norm(state.tcp_pos - state.object_pos[i]))
        grasp = float(state.grasped[i])
        lift = grasp * np.clip((state.object_pos[i, 2] - self._initial_object_pos[i, 2]) / 0.05, 0.0, 1.0)
        goal = 1.0 - np.tanh(10.0 * np.linalg.norm(state.object_pos[i] - self.goal_position(physics)))
        # Capped below 1 so that only success earns the full reward.
        return float(min(0.2 * reach + 0.2 * grasp + 0.2 * lift + 0.4 * goal, 0.99))

