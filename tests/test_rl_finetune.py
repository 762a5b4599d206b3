"""RL fine-tuning: the residual agent's env, its networks, PPO through the CLI, resume and evaluation."""

import json

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from rpt_torchrl.agents.residual import (
    AGE_KEY,
    BASE_ACTION_KEY,
    BASE_CHUNKS_KEY,
    BASE_FEATURES_KEY,
    BasePolicyTransform,
    ResidualAction,
    residual_actor,
    deciding_steps,
    residual_transforms,
    value_network,
)
from rpt_torchrl.agents.group_advantage import GroupRelativeAdvantage
from rpt_torchrl.agents.rl_finetune import RL_SEED, RLConfig


@pytest.fixture(scope="module")
def bc_run(tmp_path_factory):
    """A tiny scratch chunk actor behaviour-cloned on two 32 px pick demos, with its encoder."""
    from conftest import make_pick_demos

    from rpt_torchrl.cli import main

    demos = make_pick_demos(tmp_path_factory.mktemp("rl"))
    encoded = demos.encode("franka")
    run = demos.root / "bc"
    assert main(["finetune", "--data", str(encoded), "--init", "scratch", "--epochs", "1", "--batch-size", "16",
                 "--out", str(run), "--quiet", "--val-fraction", "0", "--config", "hidden_dim=32", "num_heads=2",
                 "num_blocks=1", "context_length=4", "chunk_size=4"]) == 0
    return run


def _policy_env(bc_run, *, transforms: bool, max_steps: int = 12, hold: int = 1):
    from rpt_torchrl.evaluate import policy_encoder
    from rpt_torchrl.policy import policy_env
    from rpt_torchrl.train.checkpoint import load_checkpoint
    from rpt_torchrl.train.finetune import actor_inputs, load_actor

    actor, payload = load_actor(bc_run)
    vision, loaded, _ = policy_encoder(load_checkpoint(bc_run))
    cameras, context = actor_inputs(payload)
    extra = (lambda: residual_transforms(actor, decay=0.01, bound=0.2, hold=hold)) if transforms else None
    env = policy_env("pick", encoder=vision, context_length=context, cameras=cameras, image_size=32,
                     image_mean=loaded["mean"], image_std=loaded["std"], episode_ids=range(4), seed=1_000_000,
                     max_steps=max_steps, transforms=extra)
    return env, actor


@pytest.mark.slow
def test_the_residual_env_at_zero_correction_is_the_behaviour_cloned_policy(bc_run):
    from rpt_torchrl.policy import make_policy

    env, actor = _policy_env(bc_run, transforms=True)
    check_env_specs(env)
    assert torch.allclose(env.action_spec.space.high, torch.full((8,), 0.2))  # the agent acts in standardized corrections
    env, actor = _policy_env(bc_run, transforms=True)  # fresh layouts: check_env_specs used some
    norm = actor.net.tokenizer.action_norm
    agent = residual_actor(actor.config.hidden_dim, norm.mean, norm.std, hidden=(16,))
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        rl = env.rollout(12, agent)
    plain, _ = _policy_env(bc_run, transforms=False)
    with torch.no_grad():
        bc = plain.rollout(12, make_policy(actor, chunk_size=actor.chunk_size, temporal_ensemble=0.01))
    executed = rl["next", "context", "action"][:, -2]  # what the env ran, as the context recorded it
    torch.testing.assert_close(executed, bc["action"], rtol=0, atol=0)
    torch.testing.assert_close(rl[BASE_ACTION_KEY], bc["action"], rtol=0, atol=0)
    assert rl["action"].abs().max() == 0  # the collected data keeps the agent's own action
    # the reward is success alone; the env's staged reward is kept beside it
    torch.testing.assert_close(rl["next", "reward"], rl["next", "success"].float())
    torch.testing.assert_close(rl["next", "dense_reward"], bc["next", "reward"])
    # a correction moves the executed action by that many demonstration standard deviations
    step = env.reset()
    step["action"] = torch.full((8,), 0.1)
    moved = env.step(step)["next", "context", "action"][-2]
    torch.testing.assert_close(moved, step[BASE_ACTION_KEY] + 0.1 * norm.std)


