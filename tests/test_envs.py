"""The four RPT tasks as TorchRL environments."""

import functools

import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from rpt_torchrl.envs import HOME_QPOS, TASKS, make_env, simulator_check
from rpt_torchrl.envs.simulator_check import sibling_tendon_servo_settles
from rpt_torchrl.errors import UnsupportedSimulatorError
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

    def test_episode_seeder_repeats_layouts_in_groups(self):
        from rpt_torchrl.data import EpisodeSeeder

        def seeded():
            return make_env("pick", from_pixels=False).append_transform(EpisodeSeeder(range(4), seed=10,
                                                                                      episodes_per_layout=2))

        check_env_specs(seeded())
        env = seeded()
        resets = [env.reset() for _ in range(4)]
        layouts = [r["privileged", "object_pos"] for r in resets]
        assert [int(r["episode"]) for r in resets] == [0, 1, 2, 3]
        assert torch.equal(layouts[0], layouts[1]) and torch.equal(layouts[2], layouts[3])
        assert not torch.equal(layouts[1], layouts[2])
        with pytest.raises(ValueError, match="episodes_per_layout must be a positive int"):
            EpisodeSeeder(range(4), episodes_per_layout=0)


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

    def test_gripper_closes_and_opens_on_command(self):
        # What mujoco 4.2.0 broke: the tendon servo chattered at its limit and never closed.
        env = make_env("pick", from_pixels=False, seed=0, arm_start_noise=0.0)
        td = env.reset()
        widths = []
        for width in (0.0,) * 5 + (0.08,) * 5:
            action = torch.tensor([*HOME_QPOS, width], dtype=torch.float32)
            td = env.step(td.set("action", action))["next"]
            widths.append(float(td["observation", "state"][-1]))
        assert widths[4] < 0.005 and widths[-1] > 0.075, widths


class TestFrameSchedule:
    def test_renders_only_the_steps_it_names(self):
        from conftest import check_frame_schedule

        check_frame_schedule(functools.partial(make_env, "pick", cameras=("hand", "left"), image_size=32, seed=3),
                             ("hand", "left"))

    def test_bad_schedules_and_the_uncached_cameras_are_refused(self):
        from rpt_torchrl.envs.frames import FrameSchedule

        with pytest.raises(ValueError, match="interval must be a positive int"):
            FrameSchedule(interval=0, context=2)
        with pytest.raises(ValueError, match="frame_schedule needs cache_cameras=True"):
            make_env("pick", image_size=32, cache_cameras=False, frame_schedule=FrameSchedule(interval=4, context=1))


class TestSimulatorCheck:
    def test_tells_the_implicit_step_from_an_explicit_one(self):
        assert sibling_tendon_servo_settles()
        assert sibling_tendon_servo_settles(integrator="implicit")
        assert not sibling_tendon_servo_settles(integrator="Euler")

    def test_an_unsupported_release_is_refused_before_building(self, monkeypatch):
        monkeypatch.setattr(simulator_check, "sibling_tendon_servo_settles", lambda **_: False)
        simulator_check.check_simulator.cache_clear()
        try:
            with pytest.raises(UnsupportedSimulatorError, match=r"mujoco .*python -m pip install 'mujoco>=3.2,<4.1'"):
                make_env("pick", from_pixels=False)
        finally:
            simulator_check.check_simulator.cache_clear()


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


def _fingerprint(td) -> dict[str, str]:
    """sha256 (16 hex digits) of every tensor's bytes, keys and dtypes, in three groups."""
    import hashlib

    hashes = {group: hashlib.sha256() for group in ("image", "state", "outcome")}
    for key in sorted(td.keys(True, True), key=str):
        tensor = td.get(key).contiguous()
        if "image" in key:
            group = "image"
        elif key[-1] in ("reward", "success", "done", "terminated", "truncated"):
            group = "outcome"
        else:
            group = "state"
        hashes[group].update(repr((key, str(tensor.dtype), tuple(tensor.shape))).encode())
        hashes[group].update(tensor.numpy().tobytes())
    return {group: h.hexdigest()[:16] for group, h in hashes.items()}


