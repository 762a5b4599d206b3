"""The one Franka MJCF: MuJoCo (inside the composer scene) and Pinocchio agree."""

import numpy as np
import pytest

from rpt_torchrl.envs import FRANKA_XML, HOME_QPOS, make_env
from rpt_torchrl.expert import FrankaKinematics, top_down_rotation


@pytest.fixture(scope="module")
def pick_env():
    return make_env("pick", from_pixels=False, seed=0)


def test_pinocchio_matches_mujoco_tcp_in_the_scene(pick_env):
    task = pick_env.base_env._env.task
    physics = pick_env.base_env._env.physics
    kin = FrankaKinematics()
    rng = np.random.default_rng(0)
    for _ in range(50):
        q = rng.uniform(kin.lower, kin.upper)
        physics.bind(task.robot.arm_joints).qpos = q
        physics.forward()
        site = physics.bind(task.robot.tcp_site)
        pos, rot = kin.tcp_pose(q)
        np.testing.assert_allclose(pos, site.xpos, atol=1e-6)
        np.testing.assert_allclose(rot, site.xmat.reshape(3, 3), atol=1e-6)


def test_home_pose_points_down_at_documented_position():
    kin = FrankaKinematics()
    pos, rot = kin.tcp_pose(HOME_QPOS)
    np.testing.assert_allclose(pos, [0.307, 0.0, 0.487], atol=2e-3)
    np.testing.assert_allclose(rot[:, 2], [0, 0, -1], atol=1e-6)


def test_limits_and_masses_come_from_the_file():
    import mujoco

    model = mujoco.MjModel.from_xml_path(str(FRANKA_XML))
    np.testing.assert_allclose(model.jnt_range[3], [-3.0718, -0.0698])
    np.testing.assert_allclose(model.body("link1").mass, 4.970684)
    assert model.nu == 8 and model.body("hand").mass[0] == pytest.approx(0.73)


def test_inverse_kinematics_reaches_workspace_poses():
    kin = FrankaKinematics()
    for x, y, z, yaw in [
        (0.4, -0.2, 0.03, 0.5), (0.65, 0.2, 0.2, -0.7), (0.5, 0.0, 0.1, 0.0)
    ]:
        q, err = kin.inverse(np.array([x, y, z]), top_down_rotation(yaw), kin.home)
        assert err < 1e-4
        assert np.all(q >= kin.lower) and np.all(q <= kin.upper)
        np.testing.assert_allclose(kin.tcp_pose(q)[0], [x, y, z], atol=1e-4)