@pytest.mark.slow
def test_a_held_correction_is_executed_for_hold_steps_and_marks_the_steps_that_decide(bc_run):
    env, actor = _policy_env(bc_run, transforms=True, hold=3)
    check_env_specs(env)
    env, actor = _policy_env(bc_run, transforms=True, hold=3)
    norm = actor.net.tokenizer.action_norm
    agent = residual_actor(actor.config.hidden_dim, norm.mean, norm.std, hidden=(16,))
    with set_exploration_type(ExplorationType.RANDOM):
        rl = env.rollout(7, agent, break_when_any_done=False)
    executed = (rl["next", "context", "action"][:, -2] - rl[BASE_ACTION_KEY]) / norm.std
    assert rl[AGE_KEY].tolist() == list(range(7))
    # steps 0, 3, 6 execute the agent's own (sampled) action; 1-2 and 4-5 repeat theirs
    for t in (0, 3, 6):
        torch.testing.assert_close(executed[t], rl["action"][t])
    for t, held in ((1, 0), (2, 0), (4, 3), (5, 3)):
        torch.testing.assert_close(executed[t], rl["action"][held])
        assert not torch.allclose(rl["action"][t], rl["action"][held])  # the agent's sample there was ignored
    assert deciding_steps(rl, 3).tolist() == [True, False, False, True, False, False, True]
    assert deciding_steps(rl, 1).all()
    with pytest.raises(ValueError, match="hold must be a positive int"):
        ResidualAction(torch.ones(8), hold=0)


@pytest.mark.slow
def test_batched_env_keeps_the_ensemble_of_envs_that_do_not_reset(bc_run):
    """On a batched env (the device path), a partial reset restarts the reset env's ensemble only."""
    from rpt_torchrl.evaluate import policy_encoder
    from rpt_torchrl.policy import batched_policy_env
    from rpt_torchrl.train.checkpoint import load_checkpoint
    from rpt_torchrl.train.finetune import actor_inputs, load_actor

    actor, payload = load_actor(bc_run)
    vision, loaded, _ = policy_encoder(load_checkpoint(bc_run))
    cameras, context = actor_inputs(payload)
    env = batched_policy_env("pick", num_envs=2, episodes=8, seed=1_000_000, parallel=False, device="cpu",
                             encoder=vision, context_length=context, cameras=cameras, image_size=32,
                             image_mean=loaded["mean"], image_std=loaded["std"], max_steps=10,
                             transforms=lambda: residual_transforms(actor, hold=4))
    check_env_specs(env)
    td = env.reset()
    for _ in range(3):
        td["action"] = torch.zeros(2, 8)
        td = env.step(td)["next"]
    before = td.clone()
    td.set("_reset", torch.tensor([[True], [False]]))
    after = env.reset(td)
    assert after[("base", "valid")][0].tolist() == [True] + [False] * 3  # a new episode: one chunk
    assert after[("base", "valid")][1].sum() == 4  # the other goes on with its history
    torch.testing.assert_close(after[BASE_CHUNKS_KEY][1], before[BASE_CHUNKS_KEY][1])
    torch.testing.assert_close(after[BASE_ACTION_KEY][1], before[BASE_ACTION_KEY][1])
    assert after[AGE_KEY].tolist() == [0, 3]  # the held correction restarts with the episode only


def test_networks_start_at_the_base_policy_and_read_their_keys():
    agent = residual_actor(16, torch.zeros(8), torch.ones(8), hidden=(8,))
    critic = value_network(16, torch.zeros(8), torch.ones(8), hidden=(8,))
    assert set(agent.in_keys) >= {BASE_FEATURES_KEY, BASE_ACTION_KEY}
    assert set(critic.in_keys) == {BASE_FEATURES_KEY, BASE_ACTION_KEY}
    td = TensorDict({BASE_FEATURES_KEY: torch.randn(5, 16), BASE_ACTION_KEY: torch.randn(5, 8)}, [5])
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert agent(td.clone())["action"].abs().max() == 0
    with set_exploration_type(ExplorationType.RANDOM):
        sampled = agent(td.clone())["action"]
    assert 0 < sampled.abs().max() <= 0.2


def test_transforms_refuse_what_they_cannot_run():
    with pytest.raises(ValueError, match="bound must be > 0"):
        ResidualAction(torch.ones(8), bound=0)
    from rpt_torchrl.models import ActionChunkActor, RPTConfig

    actor = ActionChunkActor(RPTConfig(latent_dim=8, hidden_dim=16, num_heads=2, num_blocks=1, context_length=2))
    with pytest.raises(NotImplementedError, match="append it to an env"):
        BasePolicyTransform(actor)(TensorDict({}, []))
    transform = ResidualAction(torch.ones(8))
    with pytest.raises(KeyError, match="append BasePolicyTransform before ResidualAction"):
        transform.inv(TensorDict({"action": torch.zeros(8)}, []))