IDENTITY_ROLLOUTS = {
    # task: (seed, rollout steps, episode limit): resets inside each rollout, the expert
    # succeeds in the first episode of each.
    "pick": (0, 135, 45),
    "bin_pick": (0, 50, 40),
    "stack": (0, 70, 70),
}


def _identity_rollout(task: str, **env_kwargs):
    """The seeded noisy-expert rollout that :class:`TestFastPathIsIdentical` fingerprints."""
    from rpt_torchrl.expert import DEFAULT_NOISE, ScriptedExpert

    seed, steps, limit = IDENTITY_ROLLOUTS[task]
    env = make_env(task, cameras=CAMERAS, image_size=32, seed=seed, max_steps=limit, **env_kwargs)
    try:
        return env.rollout(steps, ScriptedExpert(task, noise=DEFAULT_NOISE, seed=seed), break_when_any_done=False)
    finally:
        env.close()


@functools.cache
def _fast_rollout(task: str):
    """:func:`_identity_rollout` with make_env's defaults, computed once per test session."""
    return _identity_rollout(task)


def _software_stack() -> tuple[str, ...]:
    """What the stored digests depend on: MuJoCo, the CPU architecture and the GL renderer."""
    import platform

    import mujoco
    from OpenGL import GL

    env = make_env("pick", cameras=("left",), image_size=8)  # held: its physics owns the GL context
    try:
        with env.base_env._env.physics.contexts.gl.make_current() as ctx:
            strings = [ctx.call(GL.glGetString, name) for name in (GL.GL_RENDERER, GL.GL_VERSION)]
    finally:
        env.close()
    return mujoco.__version__, platform.machine(), *(s.decode() if s else "unknown GL" for s in strings)


