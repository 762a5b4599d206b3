"""The ALOHA tasks (rpt_torchrl/envs/aloha), ACT's scripted expert and their collection.

gym-aloha is an optional extra that CI installs (``.ci/run``), so these tests run there; the
install itself is checked here too: gym-aloha at our pinned version on the project's MuJoCo and
dm_control, not the older ones its metadata asks for.
"""

from __future__ import annotations

import functools
import importlib.metadata
import pathlib
import sys

import numpy as np
import pytest
import torch
from torchrl.envs import ParallelEnv, SerialEnv
from torchrl.envs.utils import check_env_specs

from rpt_torchrl.envs import make_env
from rpt_torchrl.envs.aloha import ALOHA_CAMERAS, ALOHA_TASKS, GYM_ALOHA_VERSION, INSTALL
from rpt_torchrl.errors import MissingExtraError
from rpt_torchrl.keys import image_key

TASKS = sorted(ALOHA_TASKS)
ROOT = pathlib.Path(__file__).resolve().parents[1]


@pytest.fixture(autouse=True)
def _seeded_random_actions():
    # Random joint targets over the whole control range can make the ALOHA physics diverge within a few
    # steps (dm_control's PhysicsError, mjWARN_BADQACC; README "ALOHA"): the random rollouts here are seeded.
    torch.manual_seed(0)


def _version(text: str) -> tuple[int, ...]:
    return tuple(int(part) for part in text.split(".")[:3] if part.isdigit())


class TestInstall:
    def test_gym_aloha_runs_on_the_projects_mujoco(self):
        """The versions installed are ours: gym-aloha's pins (mujoco<3.9, dm-control<1.1) did not downgrade them."""
        import dm_control
        import mujoco

        assert importlib.metadata.version("gym-aloha") == GYM_ALOHA_VERSION
        assert _version(mujoco.__version__) >= (3, 9), mujoco.__version__
        assert _version(importlib.metadata.version("mujoco")) == _version(mujoco.__version__)
        assert _version(importlib.metadata.version("dm_control")) >= (1, 0, 20)
        assert dm_control.__file__  # the project's dm_control is the one imported
        env = make_env("aloha_insertion", from_pixels=False, seed=0)
        td = env.rollout(5)
        assert td["next", "observation", "state"].shape == (5, 14)

    def test_ci_installs_it_without_its_pins(self):
        ci = (ROOT / ".ci" / "run").read_text()
        assert "--no-deps" in ci and "gym-aloha==" in ci and "aloha]" in ci
        assert f"--no-deps gym-aloha=={GYM_ALOHA_VERSION}" in INSTALL

    def test_missing_gym_aloha_is_one_line_naming_the_install(self, monkeypatch):
        monkeypatch.setitem(sys.modules, "gym_aloha", None)  # import gym_aloha now raises ImportError
        with pytest.raises(MissingExtraError) as err:
            make_env("aloha_transfer_cube", from_pixels=False)
        assert "\n" not in str(err.value) and INSTALL in str(err.value)


@pytest.mark.parametrize("task", TASKS)
class TestEnv:
    def test_specs_and_keys(self, task):
        env = make_env(task, cameras=("top",), image_size=24, seed=0)
        check_env_specs(env)
        td = env.rollout(3)
        assert td["observation", "state"].shape == (3, 14) and td["action"].shape == (3, 14)
        assert td[image_key("top")].shape == (3, 24, 24, 3) and td[image_key("top")].dtype == torch.uint8
        objects = 1 if task == "aloha_transfer_cube" else 2
        assert td["privileged", "object_pos"].shape == (3, objects, 3)
        assert td["privileged", "object_quat"].shape == (3, objects, 4)
        assert td["next", "success"].dtype == torch.bool and td["is_init"][0].item()
        assert env.max_steps == 400

    def test_seeded_layouts_repeat_and_differ(self, task):
        from gym_aloha import utils

        env = make_env(task, from_pixels=False)
        layouts = []
        for seed in (3, 4, 3):
            env.set_seed(seed)
            layouts.append(env.reset()["privileged", "object_pos"])
        assert torch.equal(layouts[0], layouts[2]) and not torch.allclose(layouts[0], layouts[1])
        # The layout of seed s is gym-aloha's (and so LeRobot's evaluation's) for seed=s.
        theirs = utils.sample_box_pose(3)[None] if task == "aloha_transfer_cube" else np.stack(utils.sample_insertion_pose(3))
        np.testing.assert_allclose(layouts[0].numpy(), theirs[:, :3], atol=1e-6)

    def test_chosen_cameras_render_at_the_asked_size(self, task):
        env = make_env(task, cameras=("angle", "left_wrist"), image_size=20, seed=1)
        td = env.reset()
        assert set(td["observation", "image"].keys()) == {"angle", "left_wrist"}
        for cam in ("angle", "left_wrist"):
            frame = td[image_key(cam)]
            assert frame.shape == (20, 20, 3) and frame.float().std() > 0  # not a blank frame

    def test_a_frame_schedule_renders_only_the_steps_it_names(self, task):
        from conftest import check_frame_schedule

        check_frame_schedule(functools.partial(make_env, task, cameras=("top",), image_size=24, seed=2), ("top",))

    def test_clear_errors(self, task):
        with pytest.raises(ValueError, match="allowed: \\['top', 'angle'"):
            make_env(task, cameras=("hand",))  # a Franka camera
        with pytest.raises(ValueError, match="image_size"):
            make_env(task, image_size=0)
        with pytest.raises(ValueError, match="render_quality"):
            make_env(task, from_pixels=False, render_quality="pretty")