@pytest.mark.parametrize("bad, message", [
    (dict(frames_per_batch=101, workers=2), "multiple of workers"),
    (dict(minibatch_size=2000), "exceeds frames_per_batch"),
    (dict(gamma=1.5), "gamma must be in"),
    (dict(critic_warmup=-1), "critic_warmup must be an int >= 0"),
    (dict(bound=0.0), "bound must be > 0"),
    (dict(advantage="vtrace"), "advantage must be one of"),
    (dict(advantage="group", critic_warmup=1), "has no critic"),
    (dict(advantage="group", group_size=1), "group_size must be an int >= 2"),
    (dict(hold=0), "hold must be a positive int"),
])
def test_config_errors_name_the_field(bad, message):
    with pytest.raises(ValueError, match=message):
        RLConfig(**bad)


def _steps(episodes, successes, dones):
    """A collector batch [1, T] of success-reward steps."""
    shape = (1, len(episodes))
    return TensorDict({"episode": torch.tensor([episodes]),
                       "next": {"reward": torch.tensor([successes], dtype=torch.float32).reshape(*shape, 1),
                                "done": torch.tensor([dones]).reshape(*shape, 1)}}, shape)


def test_group_advantage_waits_for_whole_episodes_and_groups_across_workers_and_batches():
    grouped = GroupRelativeAdvantage(2)
    # worker 0 runs episodes 0 and 2, worker 1 runs 1 and 3; group k is episodes 2k, 2k+1
    first = torch.cat([_steps([0, 0, 2], [0, 1, 0], [False, True, False]),
                       _steps([1, 1, 3], [0, 0, 0], [False, False, False])])
    assert grouped(first) is None and grouped.pending_episodes == 4
    second = torch.cat([_steps([2, 2, 4], [0, 0, 0], [False, True, False]),
                        _steps([1, 3, 3], [0, 0, 0], [True, False, True])])
    out = grouped(second)
    # group 0 (one success, one failure) comes back whole, episode 1 with its steps of both batches;
    # group 1 failed twice: no signal, dropped
    assert out["episode"].tolist() == [0, 0, 1, 1, 1]
    assert torch.allclose(out["advantage"].squeeze(-1), torch.tensor([1, 1, -1, -1, -1]) * 0.5 ** 0.5)
    assert grouped.stats == {"written_groups": 1, "dropped_groups": 1} and grouped.pending_episodes == 1
    with pytest.raises(ValueError, match="group_size must be an int >= 2"):
        GroupRelativeAdvantage(1)
    with pytest.raises(ValueError, match=r"collector batch \[workers, T\]"):
        grouped(_steps([5], [0], [True])[0])


def test_group_advantages_train_the_residual_policy_without_a_critic():
    from torchrl.objectives import ClipPPOLoss

    policy = residual_actor(16, torch.zeros(8), torch.ones(8), hidden=(32,))
    grouped = GroupRelativeAdvantage(2)
    batch = _steps([0, 0, 1, 1], [0, 1, 0, 0], [False, True, False, True])
    batch.update(TensorDict({BASE_FEATURES_KEY: torch.randn(1, 4, 16), BASE_ACTION_KEY: torch.randn(1, 4, 8)},
                            [1, 4]))
    with torch.no_grad(), set_exploration_type(ExplorationType.RANDOM):
        policy(batch)
    trained = grouped(batch)
    loss = ClipPPOLoss(policy, None, critic_coeff=None, normalize_advantage=False)
    terms = loss(trained)
    assert "loss_critic" not in terms.keys() and torch.isfinite(terms["loss_objective"])
    terms["loss_objective"].backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.parameters())


