"""The action-chunk actor, freezing, the context transform, execution wrappers and the oracle."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from rpt_torchrl.models import ActionChunkActor, RPTConfig, SensorimotorTransformer, set_trainable
from rpt_torchrl.policy import (
    ExpertChunkOracle,
    SensorimotorContext,
    TemporalEnsembleWrapper,
    batched_policy_env,
    ensemble_weights,
    make_policy,
    policy_env,
)
from rpt_torchrl.train.finetune import bc_loss

CFG = RPTConfig(latent_dim=12, hidden_dim=16, num_heads=2, num_blocks=3, context_length=5)


def context(batch=3, seed=0, steps=5):
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"context": {
        "latent": torch.randn(batch, steps, 3, 12, generator=g), "state": torch.randn(batch, steps, 8, generator=g),
        "action": torch.randn(batch, steps, 8, generator=g), "valid": torch.ones(batch, steps, dtype=torch.bool)}},
        [batch])


class TestActionChunkActor:
    def test_chunk_shape_and_any_batch_dims(self):
        actor = ActionChunkActor(CFG, chunk_size=16)
        assert actor(context())["vla_action", "chunk"].shape == (3, 16, 8)
        td = context(batch=6).reshape(2, 3)
        assert actor(td)["vla_action", "chunk"].shape == (2, 3, 16, 8)

    def test_the_current_action_does_not_leak(self):
        actor = ActionChunkActor(CFG, chunk_size=4).eval()
        a = actor(context())["vla_action", "chunk"]
        td = context()
        td["context", "action"][:, -1] = 1e3
        assert torch.allclose(actor(td)["vla_action", "chunk"], a)
        td["context", "action"][:, -2] += 1.0  # a past action does matter
        assert not torch.allclose(actor(td)["vla_action", "chunk"], a)

    def test_mask_past_hides_those_modalities_at_past_steps_only(self):
        actor = ActionChunkActor(CFG, chunk_size=4, mask_past=("action", "left")).eval()
        a = actor(context())["vla_action", "chunk"]
        td = context()
        td["context", "action"][:, :-1] += 5.0
        td["context", "latent"][:, :-1, 1] += 5.0  # the left camera of the past steps
        assert torch.allclose(actor(td)["vla_action", "chunk"], a, atol=1e-5)
        td["context", "latent"][:, -1, 1] += 1.0  # the current left image is still seen
        assert not torch.allclose(actor(td)["vla_action", "chunk"], a)
        td = context()
        td["context", "state"][:, -2] += 1.0  # so is the past state
        assert not torch.allclose(actor(td)["vla_action", "chunk"], a)

    def test_mask_past_names_are_checked(self):
        with pytest.raises(ValueError, match="mask_past names \\['actions'\\]; the modalities are"):
            ActionChunkActor(CFG, mask_past=("actions",))
        assert ActionChunkActor(CFG, mask_past="action").mask_past == ("action",)

    def test_padding_before_the_episode_start_is_masked(self):
        actor = ActionChunkActor(CFG, chunk_size=4).eval()
        td = context()
        td["context", "valid"][:, :2] = False
        a = actor(td.clone())["vla_action", "chunk"]
        for key in ("latent", "state", "action"):
            td["context", key][:, :2] = torch.randn_like(td["context", key][:, :2]) * 100
        assert torch.allclose(actor(td)["vla_action", "chunk"], a, atol=1e-5)

    def test_output_is_denormalized_to_joint_targets(self):
        net = SensorimotorTransformer(CFG)
        net.set_statistics({"action": {"mean": torch.full((8,), 5.0), "std": torch.full((8,), 1e-3)}})
        actor = ActionChunkActor(net, chunk_size=2)
        torch.nn.init.zeros_(actor.head.weight)
        assert torch.allclose(actor(context())["vla_action", "chunk"], torch.full((3, 2, 8), 5.0))

    @pytest.mark.parametrize("trainable, expected", [
        ("all", None), ("head", set()), (0, set()), (1, {"2"}), (3, {"0", "1", "2"})])
    def test_each_mode_trains_exactly_what_it_names(self, trainable, expected):
        torch.manual_seed(0)
        actor = ActionChunkActor(CFG, chunk_size=4, trainable=trainable)
        names = set(actor.trainable_names)
        if expected is not None:
            blocks = {n.split(".")[3] for n in names if n.startswith("net.trunk.blocks")}
            assert blocks == expected and all(n.startswith(("head.", "net.trunk.")) for n in names)
            assert any(n.startswith("head.") for n in names)
        before = {n: p.detach().clone() for n, p in actor.named_parameters()}
        loss = bc_loss(actor)
        opt = torch.optim.SGD([p for p in actor.parameters() if p.requires_grad], lr=0.1)
        td = context().update({"vla_action": {"chunk": torch.randn(3, 4, 8)}, "action_is_pad": torch.zeros(3, 4, dtype=torch.bool)})
        loss(td)["loss_bc"].backward()
        opt.step()
        changed = {n for n, p in actor.named_parameters() if not torch.equal(p, before[n])}
        # a parameter with zero gradient (e.g. a zero-initialized bias path) may stay put, but nothing frozen moves
        assert changed <= names and changed
        if trainable == "all":
            assert names == {n for n, _ in actor.named_parameters()}

    def test_bad_trainable_is_explained(self):
        with pytest.raises(ValueError, match="trainable"):
            set_trainable(SensorimotorTransformer(CFG), 7)


class TestSensorimotorContext:
    def make(self, **kwargs):
        return policy_env("pick", encoder=None, context_length=4, **kwargs)

    def test_env_specs(self):
        check_env_specs(self.make(seed=0))

    def test_serial_and_parallel_env_specs(self):
        check_env_specs(batched_policy_env("pick", num_envs=2, episodes=2, seed=0, parallel=False, encoder=None,
                                           context_length=4))
        env = batched_policy_env("pick", num_envs=2, episodes=2, seed=0, parallel=True, encoder=None, context_length=4)
        try:
            check_env_specs(env)
        finally:
            env.close()

    def test_window_contents(self):
        env = self.make(seed=0)
        td = env.rollout(6)
        valid = td["next", "context", "valid"]
        assert valid[0].tolist() == [False, False, True, True] and valid[-1].all()
        # at step t+1 the context holds actions t-2, t-1, t and a zero placeholder
        assert torch.equal(td["next", "context", "action"][4, :3], td["action"][2:5])
        assert not td["next", "context", "action"][:, -1].any()
        assert torch.equal(td["next", "context", "state"][4], td["next", "observation", "state"][1:5])
        assert not td["context", "state"][0, :3].any()

    def test_a_reset_starts_a_fresh_window(self):
        env = self.make(seed=0)
        env.rollout(5)
        td = env.reset()
        assert td["context", "valid"].tolist() == [False, False, False, True]

    def test_not_a_replay_buffer_transform(self):
        with pytest.raises(NotImplementedError, match="context_windows"):
            SensorimotorContext(4)(TensorDict({}, []))


class TestExecution:
    def test_multistep_wrapper_replans_on_reset(self):
        calls = []

        class Counting(ActionChunkActor):
            def forward(self, td):
                calls.append(td.shape[0])
                return super().forward(td)

        policy = make_policy(Counting(CFG, chunk_size=4), chunk_size=4)
        td = policy(context(batch=2).set("is_init", torch.tensor([[True], [True]])))
        assert calls == [2] and td["action"].shape == (2, 8)
        td.set("is_init", torch.tensor([[False], [False]]))
        policy(td)  # both envs still have 3 cached actions: no query
        assert calls == [2]
        td.set("is_init", torch.tensor([[False], [True]]))
        policy(td)  # the env that was reset re-plans, the other keeps its chunk
        assert calls == [2, 1]

    def test_ensemble_weights(self):
        valid = torch.tensor([[True, True, False, True], [True, False, False, False]])
        w = ensemble_weights(valid, 0.1)
        assert torch.allclose(w.sum(-1), torch.ones(2)) and (w[~valid] == 0).all()
        assert w[0, 3] > w[0, 1] > w[0, 0]  # older predictions weigh more (ACT)

    def test_one_chunk_ensembles_to_the_plain_chunk(self):
        actor = ActionChunkActor(CFG, chunk_size=4).eval()
        wrapper = TemporalEnsembleWrapper(actor, decay=0.01)
        td = context(batch=2).set("is_init", torch.ones(2, 1, dtype=torch.bool))
        out = wrapper(td)
        assert torch.allclose(out["action"], out["vla_action", "chunk"][:, 0])

    def test_ensemble_averages_overlapping_chunks(self):
        from tensordict.nn import TensorDictModuleBase

        chunks = iter([torch.arange(4.0)[None, :, None].expand(1, 4, 8), 10 + torch.arange(4.0)[None, :, None].expand(1, 4, 8)])

        class Fixed(TensorDictModuleBase):
            in_keys, out_keys = [], [("vla_action", "chunk")]

            def forward(self, td):
                return td.set(("vla_action", "chunk"), next(chunks))

        wrapper = TemporalEnsembleWrapper(Fixed(), decay=0.0)
        assert wrapper(TensorDict({"is_init": torch.ones(1, 1, dtype=torch.bool)}, [1]))["action"][0, 0] == 0.0
        # next step: the old chunk's entry 1 (= 1) and the new chunk's entry 0 (= 10), averaged uniformly
        assert wrapper(TensorDict({"is_init": torch.zeros(1, 1, dtype=torch.bool)}, [1]))["action"][0, 0] == 5.5


@pytest.mark.parametrize("replan", [16, 1])
def test_expert_oracle_reaches_the_expert_success_rate(replan):
    """The execution path (context transform, batched env, MultiStepActorWrapper, the evaluation
    loop) executes chunks faithfully: expert chunks succeed as the expert does (100% on pick)."""
    from rpt_torchrl.evaluate import run_episodes

    env = batched_policy_env("pick", num_envs=2, episodes=4, seed=1_000_000, parallel=False, encoder=None,
                             context_length=4)
    policy = make_policy(ExpertChunkOracle("pick", chunk_size=16, advance=replan), chunk_size=16,
                         replan_interval=replan)
    records, _ = run_episodes(env, policy, episodes=4, cameras=())
    assert [r["episode"] for r in records] == [0, 1, 2, 3]
    assert all(r["success"] for r in records), records
