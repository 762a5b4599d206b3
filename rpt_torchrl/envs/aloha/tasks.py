"""gym-aloha's dm_control tasks with seeded layouts, our observations and cached cameras.

The joint-space tasks (:class:`AlohaTransferCube`, :class:`AlohaInsertion`) subclass gym-aloha's
``TransferCubeTask`` / ``InsertionTask`` and keep their control (``before_step``: 14-d joint
targets, grippers unnormalized to finger positions), state (``get_qpos``) and staged reward
(``get_reward``, ACT's 0-4). What changes: the episode's layout is drawn from the task's own
random state instead of a module global, the observation is the dict of arrays
:class:`~rpt_torchrl.envs.aloha.env.SuiteWrapper` maps onto our keys, and the cameras render through
:class:`~rpt_torchrl.envs.camera.CameraCache`. The mocap variants (:class:`AlohaTransferCubeMocap`,
:class:`AlohaInsertionMocap`) are what the scripted expert plans in; they take the layout they
are given.

Importing this module imports gym-aloha (:func:`~rpt_torchrl.envs.aloha.require_gym_aloha`).
"""

from __future__ import annotations

import collections

import numpy as np

from rpt_torchrl.envs.aloha import ALOHA_TASKS, DT, require_gym_aloha

require_gym_aloha()

from dm_control import mujoco  # noqa: E402
from dm_control.rl import control  # noqa: E402
from dm_control.suite import base  # noqa: E402
from dm_env import specs  # noqa: E402
from gym_aloha.constants import ASSETS_DIR, START_ARM_POSE  # noqa: E402
from gym_aloha.tasks.sim import InsertionTask, TransferCubeTask  # noqa: E402
from gym_aloha.tasks.sim_end_effector import InsertionEndEffectorTask, TransferCubeEndEffectorTask  # noqa: E402

from rpt_torchrl.envs.camera import CameraCache  # noqa: E402
from rpt_torchrl.envs.frames import FrameSchedule  # noqa: E402

OBJECT_JOINTS = {"aloha_transfer_cube": ("red_box_joint",), "aloha_insertion": ("red_peg_joint", "blue_socket_joint")}
"""The free joints of each task's objects, in the order of the privileged observations."""

LAYOUT_RANGES = {
    # [low, high] of (x, y, z) per object, ACT's utils.sample_box_pose / sample_insertion_pose.
    "aloha_transfer_cube": (((0.0, 0.4, 0.05), (0.2, 0.6, 0.05)),),
    "aloha_insertion": (((0.1, 0.4, 0.05), (0.2, 0.6, 0.05)), ((-0.2, 0.4, 0.05), (-0.1, 0.6, 0.05))),
}

RENDER_QUALITIES = ("fast", "gym_aloha")
"""How the cameras render: see :class:`AlohaTransferCube`'s ``render_quality``."""

WELD_TORQUESCALE = 5.0
"""``torquescale`` of the mocap welds (MJCF default 1). MuJoCo 3.0 changed how a weld's rotational
rows are weighted (``mj_diagApprox``; MuJoCo issue #1483, ACT issue #45): with the default, the
grippers lag far behind ACT's mocap targets and its scripted policy never transfers the cube (0 of 4
seeds). Metaworld's MuJoCo 3 port raised it the same way; 3, 5 and 8 each let the script succeed on 10 of 10
seeds of both tasks (mocap pass and replay), 12 on transfer too (``benchmarks/aloha_expert.py`` measures 5)."""
_TORQUESCALE_INDEX = 10
"""Column of ``torquescale`` in ``mjModel.eq_data`` (anchor 3, relpose 7, torquescale)."""


def sample_layout(task: str, random_state: np.random.RandomState) -> np.ndarray:
    """The objects' initial poses ``[N, 7]`` (position, wxyz quaternion), drawn as ACT draws them.

    Uniform positions in ACT's ranges, upright. The first draw after seeding ``random_state``
    with ``s`` is gym-aloha's layout for ``seed=s`` (``sample_box_pose(s)``,
    ``sample_insertion_pose(s)``).

    Examples:
        >>> sample_layout("aloha_insertion", np.random.RandomState(0)).shape
        (2, 7)
    """
    poses = [np.concatenate([random_state.uniform(np.array(low), np.array(high)), [1.0, 0.0, 0.0, 0.0]])
             for low, high in LAYOUT_RANGES[task]]
    return np.stack(poses)


def object_poses(physics, task: str) -> np.ndarray:
    """``[N, 7]`` current poses of the task's objects (wxyz quaternions normalized)."""
    poses = np.stack([np.array(physics.named.data.qpos[j], dtype=np.float64) for j in OBJECT_JOINTS[task]])
    poses[:, 3:] /= np.linalg.norm(poses[:, 3:], axis=1, keepdims=True)
    return poses