@pytest.mark.slow
def test_rl_finetune_trains_resumes_and_evaluates_through_the_cli(bc_run, tmp_path):
    from rpt_torchrl.cli import main
    from rpt_torchrl.machine import machine_description
    from rpt_torchrl.train.checkpoint import load_checkpoint

    out = tmp_path / "rl"
    args = ["rl-finetune", "--policy", str(bc_run), "--task", "pick", "--out", str(out), "--steps", "120",
            "--frames-per-batch", "40", "--minibatch-size", "20", "--ppo-epochs", "2", "--workers", "1",
            "--max-steps", "15", "--hidden", "16", "--critic-warmup", "1", "--quiet"]
    assert main(args + ["--stop-after", "1"]) == 0
    first = load_checkpoint(out)
    assert first["kind"] == "rl_finetune" and len(first["rl"]["history"]) == 1
    zero_policy = {k: v.clone() for k, v in first["model"]["policy"].items()}
    assert main(args) == 2  # the run exists: --resume continues it
    assert main(args + ["--resume", "--stop-after", "1"]) == 0
    second = load_checkpoint(out)
    # the warm-up iteration trained the critic alone; the next one moved the policy
    assert all(torch.equal(zero_policy[k], v) for k, v in first["model"]["policy"].items())
    assert any(not torch.equal(zero_policy[k], v) for k, v in second["model"]["policy"].items())
    assert main(args + ["--resume"]) == 0
    history = json.loads((out / "progress.json").read_text())
    assert [h["iteration"] for h in history] == [1, 2, 3] and history[-1]["frames"] == 120
    assert [h["critic_only"] for h in history] == [True, False, False]
    assert all(0 <= h["success_rate"] <= 1 for h in history if h["success_rate"] is not None)
    # the policy's drift from behaviour cloning, as each iteration's states saw it: none until the
    # first policy update (after the warm-up iteration), then some, within the bound
    assert [h["correction"] for h in history[:2]] == [0.0, 0.0] and 0 < history[2]["correction"] <= 0.2
    assert all(h["exploration_scale"] > 0 for h in history)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["finished"] and (out / "progress.png").exists()
    assert summary["machine"] == machine_description()  # its steps per second depend on it
    # each start of the collector practised on a fresh block of layouts, recorded
    ranges = summary["seed_ranges"]
    assert [r[0] for r in ranges] == [RL_SEED, RL_SEED + 1_000_000, RL_SEED + 2_000_000]
    # evaluation as for every other arm, refusing the layouts RL practised on and other executors
    assert main(["evaluate", "--policy", str(out), "--task", "pick", "--episodes", "2", "--workers", "1",
                 "--out", str(tmp_path / "ev"), "--quiet"]) == 0
    result = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert result["method"] == "rpt+residual_ppo" and result["temporal_ensemble"] == 0.01
    assert result["base_policy"] == str(bc_run.resolve()) and result["episodes"] == 2
    assert main(["evaluate", "--policy", str(out), "--task", "pick", "--episodes", "2", "--seed", str(RL_SEED),
                 "--out", str(tmp_path / "ev2"), "--quiet"]) == 2
    assert main(["evaluate", "--policy", str(out), "--task", "pick", "--episodes", "2", "--replan-interval", "4",
                 "--out", str(tmp_path / "ev3"), "--quiet"]) == 2


@pytest.mark.slow
def test_rl_finetune_with_group_advantages_runs_groups_of_layouts_through_the_cli(bc_run, tmp_path):
    from rpt_torchrl.cli import main
    from rpt_torchrl.train.checkpoint import load_checkpoint

    out = tmp_path / "grpo"
    assert main(["rl-finetune", "--policy", str(bc_run), "--task", "pick", "--out", str(out), "--steps", "60",
                 "--frames-per-batch", "30", "--minibatch-size", "10", "--workers", "1", "--max-steps", "5",
                 "--hidden", "16", "--advantage", "group", "--group-size", "2", "--hold", "2", "--quiet"]) == 0
    payload = load_checkpoint(out)
    assert set(payload["model"]) == {"policy"}  # no critic
    assert payload["rl"]["config"]["advantage"] == "group" and payload["rl"]["config"]["critic_warmup"] == 0
    assert payload["rl"]["config"]["hold"] == 2
    history = json.loads((out / "progress.json").read_text())
    assert [h["critic_only"] for h in history] == [False, False]
    # 5-step episodes: 6 end per iteration, 3 groups; the tiny actor never succeeds, so every group
    # is dropped (no signal), nothing is trained on and the policy stays the behaviour-cloned one
    assert [h["episodes"] for h in history] == [6, 6]
    assert [h["groups"] for h in history] == [{"written_groups": 0, "dropped_groups": 3},
                                              {"written_groups": 0, "dropped_groups": 6}]
    assert [h["trained_steps"] for h in history] == [0, 0] and [h["loss"] for h in history] == [None, None]
    assert all(h["correction"] == 0.0 for h in history)
    assert main(["evaluate", "--policy", str(out), "--task", "pick", "--episodes", "2", "--workers", "1",
                 "--out", str(tmp_path / "ev"), "--quiet"]) == 0


@pytest.mark.slow
def test_rl_finetune_refuses_a_peer_run_and_a_missing_one(bc_run, tmp_path, capsys):
    from rpt_torchrl.cli import main

    assert main(["rl-finetune", "--policy", str(tmp_path / "nothing"), "--task", "pick", "--out",
                 str(tmp_path / "x"), "--quiet"]) == 2
    assert "does not exist" in capsys.readouterr().err
    peer = tmp_path / "act"
    assert main(["finetune", "--data", str(bc_run.parent / "franka_enc"), "--method", "act", "--epochs", "1",
                 "--batch-size", "16", "--val-fraction", "0", "--out", str(peer), "--quiet"]) == 0
    assert main(["rl-finetune", "--policy", str(peer), "--task", "pick", "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert "builds on an RPT or scratch chunk actor" in capsys.readouterr().err