class TestFastPathIsIdentical:
    """The faster env (one reused camera per view, one physics reset across episodes, the ramp
    computed once per control step) gives bit-identical episodes to the code before it."""

    # _fingerprint(_identity_rollout(task)) per software stack (_software_stack) and CPU vector
    # extensions (None: not recorded). The MuJoCo 4.1.0 digests were computed with the code before
    # the speed-up (rendering through physics.render, recompiling at every reset, the ramp per
    # substep). The 4.0.1 ones, the project's stack since it bounds mujoco below 4.1, were computed
    # on 2026-12-23 with today's env on an AMD EPYC (AVX2): they pin the env's episodes on the CI
    # stack against later changes (that today's env equals the old path on any stack is
    # test_uncached_and_recompiling_path_gives_the_same_rollout's check). Physics bits differ
    # between the two releases, and stack's outcome too: contact dynamics amplify them.
    LLVMPIPE = ("llvmpipe (LLVM 15.0.6, 256 bits)", "4.5 (Compatibility Profile) Mesa 22.3.6")
    REFERENCES = {
        ("4.1.0", "x86_64", *LLVMPIPE, None): {
            "bin_pick": {"image": "0e1300d80a4e2f0f", "state": "2aec994b680d59cd", "outcome": "5c0ccd8f6f7b96c7"},
            "pick": {"image": "f3f8c3d6bac5302e", "state": "82887dc1647f7d1a", "outcome": "c749871c304ed84c"},
            "stack": {"image": "ffe74afaa75013cf", "state": "0f8621e5f5289394", "outcome": "2772a0d956191343"},
        },
        ("4.0.1", "x86_64", *LLVMPIPE, "AVX2"): {
            "bin_pick": {"image": "d0f0a5c67214fdfe", "state": "b5b2a1b7cdda0555", "outcome": "dc3eae25670e21e2"},
            "pick": {"image": "f3f8c3d6bac5302e", "state": "77c784f4d1b8e07e", "outcome": "c749871c304ed84c"},
            "stack": {"image": "ffe74afaa75013cf", "state": "f38a9ee49d64b299", "outcome": "ea0e635462ac8fac"},
        },
    }
    # AMD EPYC with AVX-512 (2026-12-24) gave the AVX2 digests to the bit; stored per extension set all the
    # same, so that a machine whose digests were never recorded skips rather than fails.
    REFERENCES[("4.0.1", "x86_64", *LLVMPIPE, "AVX-512")] = REFERENCES[("4.0.1", "x86_64", *LLVMPIPE, "AVX2")]

    @pytest.mark.parametrize("task", sorted(IDENTITY_ROLLOUTS))
    def test_rollout_matches_the_reference_of_its_stack(self, task):
        from rpt_torchrl.machine import cpu_description

        stack = _software_stack()
        extensions = cpu_description().rpartition("(")[2].rstrip(")")
        reference = self.REFERENCES.get((*stack, extensions)) or self.REFERENCES.get((*stack, None))
        if reference is None:
            pytest.skip(f"no reference digests for {stack} on {extensions}; stored: {sorted(map(str, self.REFERENCES))}")
        td = _fast_rollout(task)
        assert td["next", "success"].any() and td["next", "done"].any()  # the rollout covers both
        assert _fingerprint(td) == reference[task]

    def test_uncached_and_recompiling_path_gives_the_same_rollout(self):
        fast = _fast_rollout("pick")
        slow = _identity_rollout("pick", cache_cameras=False, recompile_every_episode=True)
        assert set(fast.keys(True, True)) == set(slow.keys(True, True))
        for key in fast.keys(True, True):
            assert torch.equal(fast[key], slow[key]), key

    @pytest.mark.parametrize("recompile", [False, True])
    def test_cached_camera_matches_a_fresh_render(self, recompile):
        # The hand camera moves with the arm; resets every 12 steps (a new physics each time
        # with recompile=True, so the cached camera must follow it).
        from rpt_torchrl.expert import ScriptedExpert

        env = make_env("pick", cameras=CAMERAS, image_size=32, seed=5, max_steps=12,
                       recompile_every_episode=recompile)
        expert = ScriptedExpert("pick")
        td = env.reset()
        task = env.base_env._env.task
        physics_ids = set()
        hand_moved = False
        for step in range(30):
            physics = env.base_env._env.physics
            physics_ids.add(id(physics.data))
            for cam in CAMERAS:
                fresh = physics.render(32, 32, camera_id=task._camera_element(cam).full_identifier)
                assert np.array_equal(td[image_key(cam)].numpy(), fresh), (step, cam)
            previous = td[image_key("hand")].clone()
            td = env.step_mdp(env.step(expert(td)))
            hand_moved |= not torch.equal(previous, td[image_key("hand")])
        assert hand_moved
        assert (len(physics_ids) > 1) == recompile

    def test_ramp_rows_are_the_per_substep_formula_bit_for_bit(self):
        env = make_env("pick", from_pixels=False, seed=0)
        td = env.reset()
        task = env.base_env._env.task
        ctrl = env.base_env._env.physics.data.ctrl
        action = torch.tensor([*(HOME_QPOS + 0.3), 0.02], dtype=torch.float32)
        env.step(td.set("action", action))
        start, target = task._step_start_target, task._applied_target
        n = task.physics_steps_per_control_step
        for k in range(1, n + 1):  # what before_substep computed before the ramp was precomputed
            alpha = min(k / n, 1.0)
            assert np.array_equal(task._ctrl_ramp[k - 1], start + alpha * (target - start)), k
        assert np.array_equal(ctrl[:8], task._ctrl_ramp[-1])  # the last substep's ctrl was written

    def test_reset_restores_contacts_a_failed_placement_left_off(self):
        env = make_env("pick", from_pixels=False, seed=0)
        env.reset()
        model = env.base_env._env.physics.model
        compiled = model.geom_contype.copy(), model.geom_conaffinity.copy()
        # What PropPlacer leaves behind when it gives up: unplaced props with contacts off.
        model.geom_contype[-1] = model.geom_conaffinity[-1] = 0
        env.reset()
        assert np.array_equal(model.geom_contype, compiled[0])
        assert np.array_equal(model.geom_conaffinity, compiled[1])
