"""ACT's scripted expert for the ALOHA tasks: mocap waypoints, replayed as joint targets.

ACT records its scripted demonstrations in two passes (``record_sim_episodes.py``): a waypoint
script moves the two mocap bodies welded to the grippers in the end-effector variant of the
task; the joint positions that episode went through (grippers replaced by their normalized
commands) are then replayed, as 14-d joint targets, in the joint-space task, and only the
episodes that succeed on replay are kept. :class:`AlohaExpert` does the first pass at each
episode start, from the layout the joint-space env reports, and plays the second pass back
one action per step, so a TorchRL collector running it in the joint-space env records the
replay; ``rpt-torchrl collect`` keeps the episodes whose replay succeeded.

The waypoints are ACT's (``scripted_policy.py``: ``PickAndTransferPolicy``,
``InsertionPolicy``; insertion pushes 5 mm deeper, :data:`INSERTION_OFFSET`), written here as tables: per arm, times (steps at 50 Hz), mocap positions
relative to an object or to the meeting point, orientations as rotations of the starting
mocap orientation, and gripper openings in [0, 1], linearly interpolated between waypoints.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from rpt_torchrl.envs.aloha import ALOHA_TASKS, EPISODE_STEPS
from rpt_torchrl.keys import ACTION_KEY, PRIVILEGED, read_keys

__all__ = ["AlohaExpert", "mocap_rollout", "waypoint_targets"]

_IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])

INSERTION_OFFSET = 0.045
"""How far (m, along x) each mocap ends from the meeting point in insertion: ACT's 0.05 less 5 mm.

