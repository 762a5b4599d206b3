"""The four RPT tasks as TorchRL environments."""

import functools

import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from rpt_torchrl.envs import HOME_QPOS, TASKS, make_env
from rpt_torchrl.envs.robot import JOINT_VELOCITY_LIMITS
from rpt_torchrl.envs.tasks.base import BLUE, CUBE_COLOURS, CUBE_HALF_SIZE, MIN_COLOUR_DISTANCE, RED
from rpt_torchrl.expert import FrankaKinematics, top_down_rotation
from rpt_torchrl.keys import CAMERAS, image_key

ALL_TASKS = sorted(TASKS)
H = CUBE_HALF_SIZE


class TestSpecs:
    @pytest.mark.parametrize("task", ALL_TASKS)
    def test_single(self, task):
        env = make_env(task, image_size=32, seed=0)
        check_env_specs(env)
        td = env.reset()
        for cam in CAMERAS:
            img = td[image_key(cam)]
            assert img.shape == (32, 32, 3) and img.dtype == torch.uint8
        assert td["observation", "state"].dtype == torch.float32
        assert env.action_spec.shape == (8,) and env.action_spec.dtype == torch.float32

    @pytest.mark.parametrize("task", ALL_TASKS)
    def test_serial(self, task):
        env = SerialEnv(2, functools.partial(make_env, task, image_size=32, cameras=("hand",)))
        env.set_seed(0)
        check_env_specs(env)
        env.close()

    @pytest.mark.parametrize("task", ALL_TASKS)
    def test_parallel(self, task):
        env = ParallelEnv(2, functools.partial(make_env, task, image_size=32, cameras=("left",)))
        try:
            env.set_seed(0)
            check_env_specs(env)
            td = env.rollout(3)
            assert td[image_key("left")].shape == (2, 3, 32, 32, 3)
            # Each worker has its own seed: the layouts differ.
            pos = td["privileged", "object_pos"][:, 0]
            assert not torch.equal(pos[0], pos[1])
        finally:
            env.close()

    def test_state_only_has_no_images(self):
        env = make_env("pick", from_pixels=False)
        check_env_specs(env)
        assert ("observation", "image") not in env.observation_spec.keys(True)


    def test_episode_seeder_specs(self):
        from rpt_torchrl.data import EpisodeSeeder

        env = make_env("pick", from_pixels=False).append_transform(EpisodeSeeder([3, 5], seed=10))
        check_env_specs(env)
        assert env.observation_spec["episode"].dtype == torch.int64
        assert [int(env.reset()["episode"]) for _ in range(3)][-1] < 0  # ids exhausted: surplus
        serial = SerialEnv(2, [functools.partial(_seeded_env, [w]) for w in (0, 1)])
        check_env_specs(serial)
        serial.close()


def _seeded_env(ids):
    from rpt_torchrl.data import EpisodeSeeder

    return make_env("pick", from_pixels=False).append_transform(EpisodeSeeder(ids, seed=0))


class TestVLASchema:
    """Our keys are TorchRL's VLA schema (``torchrl.data.vla``) where they mean the same thing."""

    def test_keys_come_from_the_schema_with_their_on_disk_values(self):
        from torchrl.data import vla

        from rpt_torchrl import keys

        for ours, theirs in (("OBSERVATION", "OBSERVATION_KEY"), ("IMAGE_KEY", "IMAGE_KEY"),
                             ("STATE_KEY", "STATE_KEY"), ("ACTION_KEY", "ACTION_KEY"),
                             ("CHUNK_KEY", "ACTION_CHUNK_KEY"), ("ACTION_IS_PAD_KEY", "ACTION_IS_PAD_KEY")):
            assert getattr(keys, ours) is getattr(vla, theirs), ours
        # datasets on disk depend on these values
        assert (keys.OBSERVATION, keys.IMAGE_KEY, keys.STATE_KEY, keys.LATENT_KEY) == (
            "observation", ("observation", "image"), ("observation", "state"), ("observation", "latent"))
        assert (keys.ACTION_KEY, keys.CHUNK_KEY, keys.ACTION_IS_PAD_KEY, keys.EPISODE_KEY) == (
            "action", ("vla_action", "chunk"), "action_is_pad", "episode")

    @pytest.mark.parametrize("from_pixels", [True, False])
    def test_rollouts_pass_the_schema_check(self, from_pixels):
        from torchrl.data.vla import validate_vla_tensordict

        env = make_env("pick", image_size=32, cameras=("hand",), from_pixels=from_pixels, seed=0)
        td = env.rollout(3)
        # RPT has no language instruction; the rest of the schema holds (per-camera images, state, action)
        assert validate_vla_tensordict(td, require_instruction=False) == []
        assert validate_vla_tensordict(td["next"], require_instruction=False, require_action=False) == []
        assert validate_vla_tensordict(td, raise_on_error=False) == [
            "missing language instruction at key 'language_instruction'"]


