"""The scripted expert, as a TorchRL policy, on every task."""

import numpy as np
import pytest

from rpt_torchrl.envs import make_env
from rpt_torchrl.expert import ExpertNoise, ScriptedExpert, grasp_yaw


@pytest.mark.parametrize("task", ["pick", "bin_pick", "stack", "destack"])
def test_expert_solves_seeded_episodes(task):
    env = make_env(task, from_pixels=False, seed=123)
    expert = ScriptedExpert(task)
    results = [bool(env.rollout(env.max_steps, expert)["next", "success"][-1]) for _ in range(3)]
    assert sum(results) >= 2, results


def test_expert_in_batched_env_restarts_on_reset():
    from functools import partial

    from torchrl.envs import SerialEnv

    env = SerialEnv(2, partial(make_env, "pick", from_pixels=False))
    env.set_seed(1)
    expert = ScriptedExpert("pick")
    td = env.rollout(200, expert, break_when_any_done=False)  # two episodes per worker
    success = td["next", "success"].squeeze(-1)
    assert success[:, :100].any(-1).all() and success[:, 100:].any(-1).all()
    env.close()


def test_expert_needs_is_init():
    env = make_env("pick", from_pixels=False).base_env
    with pytest.raises(KeyError, match="InitTracker"):
        ScriptedExpert("pick")(env.reset())


def test_bad_arguments():
    with pytest.raises(ValueError, match="allowed: bin_pick, destack, pick, stack"):
        ScriptedExpert("pour")
    with pytest.raises(ValueError, match="ExpertNoise.timing"):
        ExpertNoise(timing=1.5)


def test_grasp_yaw_closes_across_the_narrow_side():
    # A brick 6 x 4 cm lying along world x: fingers must close along x-world's normal, y.
    yaw, half_width = grasp_yaw(np.array([1.0, 0, 0, 0]), np.array([0.03, 0.02, 0.02]))
    assert half_width == pytest.approx(0.02)
    closing = np.array([np.sin(yaw), -np.cos(yaw)])
    assert abs(closing @ np.array([0.0, 1.0])) == pytest.approx(1.0)
    # A cube turned by 80 deg: the grasp yaw is folded into the quarter turn nearest zero.
    q = np.array([np.cos(np.deg2rad(40)), 0, 0, np.sin(np.deg2rad(40))])
    yaw, _ = grasp_yaw(q, np.array([0.025] * 3))
    assert abs(yaw) <= np.pi / 4 + 1e-9


def test_scaled_noise_breaks_grasps_and_collect_keeps_the_failures(tmp_path):
    """``--noise-scale 4 --keep-failures``: the failures variant of the pre-training data."""
    from rpt_torchrl.cli import main
    from rpt_torchrl.data.format import read_meta
    from rpt_torchrl.expert import DEFAULT_NOISE

    scaled = DEFAULT_NOISE.scaled(4.0)
    assert scaled.position == pytest.approx(4 * DEFAULT_NOISE.position) and scaled.timing == DEFAULT_NOISE.timing
    with pytest.raises(ValueError, match="noise scale"):
        DEFAULT_NOISE.scaled(-1.0)
    out = tmp_path / "noisy"
    assert main(["collect", "--task", "stack", "--episodes", "6", "--out", str(out), "--cameras", "",
                 "--noise-scale", "4", "--keep-failures", "--quiet"]) == 0
    meta = read_meta(out)
    assert meta["num_episodes"] == 6 and meta["collection"]["keep_failures"]
    assert meta["collection"]["noise"]["position"] == pytest.approx(0.02)
    assert meta["success_rate"] < 1.0  # 2 cm / 20 deg breaks stacks (FRANKA_ENV.md)