def test_every_camera_of_the_scene_renders():
    env = make_env("aloha_transfer_cube", cameras=ALOHA_CAMERAS, image_size=8, seed=0)
    assert set(env.reset()["observation", "image"].keys()) == set(ALOHA_CAMERAS)


def test_serial_and_parallel_envs():
    factory = functools.partial(make_env, "aloha_transfer_cube", cameras=("top",), image_size=16)
    serial = SerialEnv(2, factory)
    check_env_specs(serial)
    serial.close()
    parallel = ParallelEnv(2, factory)
    try:
        parallel.set_seed(0)
        td = parallel.rollout(4)
        assert td[image_key("top")].shape == (2, 4, 16, 16, 3)
        assert td["observation", "state"].shape == (2, 4, 14)
    finally:
        parallel.close()


@pytest.mark.parametrize("task", TASKS)
def test_expert_succeeds_on_replay(task):
    from rpt_torchrl.expert import AlohaExpert, make_expert

    env = make_env(task, from_pixels=False)
    expert = make_expert(task)
    assert isinstance(expert, AlohaExpert)
    for seed in (0, 1):
        env.set_seed(seed)
        td = env.rollout(env.max_steps, expert, break_when_any_done=False)
        assert td.shape == (400,) and bool(td["next", "success"].any()), (task, seed)
        assert expert.mocap_success[0]


def test_expert_refuses_noise():
    from rpt_torchrl.expert import DEFAULT_NOISE, AlohaExpert

    with pytest.raises(ValueError, match="no noise model"):
        AlohaExpert("aloha_insertion", noise=DEFAULT_NOISE)


def test_collect_writes_a_dataset(tmp_path):
    from rpt_torchrl.data import CollectConfig, collect, load_dataset, read_meta

    config = CollectConfig("aloha_transfer_cube", 1, image_size=16, cameras=("top",))
    assert config.end_after_success is None and config.noise.position == 0  # ACT's: full episodes, no noise
    meta = collect(config, tmp_path / "d", progress=False)
    assert meta["robot"] == "aloha" and meta["cameras"] == ["top"] and meta["control_hz"] == 50
    assert meta["state_dim"] == 14 and meta["action_dim"] == 14
    assert meta["num_episodes"] == 1 and meta["num_steps"] == 400 and meta["episodes"][0]["success"]
    assert len(meta["statistics"]["action"]["mean"]) == 14
    assert read_meta(tmp_path / "d") == meta
    data = load_dataset(tmp_path / "d")
    assert len(data) == 400
    row = data[0]
    assert row[image_key("top")].shape[-3:] == (16, 16, 3) and row["observation", "state"].shape[-1] == 14
    assert collect(config, tmp_path / "d", progress=False) == meta  # rerun: nothing to do


@pytest.mark.slow
@pytest.mark.parametrize("task", TASKS)
def test_expert_over_more_seeds(task):
    from rpt_torchrl.expert import AlohaExpert

    env = make_env(task, from_pixels=False)
    expert = AlohaExpert(task)
    wins = 0
    for seed in range(10, 16):
        env.set_seed(seed)
        wins += bool(env.rollout(env.max_steps, expert, break_when_any_done=False)["next", "success"].any())
    assert wins >= 5, wins


@pytest.mark.slow
def test_cli_collect_insertion_with_two_workers(tmp_path, capsys):
    from rpt_torchrl.cli import main
    from rpt_torchrl.data import read_meta

    out = tmp_path / "ins"
    assert main(["collect", "--task", "aloha_insertion", "--episodes", "2", "--workers", "2", "--out", str(out),
                 "--cameras", "top,left_wrist", "--image-size", "16", "--quiet"]) == 0
    meta = read_meta(out)
    assert meta["cameras"] == ["top", "left_wrist"] and meta["num_episodes"] == 2 and meta["num_steps"] == 800
    assert "aloha_insertion" in capsys.readouterr().out


