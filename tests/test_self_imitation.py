"""A fine-tuned actor as `rpt-torchrl collect`'s source: its episodes in the expert's dataset format,
acting as evaluation runs it, resumable, and refused where it cannot be the same collection."""

import json

import pytest
import torch
from torchrl.envs.utils import check_env_specs

from rpt_torchrl.data import CollectConfig, collect
from rpt_torchrl.data.dataset import load_dataset
from rpt_torchrl.errors import DatasetError


@pytest.fixture(scope="module")
def bc_run(tmp_path_factory):
    """A tiny scratch chunk actor behaviour-cloned on two 32 px pick demos (:func:`conftest.make_pick_demos`)."""
    from conftest import make_pick_demos

    from rpt_torchrl.cli import main

    demos = make_pick_demos(tmp_path_factory.mktemp("self_imitation"))
    run = demos.root / "bc"
    assert main(["finetune", "--data", str(demos.encode("franka")), "--init", "scratch", "--epochs", "1",
                 "--batch-size", "16", "--out", str(run), "--quiet", "--val-fraction", "0", "--config",
                 "hidden_dim=32", "num_heads=2", "num_blocks=1", "context_length=4", "chunk_size=4"]) == 0
    return demos, run


def _stored_keys(path):
    return set(load_dataset(path).storage[:].keys(True, True))


@pytest.mark.slow
def test_policy_rollouts_are_stored_as_the_expert_stores_demonstrations(bc_run, tmp_path):
    from rpt_torchrl.agents.self_imitation import actor_rollouts
    from rpt_torchrl.policy import make_policy
    from rpt_torchrl.train.finetune import load_actor

    demos, run = bc_run
    config = CollectConfig("pick", 2, keep_failures=True, policy=str(run), seed=2_000_000)
    assert (config.cameras, config.image_size) == (("hand", "left", "right"), 32)  # the policy's, not 128
    _, make_env, _ = actor_rollouts(config)
    check_env_specs(make_env(episode_ids=range(1)))
    meta = collect(config, demos.root / "rollouts", progress=False)
    assert meta["num_episodes"] == 2 and [e["seed"] for e in meta["episodes"]] == [2_000_000, 2_000_001]
    assert meta["collection"]["policy"]["run"] == str(run.resolve())
    assert len(meta["collection"]["policy"]["sha256"]) == 64 and "noise" not in meta["collection"]
    assert meta["collect_seconds"] > 0
    # the same keys as the expert's demonstrations: encoded and fine-tuned on like them
    assert _stored_keys(demos.root / "rollouts") == _stored_keys(demos.root / "franka")
    # the stored actions are the ones evaluation's executor takes on that layout
    actor, _ = load_actor(run)
    env = make_env(episode_ids=range(1), transforms=None)  # evaluation's env: the actor is the policy instead
    with torch.no_grad():
        expected = env.rollout(6, make_policy(actor, chunk_size=actor.chunk_size, temporal_ensemble=0.01))["action"]
    stored = load_dataset(demos.root / "rollouts").storage[:]
    torch.testing.assert_close(stored["action"][:6], expected, rtol=0, atol=0)
    # self-imitation's next step: encoded like demonstrations, fine-tuned on beside them
    from rpt_torchrl.cli import main

    assert main(["finetune", "--data", str(demos.encode("rollouts")), str(demos.root / "franka_enc"), "--init",
                 "scratch", "--episodes", "3", "--epochs", "1", "--batch-size", "16", "--out",
                 str(tmp_path / "again"), "--quiet", "--config", "hidden_dim=32", "num_heads=2", "num_blocks=1",
                 "context_length=4", "chunk_size=4"]) == 0
    from rpt_torchrl.train.checkpoint import load_checkpoint

    assert len(load_checkpoint(tmp_path / "again")["demos"]["train"]) == 3  # both rollouts and a demonstration


@pytest.mark.slow
def test_a_policy_collection_resumes_and_refuses_another_policy_or_camera_set(bc_run, tmp_path):
    from rpt_torchrl.cli import main

    demos, run = bc_run
    out = tmp_path / "rollouts"
    base = ["collect", "--task", "pick", "--policy", str(run), "--keep-failures", "--out", str(out), "--quiet",
            "--seed", "2000000"]
    assert main([*base, "--episodes", "1"]) == 0
    assert main([*base, "--episodes", "2"]) == 0  # appends the next id
    meta = json.loads((out / "meta.json").read_text())
    assert [a["episode"] for a in meta["attempts"]] == [0, 1]
    with pytest.raises(DatasetError, match="decay"):
        collect(CollectConfig("pick", 3, keep_failures=True, policy=str(run), seed=2_000_000, decay=0.1), out,
                progress=False)
    assert json.loads((out / "meta.json").read_text()) == meta  # nothing written
    with pytest.raises(ValueError, match=r"^cameras=\('hand',\): policy .* sees \('hand', 'left', 'right'\); leave "
                                         r"--cameras unset"):
        CollectConfig("pick", 1, policy=str(run), cameras="hand")
    with pytest.raises(ValueError, match="image_size=64: policy"):
        CollectConfig("pick", 1, policy=str(run), image_size=64)