def _place(physics, task: str, layout: np.ndarray) -> None:
    for joint, pose in zip(OBJECT_JOINTS[task], layout):
        physics.named.data.qpos[joint] = pose


class _JointTask:
    """What both joint-space tasks add to gym-aloha's (mixed in before its class)."""

    task_name: str

    def __init__(self, *, cameras: tuple[str, ...] = (), image_size: int = 128,
                 end_after_success: int | None = None, render_quality: str = "fast",
                 frame_schedule: FrameSchedule | None = None, random=None) -> None:
        if render_quality not in RENDER_QUALITIES:
            raise ValueError(f"render_quality must be one of {list(RENDER_QUALITIES)}; got {render_quality!r}.")
        if end_after_success is not None and (not isinstance(end_after_success, int) or end_after_success < 1):
            raise ValueError(f"end_after_success must be a positive int or None; got {end_after_success!r}.")
        super().__init__(random=random)
        self._view_names = tuple(cameras)
        self._image_size = int(image_size)
        self._views = {cam: CameraCache() for cam in self._view_names}
        self.render_quality = render_quality
        self._render_flags = {} if render_quality == "gym_aloha" else {"shadow": False}
        self._end_after_success = end_after_success
        self._frame_schedule = frame_schedule
        self._observation_step = 0  # observations since the reset's: what frame_schedule counts
        self._streak = 0
        self._stage_cache: tuple[float, int] | None = None
        self.layout: np.ndarray | None = None

    def renders_frame(self) -> bool:
        """Whether the current observation's frames are rendered (always, without a frame schedule)."""
        return self._frame_schedule is None or self._frame_schedule.renders(self._observation_step)

    def before_step(self, action, physics) -> None:
        self._observation_step += 1  # the observation this step ends with
        super().before_step(action, physics)

    def initialize_episode(self, physics) -> None:
        # gym-aloha's body, with the layout from our random state instead of its BOX_POSE global.
        self.layout = sample_layout(self.task_name, self.random)
        with physics.reset_context():
            physics.named.data.qpos[:16] = START_ARM_POSE
            np.copyto(physics.data.ctrl, START_ARM_POSE)
            _place(physics, self.task_name, self.layout)
        base.Task.initialize_episode(self, physics)
        self._streak = 0
        self._observation_step = 0
        self._stage_cache = None

    def action_spec(self, physics) -> specs.BoundedArray:
        ranges = np.array(physics.model.actuator_ctrlrange)  # [16, 2]: 6 joints + 2 fingers per arm
        arm = np.r_[0:6, 8:14]
        low, high = np.zeros(14), np.ones(14)  # normalized grippers at 6 and 13
        joints = np.r_[0:6, 7:13]
        low[joints], high[joints] = ranges[arm, 0], ranges[arm, 1]
        return specs.BoundedArray((14,), np.float64, low, high, name="joint targets (6 + gripper) x 2")

    def stage(self, physics) -> int:
        """ACT's reward stage (0-4) at the current time, computed once per physics time."""
        t = float(physics.data.time)
        if self._stage_cache is None or self._stage_cache[0] != t:
            self._stage_cache = (t, int(super().get_reward(physics)))
        return self._stage_cache[1]

    def get_reward(self, physics) -> float:
        return float(self.stage(physics))

    def after_step(self, physics) -> None:
        super().after_step(physics)
        self._streak = self._streak + 1 if self.stage(physics) == self.max_reward else 0

    def get_termination(self, physics):
        # Discount 0 makes the wrapper report ``terminated``; None continues (truncated at the limit).
        if self._end_after_success is not None and self._streak >= self._end_after_success:
            return 0.0
        return None

    def get_observation(self, physics) -> collections.OrderedDict:
        poses = object_poses(physics, self.task_name)
        obs = collections.OrderedDict()
        obs["state"] = self.get_qpos(physics).astype(np.float32)
        obs["object_pos"] = poses[:, :3].astype(np.float32)
        obs["object_quat"] = poses[:, 3:].astype(np.float32)
        obs["success"] = np.array([self.stage(physics) == self.max_reward])
        size = self._image_size
        renders = self.renders_frame()
        for cam, view in self._views.items():
            obs[f"image_{cam}"] = view.render(physics, camera_id=cam, height=size, width=size,
                                               render_flag_overrides=self._render_flags) if renders else \
                np.zeros((size, size, 3), np.uint8)
        if self._frame_schedule is not None and self._views:
            obs["rendered"] = np.array([renders])
        return obs