@pytest.mark.slow
def test_the_aloha_benchmark_script_runs_every_stage_and_keeps_its_points(tmp_path, capsys):
    """collect → MAE → encode → pre-train → fine-tune → evaluate on ALOHA, through the CLI; resumable."""
    import json
    import os
    import subprocess

    script = ROOT / "experiments" / "aloha_benchmark.py"
    command = [sys.executable, str(script), "--work", str(tmp_path / "work"), "--results", str(tmp_path / "results"),
               "--tasks", "aloha_transfer_cube", "--arms", "rpt", "act", "--demos", "1", "--eval-episodes", "1",
               "--mae-steps", "3", "--pretrain-epochs", "1", "--epochs", "1", "--image-size", "16"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=1200, env=dict(os.environ))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    results = tmp_path / "results" / "aloha_transfer_cube"
    table = json.loads((results / "table.json").read_text())
    assert [(r["arm"], r["episodes"]) for r in table["rows"]] == [("rpt", 1), ("act", 1)]
    assert table["differences"][0]["arms"] == "rpt - act"
    text = (results / "table.md").read_text()
    assert "arXiv 2304.13705" in text and "rpt-torchrl pretrain-vision" in text
    # one task measured, yet its encoder sees both tasks' frames: the encoder of a run of both
    [mae] = [line for line in text.splitlines() if line.startswith("rpt-torchrl pretrain-vision")]
    assert all(str(tmp_path / "work" / "data" / task) in mae for task in ("aloha_transfer_cube", "aloha_insertion"))
    assert {p.name for p in (results / "points").iterdir()} == {"rpt", "act"}
    pretrain = json.loads((tmp_path / "work" / "aloha_transfer_cube" / "pretrain" / "summary.json").read_text())
    assert pretrain["finished"]
    again = subprocess.run(command, capture_output=True, text=True, timeout=600, env=dict(os.environ))
    assert again.returncode == 0 and "rpt-torchrl" not in again.stdout  # every stage done: nothing runs again
    # the diffusion arm trains its budget search's 16x the other arms' epochs, as a point of its own name
    arms = command.index("--arms")
    planned = subprocess.run([*command[:arms + 1], "diffusion", *command[arms + 3:], "--dry-run"], capture_output=True,
                             text=True, timeout=600, env=dict(os.environ))
    [finetune] = [line for line in planned.stdout.splitlines() if "rpt-torchrl finetune" in line]
    assert "aloha_transfer_cube_diffusion_16x:" in finetune and "--epochs 16 " in finetune, planned.stdout
    # an ALOHA policy on a task of the other robot is refused in one line
    from rpt_torchrl.cli import main

    policy = tmp_path / "work" / "aloha_transfer_cube" / "rpt" / "finetune"
    assert main(["evaluate", "--policy", str(policy), "--task", "pick", "--episodes", "1", "--out",
                 str(tmp_path / "ev"), "--quiet"]) == 2
    assert "evaluate it on a task of its own robot" in capsys.readouterr().err


@pytest.mark.slow
def test_the_cross_robot_script_fine_tunes_aloha_from_franka_pre_training(tmp_path):
    """One encoder over both robots' frames; ALOHA fine-tuned from a Franka-only trunk gets fresh ALOHA stems."""
    import json
    import os
    import subprocess

    import torch as torch_

    command = [sys.executable, str(ROOT / "experiments" / "cross_robot.py"), "--work", str(tmp_path / "work"),
               "--results", str(tmp_path / "results"), "--demos", "1", "--inits", "franka", "scratch",
               "--franka-episodes", "1", "--franka-tasks", "pick", "--aloha-episodes", "1", "--image-size", "16", "--mae-steps", "2", "--pretrain-epochs", "1",
               "--epochs", "1", "--eval-episodes", "1", "--headline-seeds", "0", "--headline-episodes", "1"]
    done = subprocess.run(command, capture_output=True, text=True, timeout=1500, env=dict(os.environ))
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    table = json.loads((tmp_path / "results" / "aloha_transfer_cube" / "table.json").read_text())
    assert [(r["arm"], r["demos"]) for r in table["rows"]] == [("franka", 1), ("scratch", 1)]
    assert table["differences"][0]["arms"] == "franka - scratch"
    ckpt = torch_.load(tmp_path / "work" / "aloha_transfer_cube" / "franka_1" / "finetune" / "checkpoint.pt",
                       weights_only=True)
    assert ckpt["stems"]["embodiment"] is None and "trunk" in ckpt["stems"]["loaded"]
    assert {"state", "action", "camera:top"} <= set(ckpt["stems"]["fresh"])
    meta = json.loads((tmp_path / "work" / "encoded" / "pick" / "meta.json").read_text())
    assert meta["encoder"]["spec"].endswith("vision/encoder.pt")  # the one encoder of every dataset