With ACT's 0.05 the peg's centre ends 0.1 m from the socket's, exactly the peg's half-length (0.06)
plus the pin's (0.04): the peg only grazes the pin. On MuJoCo 4 the mocap pass still touches it
(10 of 10 seeds) but the replay, whose joint servos sag by a millimetre or two, does on 1 of 10;
pushing 5 mm deeper succeeds on 10 of 10 on replay."""


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product of wxyz quaternions."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return np.array([w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2, w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
                     w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2, w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2])


def _axis_angle(axis, degrees: float) -> np.ndarray:
    half = np.deg2rad(degrees) / 2
    return np.concatenate([[np.cos(half)], np.sin(half) * np.asarray(axis, dtype=np.float64)])


def _plan(task: str, objects: np.ndarray, left0: np.ndarray, right0: np.ndarray) -> tuple[list, list]:
    """Per arm, ``[(t, xyz, wxyz, gripper), ...]`` from the objects' poses and the mocaps' starting poses."""
    y = (0.0, 1.0, 0.0)
    # The grasping orientation: the right mocap's starting one pitched 60 deg down about y
    # (the left arm's, for insertion, pitched the other way).
    down_right = _quat_mul(right0[3:], _axis_angle(y, -60))
    start_l = (0, left0[:3], left0[3:], 0.0)
    start_r = (0, right0[:3], right0[3:], 0.0)
    if task == "aloha_transfer_cube":
        box = objects[0, :3]
        meet = np.array([0.0, 0.5, 0.25])
        facing = _axis_angle((1.0, 0.0, 0.0), 90)  # the left gripper rolled to face the right one
        left = [start_l,
                (100, meet + [-0.1, 0, -0.02], facing, 1.0),  # approach the meeting point, open
                (260, meet + [0.02, 0, -0.02], facing, 1.0),  # move onto the cube
                (310, meet + [0.02, 0, -0.02], facing, 0.0),  # close
                (360, meet + [-0.1, 0, -0.02], _IDENTITY, 0.0),  # pull the cube away
                (400, meet + [-0.1, 0, -0.02], _IDENTITY, 0.0)]
        right = [start_r,
                 (90, box + [0, 0, 0.08], down_right, 1.0),  # above the cube, open
                 (130, box + [0, 0, -0.015], down_right, 1.0),  # down
                 (170, box + [0, 0, -0.015], down_right, 0.0),  # close
                 (200, meet + [0.05, 0, 0], down_right, 0.0),  # lift toward the meeting point
                 (220, meet, down_right, 0.0),
                 (310, meet, down_right, 1.0),  # let go once the left gripper holds it
                 (360, meet + [0.1, 0, 0], down_right, 1.0),  # back off
                 (400, meet + [0.1, 0, 0], down_right, 1.0)]
        return left, right
    peg, socket = objects[0, :3], objects[1, :3]
    down_left = _quat_mul(right0[3:], _axis_angle(y, 60))  # ACT starts from the right mocap's orientation here too
    meet = np.array([0.0, 0.5, 0.15])
    lift = 0.00715  # the peg held a little higher than the socket
    left = [start_l,
            (120, socket + [0, 0, 0.08], down_left, 1.0),
            (170, socket + [0, 0, -0.03], down_left, 1.0),
            (220, socket + [0, 0, -0.03], down_left, 0.0),
            (285, meet + [-0.1, 0, 0], down_left, 0.0),
            (340, meet + [-INSERTION_OFFSET, 0, 0], down_left, 0.0),  # push in
            (400, meet + [-INSERTION_OFFSET, 0, 0], down_left, 0.0)]
    right = [start_r,
             (120, peg + [0, 0, 0.08], down_right, 1.0),
             (170, peg + [0, 0, -0.03], down_right, 1.0),
             (220, peg + [0, 0, -0.03], down_right, 0.0),
             (285, meet + [0.1, 0, lift], down_right, 0.0),
             (340, meet + [INSERTION_OFFSET, 0, lift], down_right, 0.0),
             (400, meet + [INSERTION_OFFSET, 0, lift], down_right, 0.0)]
    return left, right


def _interpolate(waypoints: list, steps: int) -> np.ndarray:
    """``[steps, 8]`` (xyz, wxyz, gripper) at steps ``0 .. steps-1``, linear between waypoints, held after the last."""
    times = np.array([w[0] for w in waypoints], dtype=np.float64)
    values = np.stack([np.concatenate([w[1], w[2], [w[3]]]) for w in waypoints])  # [K, 8]
    t = np.arange(steps, dtype=np.float64)
    # Quaternions are interpolated component-wise, unnormalized, as ACT does (MuJoCo normalizes mocap_quat).
    return np.stack([np.interp(t, times, values[:, d]) for d in range(values.shape[1])], axis=1)


def waypoint_targets(task: str, objects: np.ndarray, left0: np.ndarray, right0: np.ndarray, *,
                     steps: int) -> np.ndarray:
    """The mocap script's ``[steps, 16]`` actions (per arm, left then right: xyz, wxyz, gripper).

    Args:
        task: ``aloha_transfer_cube`` or ``aloha_insertion``.
        objects: ``[N, 7]`` the objects' initial poses (the cube; the peg then the socket).
        left0, right0: ``[7]`` the mocaps' starting poses.

    Keyword Args:
        steps: how many control steps.

    Examples:
        >>> start = np.array([0.0, 0.5, 0.3, 1.0, 0.0, 0.0, 0.0])
        >>> targets = waypoint_targets("aloha_transfer_cube", np.array([[0.1, 0.5, 0.05, 1, 0, 0, 0]]),
        ...                            start, start, steps=400)
        >>> targets.shape, float(targets[0, 7]), float(targets[90, 8 + 7])  # grippers: closed at start, right open at 90
        ((400, 16), 0.0, 1.0)
    """
    left, right = _plan(task, np.asarray(objects, dtype=np.float64), np.asarray(left0, dtype=np.float64),
                        np.asarray(right0, dtype=np.float64))
    return np.concatenate([_interpolate(left, steps), _interpolate(right, steps)], axis=1)


def mocap_rollout(env, task: str, layout: np.ndarray, *, steps: int) -> tuple[np.ndarray, bool]:
    """Runs the waypoint script in a mocap env; returns ACT's joint trajectory and the mocap episode's success.

    The trajectory is ``[steps, 14]``: row ``t`` is the joint positions before step ``t``, with each
    gripper replaced by its normalized command (what ACT replays as the action of step ``t``).

    Args:
        env: a ``dm_control.rl.control.Environment`` of the task's mocap variant
            (:func:`rpt_torchrl.envs.aloha.tasks.control_env` with ``mocap=True``).
        task: the task name.
        layout: ``[N, 7]`` the objects' initial poses.

    Keyword Args:
        steps: episode length in control steps.
    """
    from gym_aloha.constants import normalize_puppet_gripper_position

    env.task.layout = np.asarray(layout, dtype=np.float64)
    step = env.reset()
    obs = step.observation
    targets = waypoint_targets(task, obs["objects"], obs["mocap_pose_left"], obs["mocap_pose_right"], steps=steps)
    joints = np.empty((steps, 14), dtype=np.float64)
    best = 0.0
    for t in range(steps):
        joints[t] = obs["qpos"]
        ctrl = obs["gripper_ctrl"]  # [left finger, -left finger, right finger, -right finger]
        joints[t, 6] = normalize_puppet_gripper_position(ctrl[0])
        joints[t, 13] = normalize_puppet_gripper_position(ctrl[2])
        step = env.step(targets[t])
        obs = step.observation
        best = max(best, float(step.reward or 0.0))
    return joints, best == env.task.max_reward


class AlohaExpert(TensorDictModuleBase):
    """ACT's scripted expert for ``aloha_transfer_cube`` and ``aloha_insertion`` as a TorchRL policy.

    At each episode start (``is_init``) it reads the objects' poses from the joint-space env's
    privileged observation, runs ACT's waypoint script in its own mocap env (no rendering,
    ~0.3 s) and then plays the resulting joint trajectory back, one 14-d action per step; past
    its end the last action is held. Works on unbatched and batched tensordicts (one trajectory
    per batch element). A run of the joint-space env under this policy is ACT's replay: its
    ``("next", "success")`` says whether the demonstration is kept.

    Args:
        task: ``aloha_transfer_cube`` or ``aloha_insertion``.

    Keyword Args:
        noise: must be ``None`` or an all-zero :class:`~rpt_torchrl.expert.ExpertNoise`: ACT's
            scripted demonstrations have no noise, and neither does this expert.
        seed: accepted for :func:`~rpt_torchrl.expert.make_expert`'s signature; the expert is deterministic.
        steps: length of the planned trajectory; ``None``: ACT's 400.
        action_key, privileged_key, init_key: TensorDict keys (it reads ``init_key`` and
            ``(privileged_key, "object_pos" | "object_quat")``, writes ``action_key``).

    Examples:
        >>> from rpt_torchrl.envs import make_env
        >>> env = make_env("aloha_transfer_cube", from_pixels=False, seed=0)  # doctest: +SKIP
        >>> td = env.rollout(400, AlohaExpert("aloha_transfer_cube"))  # doctest: +SKIP
        >>> bool(td["next", "success"].any())  # doctest: +SKIP
        True
    """

    def __init__(self, task: str, *, noise=None, seed: int | None = None, steps: int | None = None,
                 action_key=ACTION_KEY, privileged_key=PRIVILEGED, init_key="is_init") -> None:
        super().__init__()
        if task not in ALOHA_TASKS:
            raise ValueError(f"task={task!r} is not an ALOHA task; allowed: {list(ALOHA_TASKS)}.")
        if noise is not None and any(v != 0 for v in (noise.position, noise.yaw, noise.timing)):
            raise ValueError(f"the ALOHA expert has no noise model (ACT's scripted demonstrations have none); got "
                             f"{noise}: pass noise=None (rpt-torchrl collect --no-noise).")
        if steps is not None and (not isinstance(steps, int) or steps < 1):
            raise ValueError(f"steps must be a positive int or None; got {steps!r}.")
        self.task = task
        self.steps = EPISODE_STEPS[task] if steps is None else steps
        self.seed = seed
        self.action_key, self.init_key = action_key, init_key
        self.privileged_key = privileged_key
        self._pose_keys = [(privileged_key, "object_pos"), (privileged_key, "object_quat")]
        self.in_keys = [init_key, *self._pose_keys]
        self.out_keys = [action_key]
        self._sim = None  # the mocap env, built on first use (not pickled)
        self._trajectories: list[np.ndarray | None] = []
        self._cursor: list[int] = []
        self.mocap_success: list[bool] = []
        """Per batch element, whether the current episode's mocap pass reached reward 4."""

    def _mocap_env(self):
        if self._sim is None:
            from rpt_torchrl.envs.aloha.tasks import MOCAP_TASKS, control_env

            self._sim = control_env(self.task, MOCAP_TASKS[self.task](), mocap=True)
        return self._sim

    def plan(self, layout: np.ndarray) -> tuple[np.ndarray, bool]:
        """The joint trajectory ``[steps, 14]`` for a layout ``[N, 7]``, and whether its mocap pass succeeded."""
        return mocap_rollout(self._mocap_env(), self.task, layout, steps=self.steps)

    def reset(self) -> None:
        """Forgets all episodes in progress."""
        self._trajectories, self._cursor, self.mocap_success = [], [], []

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self.init_key not in tensordict.keys(True):
            raise KeyError(f"AlohaExpert needs {self.init_key!r} to know where episodes start: append "
                           "torchrl.envs.InitTracker() to the environment (make_env does this).")
        flat = tensordict.reshape(-1)
        is_init, pos, quat = read_keys(flat, [self.init_key, *self._pose_keys], owner="AlohaExpert",
                                       fix="run it on make_env('aloha_...'), which reports the objects' poses")
        is_init = is_init.reshape(-1).cpu().numpy()
        layouts = torch.cat([pos, quat], dim=-1).double().cpu().numpy()  # [B, N, 7]
        while len(self._trajectories) < flat.shape[0]:
            self._trajectories.append(None)
            self._cursor.append(0)
            self.mocap_success.append(False)
        actions = np.empty((flat.shape[0], 14), dtype=np.float32)
        for b in range(flat.shape[0]):
            if is_init[b] or self._trajectories[b] is None:
                self._trajectories[b], self.mocap_success[b] = self.plan(layouts[b])
                self._cursor[b] = 0
            trajectory = self._trajectories[b]
            actions[b] = trajectory[min(self._cursor[b], len(trajectory) - 1)]
            self._cursor[b] += 1
        action = torch.from_numpy(actions).reshape(*tensordict.shape, 14)
        tensordict.set(self.action_key, action.to(tensordict.device or "cpu"))
        return tensordict

    def __getstate__(self) -> dict:
        # The mocap env holds a MuJoCo physics: rebuilt in the process that unpickles the expert.
        state = super().__getstate__() if hasattr(super(), "__getstate__") else self.__dict__.copy()
        state = dict(state)
        state["_sim"] = None
        return state