class AlohaTransferCube(_JointTask, TransferCubeTask):
    """gym-aloha's ``TransferCubeTask``: the right arm picks the red cube and hands it to the left.

    Keyword Args:
        cameras: cameras to render (of :data:`~rpt_torchrl.envs.aloha.ALOHA_CAMERAS`).
        image_size: square image side in pixels.
        end_after_success: end the episode (discount 0) once success has held this many steps;
            ``None`` runs to the time limit.
        render_quality: ``"fast"`` (the default): no shadows and no multisampling, ~12 ms a
            64 px frame on a CPU; ``"gym_aloha"``: the MJCF's 4096 px shadow map and 4x
            multisampling, ~150 ms a frame (12x) for a look closer to ACT's images.
        frame_schedule: render only the steps an open-loop executor reads
            (:class:`~rpt_torchrl.envs.frames.FrameSchedule`); the others' frames are zeros and the
            observation ``rendered`` says which. ``None`` (the default) renders every step.
        random: seed or ``RandomState`` of the layouts (the wrapper reseeds it per episode).
    """

    task_name = "aloha_transfer_cube"


class AlohaInsertion(_JointTask, InsertionTask):
    """gym-aloha's ``InsertionTask``: the arms pick the peg and the socket and insert one in the other.

    Keyword Args: as :class:`AlohaTransferCube`.
    """

    task_name = "aloha_insertion"


class _MocapTask:
    """A mocap task taking its layout from ``self.layout`` (set before each reset)."""

    task_name: str

    def __init__(self) -> None:
        super().__init__(random=None)
        self.layout: np.ndarray | None = None

    def initialize_episode(self, physics) -> None:
        if self.layout is None:
            raise ValueError("set the mocap task's layout ([N, 7] object poses) before resetting it.")
        self.initialize_robots(physics)  # gym-aloha's: arms at START_ARM_POSE, mocaps on the grippers
        _place(physics, self.task_name, self.layout)
        base.Task.initialize_episode(self, physics)

    def get_observation(self, physics) -> collections.OrderedDict:
        # What a scripted policy reads and what ACT records for the replay; nothing is rendered.
        obs = collections.OrderedDict()
        obs["qpos"] = self.get_qpos(physics)
        obs["gripper_ctrl"] = np.array(physics.data.ctrl, dtype=np.float64)
        obs["mocap_pose_left"] = np.concatenate([physics.data.mocap_pos[0], physics.data.mocap_quat[0]])
        obs["mocap_pose_right"] = np.concatenate([physics.data.mocap_pos[1], physics.data.mocap_quat[1]])
        obs["objects"] = object_poses(physics, self.task_name)
        return obs


class AlohaTransferCubeMocap(_MocapTask, TransferCubeEndEffectorTask):
    """gym-aloha's ``TransferCubeEndEffectorTask``: 16-d actions (per arm: mocap xyz, wxyz, gripper)."""

    task_name = "aloha_transfer_cube"


class AlohaInsertionMocap(_MocapTask, InsertionEndEffectorTask):
    """gym-aloha's ``InsertionEndEffectorTask``."""

    task_name = "aloha_insertion"


JOINT_TASKS = {"aloha_transfer_cube": AlohaTransferCube, "aloha_insertion": AlohaInsertion}
MOCAP_TASKS = {"aloha_transfer_cube": AlohaTransferCubeMocap, "aloha_insertion": AlohaInsertionMocap}


def physics_for(task: str, *, mocap: bool = False) -> mujoco.Physics:
    """The task's physics from gym-aloha's MJCF (``bimanual_viperx[_end_effector]_<name>.xml``).

    The mocap model's welds get :data:`WELD_TORQUESCALE`.
    """
    name = ALOHA_TASKS[task]
    physics = mujoco.Physics.from_xml_path(
        str(ASSETS_DIR / f"bimanual_viperx_{'end_effector_' if mocap else ''}{name}.xml"))
    if mocap:
        physics.model.eq_data[:, _TORQUESCALE_INDEX] = WELD_TORQUESCALE
    return physics


def control_env(task: str, suite_task, *, steps: int | None = None, mocap: bool = False) -> control.Environment:
    """A ``dm_control.rl.control.Environment`` of ``suite_task`` at 50 Hz, ending after ``steps`` steps."""
    physics = physics_for(task, mocap=mocap)
    if getattr(suite_task, "render_quality", "gym_aloha") == "fast":
        physics.model.vis.quality.offsamples = 0  # read when the GL context is made, at the first frame
    # Half a step of slack: step_count >= limit ends the episode at exactly ``steps``.
    time_limit = float("inf") if steps is None else (steps - 0.5) * DT
    return control.Environment(physics, suite_task, time_limit=time_limit, control_timestep=DT, n_sub_steps=None,
                               flat_observation=False)