class TestSeeding:
    def test_same_seed_same_first_frame_and_state(self):
        a = make_env("bin_pick", image_size=48, seed=3).reset()
        b = make_env("bin_pick", image_size=48, seed=3).reset()
        for key in [image_key(c) for c in CAMERAS] + [("observation", "state"), ("privileged", "object_pos")]:
            assert torch.equal(a[key], b[key]), key

    def test_other_seed_differs(self):
        a = make_env("pick", image_size=48, seed=3).reset()
        b = make_env("pick", image_size=48, seed=4).reset()
        assert not torch.equal(a[image_key("left")], b[image_key("left")])
        assert not torch.equal(a["observation", "state"], b["observation", "state"])

    def test_set_seed_replays_episodes(self):
        env = make_env("stack", from_pixels=False)
        env.set_seed(11)
        first = env.reset()["privileged", "object_pos"]
        env.reset()
        env.set_seed(11)
        assert torch.equal(env.reset()["privileged", "object_pos"], first)


class TestControl:
    def test_static_hold_at_home(self):
        env = make_env("pick", from_pixels=False, seed=0, arm_start_noise=0.0)
        td = env.reset()
        action = torch.tensor([*HOME_QPOS, 0.08], dtype=torch.float32)
        drift = 0.0
        for _ in range(100):
            td = env.step(td.set("action", action))["next"]
            drift = max(drift, float((td["observation", "state"][:7] - action[:7]).abs().max()))
        assert drift < 1e-3

    def test_targets_move_no_faster_than_velocity_limits(self):
        env = make_env("pick", from_pixels=False, seed=0, arm_start_noise=0.0)
        td = env.reset()
        action = torch.tensor([*(HOME_QPOS + 1.0), 0.0], dtype=torch.float32)
        env.step(td.set("action", action))
        applied = env.base_env._env.task._applied_target
        np.testing.assert_allclose(applied[:7] - HOME_QPOS, JOINT_VELOCITY_LIMITS * 0.1, rtol=1e-6)

    @pytest.mark.parametrize("task,steps", [("pick", 100), ("stack", 200)])
    def test_episode_limit_truncates(self, task, steps):
        env = make_env(task, from_pixels=False, seed=0)
        td = env.rollout(1000, break_when_any_done=True)
        assert td.shape[0] == steps
        assert td["next", "truncated"][-1].item() and not td["next", "terminated"][-1].item()
        assert not td["next", "done"][:-1].any()
        assert (td["next", "reward"] >= 0).all() and (td["next", "reward"] <= 1).all()

    def test_max_steps_overrides_default(self):
        env = make_env("pick", from_pixels=False, max_steps=7)
        assert env.rollout(100).shape[0] == 7


class TestBadInput:
    def test_unknown_task(self):
        with pytest.raises(ValueError, match="allowed: .*bin_pick.*destack.*pick.*stack"):
            make_env("pour")

    def test_unknown_camera(self):
        with pytest.raises(ValueError, match="allowed: \\['hand', 'left', 'right'\\]"):
            make_env("pick", cameras=("hand", "top"))

    @pytest.mark.parametrize("size", [0, -8, 1.5])
    def test_bad_image_size(self, size):
        with pytest.raises(ValueError, match="image_size must be a positive int"):
            make_env("pick", image_size=size)

    def test_nan_action_raises_and_env_keeps_working(self):
        env = make_env("pick", from_pixels=False, seed=0)
        td = env.reset()
        before = env.base_env._env.physics.get_state().copy()
        bad = torch.full((8,), float("nan"))
        with pytest.raises(ValueError, match="action must be finite"):
            env.step(td.clone().set("action", bad))
        np.testing.assert_array_equal(env.base_env._env.physics.get_state(), before)
        good = td["observation", "state"].clone()
        out = env.step(td.set("action", good))
        assert torch.isfinite(out["next", "observation", "state"]).all()


def _grasp(env, index, position, *, width_margin=5e-4):
    """Puts object ``index`` at ``position`` between the closed fingers of a top-down grasp."""
    task, physics = env.base_env._env.task, env.base_env._env.physics
    kin = FrankaKinematics()
    q, err = kin.inverse(np.asarray(position), top_down_rotation(0.0), kin.home)
    assert err < 1e-4
    half_width = task.objects[index].half_extents[1]
    physics.bind(task.robot.arm_joints).qpos = q
    physics.bind(task.robot.finger_joints).qpos = half_width - width_margin
    _place(env, index, position)


def _place(env, index, position):
    task, physics = env.base_env._env.task, env.base_env._env.physics
    joint = physics.bind(task.free_joints[index])
    joint.qpos[:3] = position
    joint.qpos[3:] = (1.0, 0.0, 0.0, 0.0)
    joint.qvel[:] = 0.0


def _check(env) -> bool:
    task, physics = env.base_env._env.task, env.base_env._env.physics
    physics.forward()
    task.scene_state(physics, refresh=True)
    return task.is_success(physics)


class TestSuccess:
    def test_pick(self):
        env = make_env("pick", from_pixels=False, seed=0)
        env.reset()
        task = env.base_env._env.task
        i = task.target_index(env.base_env._env.physics)
        x, y, z0 = task._initial_object_pos[i]
        _grasp(env, i, (x, y, z0 + 0.06))
        assert _check(env)
        _grasp(env, i, (x, y, z0 + 0.02))  # held but not lifted enough
        assert not _check(env)
        _grasp(env, i, (x, y, z0 + 0.06), width_margin=-0.01)  # lifted, fingers apart
        assert not _check(env)

    def test_bin_pick(self):
        env = make_env("bin_pick", from_pixels=False, seed=0)
        env.reset()
        rim = env.base_env._env.task.rim_height
        _grasp(env, 0, (0.5, 0.0, rim + 0.06))
        assert _check(env)
        _grasp(env, 0, (0.5, 0.0, rim + 0.02))
        assert not _check(env)

    def test_stack(self):
        env = make_env("stack", from_pixels=False, seed=0)
        env.reset()
        _place(env, 1, (0.5, 0.0, H))
        _place(env, 0, (0.5 + 0.01, 0.0, 3 * H))
        assert _check(env)
        _place(env, 0, (0.5 + 0.1, 0.0, H))
        assert not _check(env)
        _grasp(env, 0, (0.5, 0.0, 3 * H))  # on top but still held
        assert not _check(env)

    def test_destack(self):
        env = make_env("destack", from_pixels=False, seed=0)
        env.reset()
        assert not _check(env)  # starts stacked
        _place(env, 1, (0.5, 0.0, H))
        _place(env, 0, (0.5, 0.15, H))
        assert _check(env)
        _place(env, 0, (0.5, 2 * H, H))  # side by side, touching
        assert not _check(env)

    @pytest.mark.parametrize("task", ALL_TASKS)
    def test_initial_scene_is_not_solved(self, task):
        env = make_env(task, from_pixels=False, seed=5)
        td = env.reset()
        assert not td["success"].item()


class TestRoleColours:
    """Which cube to pick or put on top is visible: the policy sees no privileged target."""

    @pytest.mark.parametrize("task,roles", [("pick", None), ("stack", {0: RED, 1: BLUE}),
                                            ("destack", {0: RED, 1: BLUE})])
    def test_roles_keep_their_colour_and_others_vary(self, task, roles):
        env = make_env(task, from_pixels=False, seed=0)
        base = env.base_env._env
        distractors = set()
        for _ in range(8):
            env.reset()
            physics = base.physics
            rgb = np.array(physics.bind([o.geom for o in base.task.objects]).rgba)[:, :3]
            expected = roles or {base.task.target_index(physics): RED}
            for index, colour in expected.items():
                np.testing.assert_allclose(rgb[index], CUBE_COLOURS[colour], atol=1e-6)
            others = [tuple(np.round(c, 3)) for i, c in enumerate(rgb) if i not in expected]
            assert all(np.linalg.norm(np.array(c) - CUBE_COLOURS[r]) > MIN_COLOUR_DISTANCE
                       for c in others for r in expected.values())
            distractors.update(others)
        if task == "pick":
            assert len(distractors) > 2  # distractor colours are drawn, not fixed


class TestSideCameras:
    """The fixed cameras are framed on the workspace: every object of every layout is in view,
    and a 5 cm cube is >= 4 px across at 64 px anywhere on the table (median 5; the earlier side
    views gave 2.6-3.7)."""

    @staticmethod
    def pixel(physics, camera: str, point: np.ndarray, size: int) -> np.ndarray:
        """(column, row) of a world point in a ``size`` px image of a MuJoCo camera (pinhole)."""
        cam = physics.model.name2id(camera, "camera")
        position, rotation = physics.data.cam_xpos[cam], physics.data.cam_xmat[cam].reshape(3, 3)
        x, y, z = rotation.T @ (point - position)  # camera frame: looks along -z, +y up
        focal = size / 2 / np.tan(np.deg2rad(physics.model.cam_fovy[cam]) / 2)
        return np.array([size / 2 + focal * x / -z, size / 2 - focal * y / -z])

    @pytest.mark.parametrize("task", ["pick", "stack", "bin_pick"])
    def test_objects_project_inside_both_views(self, task):
        env = make_env(task, from_pixels=False, seed=11)
        base = env.base_env._env
        for _ in range(10):
            positions = env.reset()["privileged", "object_pos"].double().numpy()
            for camera in ("left_camera", "right_camera"):
                for point in positions:
                    column, row = self.pixel(base.physics, camera, point, 64)
                    assert 2 <= column <= 62 and 2 <= row <= 62, (task, camera, point, column, row)
                    cam = base.physics.model.name2id(camera, "camera")
                    sideways = base.physics.data.cam_xmat[cam].reshape(3, 3)[:, 0] * H  # half a cube along the image x
                    width = (self.pixel(base.physics, camera, point + sideways, 64)
                             - self.pixel(base.physics, camera, point - sideways, 64))[0]
                    assert width >= 4, (task, camera, point, width)
