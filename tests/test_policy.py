"""The action-chunk actor, freezing, the context transform, execution wrappers and the oracle."""

import functools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import check_env_specs

from rpt_torchrl.keys import ACTION_KEY, EPISODE_KEY, LATENT_KEY, STATE_KEY
from rpt_torchrl.models import (
    ActionChunkActor,
    MaskedSensorimotorModel,
    RPTConfig,
    SensorimotorFeatures,
    SensorimotorTransformer,
    set_trainable,
)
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


CONTEXT_MODULES = [pytest.param(functools.partial(ActionChunkActor, chunk_size=4), id="ActionChunkActor"),
                   pytest.param(SensorimotorFeatures, id="SensorimotorFeatures")]
"""The two modules that read a context window."""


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

    @pytest.mark.parametrize("make", CONTEXT_MODULES)
    def test_valid_is_an_input(self, make):
        module = make(SensorimotorTransformer(CFG)).eval()
        assert module.in_keys[-1] == ("context", "valid")
        td = context()
        td["context", "valid"][:, :2] = False
        td["context", "state"][:, :2] = 1e3  # padding that must not be attended to
        out = module.out_keys[0]
        assert torch.equal(module(td.select(*module.in_keys))[out], module(td.clone())[out])
        no_padding = make(module.net, valid_key=None)
        no_padding.load_state_dict(module.state_dict())
        assert ("context", "valid") not in no_padding.in_keys
        all_valid = context()  # valid_key=None: every step is attended to, as with an all-True mask
        assert torch.allclose(no_padding.eval()(all_valid.exclude(("context", "valid")))[out],
                              module(all_valid)[out], atol=1e-6)

    @pytest.mark.parametrize("make", CONTEXT_MODULES)
    def test_a_missing_input_is_named(self, make):
        module = make(SensorimotorTransformer(CFG))
        with pytest.raises(KeyError, match="reads \\('context', 'state'\\), which the input lacks"):
            module(context().exclude(("context", "state")))
        with pytest.raises(KeyError, match="valid_key=None"):
            module(context().exclude(("context", "valid")))

    @pytest.mark.parametrize("make", CONTEXT_MODULES)
    def test_the_masked_model_gives_its_network(self, make):
        model = MaskedSensorimotorModel(CFG)
        torch.manual_seed(0)
        module = make(model)
        assert module.net is model.net
        torch.manual_seed(0)
        out = module.out_keys[0]
        assert torch.equal(make(model.net).eval()(context())[out], module.eval()(context())[out])
        with pytest.raises(TypeError, match="SensorimotorTransformer, a MaskedSensorimotorModel or an RPTConfig"):
            make(torch.nn.Linear(2, 2))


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

    @pytest.mark.parametrize("where", ["in each env", "on the batched env"])
    def test_online_context_equals_the_offline_windows(self, where):
        """The env's windows over a rollout with resets (episodes of 5 and 7 steps) are
        ``context_windows`` of the same steps: what fine-tuning trains on is what the actor sees."""
        from torchrl.envs import Compose, SerialEnv, TransformedEnv, UnaryTransform

        from rpt_torchrl.envs import make_env
        from rpt_torchrl.train.windows import context_windows

        def fake_latents():  # stand-in camera latents [3, 6] that change every step, without rendering
            return UnaryTransform(in_keys=[STATE_KEY], out_keys=[LATENT_KEY],
                                  fn=lambda s: torch.stack([s, 2 * s, -s], -2)[..., :6])

        def worker(seed, steps):
            env = make_env("pick", from_pixels=False, seed=seed, max_steps=steps)
            return env.append_transform(Compose(fake_latents(), SensorimotorContext(4))) if where == "in each env" else env

        env = SerialEnv(2, [functools.partial(worker, 0, 5), functools.partial(worker, 1, 7)])
        if where == "on the batched env":
            env = TransformedEnv(env, Compose(fake_latents(), SensorimotorContext(4)))
        td = env.rollout(16, break_when_any_done=False)
        starts = td["is_init"].squeeze(-1)
        assert starts[0].nonzero().flatten().tolist() == [0, 5, 10, 15]
        assert starts[1].nonzero().flatten().tolist() == [0, 7, 14]
        for b in range(2):
            steps = td[b]
            data = TensorDict({LATENT_KEY: steps[LATENT_KEY], STATE_KEY: steps[STATE_KEY], ACTION_KEY: steps["action"],
                               EPISODE_KEY: starts[b].long().cumsum(0)}, [16])
            offline = context_windows(data, torch.arange(16), context=4, chunk=1)
            for key in ("latent", "state", "action", "valid"):
                assert torch.equal(steps["context", key], offline["context", key]), (b, key)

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
        td = wrapper(TensorDict({"is_init": torch.ones(1, 1, dtype=torch.bool)}, [1]))
        assert td["action"][0, 0] == 0.0
        # next step: the old chunk's entry 1 (= 1) and the new chunk's entry 0 (= 10), averaged uniformly
        assert wrapper(td.set("is_init", torch.zeros(1, 1, dtype=torch.bool)))["action"][0, 0] == 5.5


class Scripted(TensorDictModuleBase):
    """Writes the chunks it is given, one ``[N, H, A]`` per call."""

    in_keys, out_keys = [], [("vla_action", "chunk")]

    def __init__(self, chunks):
        super().__init__()
        self.chunks = iter(chunks)

    def forward(self, td):
        return td.set(("vla_action", "chunk"), next(self.chunks))


def old_ensemble(chunks, inits, decay):
    """The wrapper as it was (history on the module), for a fixed batch: the reference it must match exactly."""
    history, history_valid, actions = None, None, []
    for chunk, is_init in zip(chunks, inits):
        n, horizon, _ = chunk.shape
        if history is None:
            history = chunk.new_zeros(n, horizon, horizon, chunk.shape[-1])
            history_valid = torch.zeros(n, horizon, dtype=torch.bool)
        history = torch.cat([chunk[:, None], history[:, :-1]], 1)
        valid = torch.cat([torch.ones(n, 1, dtype=torch.bool), history_valid[:, :-1]], 1)
        valid[is_init.reshape(n), 1:] = False
        history_valid = valid
        ages = torch.arange(horizon)
        actions.append((ensemble_weights(valid, decay)[..., None] * history[:, ages, ages]).sum(1))
    return actions


def ensemble_by_definition(chunks, inits, decay):
    """Action t of env b: the mean of the chunks of its episode predicted at t-j (their entry j), weights e^(decay j)."""
    horizon = chunks[0].shape[1]
    actions, start = [], [0] * chunks[0].shape[0]
    for t, is_init in enumerate(inits):
        rows = []
        for b in range(len(start)):
            start[b] = t if is_init[b] else start[b]
            ages = range(min(horizon, t - start[b] + 1))
            weights = torch.tensor([decay * j for j in ages]).exp()
            rows.append(sum(w * chunks[t - j][b, j] for w, j in zip(weights / weights.sum(), ages)))
        actions.append(torch.stack(rows))
    return actions


def run_ensemble(wrapper, inits):
    """Steps the wrapper as an env loop does: what it wrote (but the action) goes on to the next step."""
    td, actions = TensorDict({}, [inits[0].shape[0]]), []
    for is_init in inits:
        td = wrapper(td.set("is_init", is_init))
        actions.append(td["action"])
        td = td.exclude("action")
    return actions, td


class TestTemporalEnsemble:
    def sequence(self, steps=40, batch=3, horizon=5, seed=0):
        g = torch.Generator().manual_seed(seed)
        chunks = [torch.randn(batch, horizon, 8, generator=g) for _ in range(steps)]
        inits = [torch.rand(batch, 1, generator=g) < 0.15 for _ in range(steps)]
        inits[0][:] = True
        inits[7][0], inits[7][1] = True, False  # a partial reset at least
        return chunks, inits

    @pytest.mark.parametrize("decay", [0.0, 0.01, 0.3])
    def test_actions_are_those_of_the_old_wrapper_and_of_the_definition(self, decay):
        chunks, inits = self.sequence()
        actions, _ = run_ensemble(TemporalEnsembleWrapper(Scripted(chunks), decay=decay), inits)
        for new, old, defined in zip(actions, old_ensemble(chunks, inits, decay), ensemble_by_definition(chunks, inits, decay)):
            assert torch.equal(new, old)
            assert torch.allclose(new, defined, atol=1e-6)

    def test_the_history_travels_in_the_tensordict(self):
        chunks, inits = self.sequence()
        other_chunks, other_inits = self.sequence(batch=2, seed=1)
        wrapper = TemporalEnsembleWrapper(Scripted([c for pair in zip(chunks, other_chunks) for c in pair]))
        assert not list(wrapper.buffers())  # nothing is kept on the module
        # one wrapper steps two envs of different batch sizes in turn, as if each had its own
        a, b = TensorDict({}, [3]), TensorDict({}, [2])
        expected_a, expected_b = old_ensemble(chunks, inits, 0.01), old_ensemble(other_chunks, other_inits, 0.01)
        for t in range(len(chunks)):
            a = wrapper(a.set("is_init", inits[t]))
            b = wrapper(b.set("is_init", other_inits[t]))
            assert torch.equal(a["action"], expected_a[t]) and torch.equal(b["action"], expected_b[t])
        assert a["ensemble", "chunks"].shape == (3, 5, 5, 8) and a["ensemble", "valid"].shape == (3, 5)
        assert {("ensemble", "chunks"), ("ensemble", "valid"), "is_init"} <= set(wrapper.in_keys)
        assert {("ensemble", "chunks"), ("ensemble", "valid"), "action"} <= set(wrapper.out_keys)

    def test_a_missing_is_init_is_an_error(self):
        wrapper = TemporalEnsembleWrapper(Scripted([torch.zeros(2, 4, 8)]))
        with pytest.raises(KeyError, match="reads 'is_init'.*InitTracker"):
            wrapper(TensorDict({}, [2]))

    def test_a_lost_history_is_an_error(self):
        wrapper = TemporalEnsembleWrapper(Scripted([torch.zeros(2, 4, 8)] * 2))
        td = wrapper(TensorDict({"is_init": torch.ones(2, 1, dtype=torch.bool)}, [2]))
        with pytest.raises(KeyError, match="reads \\('ensemble', 'chunks'\\).*carry"):
            wrapper(td.exclude("ensemble").set("is_init", torch.tensor([[True], [False]])))

    def test_another_chunk_size_is_an_error(self):
        wrapper = TemporalEnsembleWrapper(Scripted([torch.zeros(2, 4, 8), torch.zeros(2, 3, 8)]))
        td = wrapper(TensorDict({"is_init": torch.ones(2, 1, dtype=torch.bool)}, [2]))
        with pytest.raises(ValueError, match="holds chunks \\(4, 8\\), the actor wrote \\(3, 8\\)"):
            wrapper(td.set("is_init", torch.zeros(2, 1, dtype=torch.bool)))

    def test_runs_in_env_rollout_with_partial_resets(self):
        """``env.rollout`` carries the history (``step_mdp`` keeps the policy's outputs): same as the reference."""
        from torchrl.envs import SerialEnv

        from rpt_torchrl.envs import make_env

        env = SerialEnv(2, [functools.partial(make_env, "pick", from_pixels=False, seed=s, max_steps=n) for s, n in ((0, 4), (1, 6))])
        g = torch.Generator().manual_seed(0)
        chunks = [torch.rand(2, 3, 8, generator=g) * 0.1 for _ in range(12)]
        td = env.rollout(12, TemporalEnsembleWrapper(Scripted(chunks), decay=0.1), break_when_any_done=False)
        inits = list(td["is_init"].unbind(1))
        assert any(bool(i.any() and not i.all()) for i in inits)  # partial resets happened
        for t, old in enumerate(old_ensemble(chunks, inits, 0.1)):
            assert torch.equal(td["action"][:, t], old)


@pytest.mark.parametrize("executor", ["replan 16", "replan 1", "temporal ensemble"])
def test_expert_oracle_reaches_the_expert_success_rate(executor):
    """The execution path (context transform, batched env, MultiStepActorWrapper or TemporalEnsembleWrapper,
    the evaluation loop) executes chunks faithfully: expert chunks succeed as the expert does (100% on pick),
    with episodes ending at different steps in the two envs (partial resets)."""
    from rpt_torchrl.evaluate import run_episodes

    env = batched_policy_env("pick", num_envs=2, episodes=4, seed=1_000_000, parallel=False, encoder=None,
                             context_length=4)
    if executor == "temporal ensemble":
        policy = make_policy(ExpertChunkOracle("pick", chunk_size=16, advance=1), chunk_size=16, temporal_ensemble=0.01)
    else:
        replan = int(executor.split()[-1])
        policy = make_policy(ExpertChunkOracle("pick", chunk_size=16, advance=replan), chunk_size=16,
                             replan_interval=replan)
    seen = []
    policy.register_forward_pre_hook(lambda module, args: seen.append(args[0]["is_init"].reshape(-1).clone()))
    records, _ = run_episodes(env, policy, episodes=4, cameras=())
    assert [r["episode"] for r in records] == [0, 1, 2, 3]
    assert all(r["success"] for r in records), records
    assert any(bool(s.any() and not s.all()) for s in seen)  # one env started an episode while the other went on


def test_an_episode_runs_the_same_whichever_worker_runs_it_and_after_whatever_episodes():
    """What a resumed evaluation relies on: episode ``i``'s outcome and length depend on its seed alone.
    Episodes 1 and 3 of a 4-episode, 2-worker run are run again, alone, by one worker."""
    from rpt_torchrl.evaluate import run_episodes

    def outcomes(episodes, num_envs):
        env = batched_policy_env("pick", num_envs=num_envs, episodes=episodes, seed=1_000_000, parallel=False,
                                 encoder=None, context_length=4)
        policy = make_policy(ExpertChunkOracle("pick", chunk_size=16, advance=4), chunk_size=16, replan_interval=4)
        stored = []
        records, _ = run_episodes(env, policy, episodes=episodes, cameras=(), on_episode=stored.append)
        env.close()
        assert sorted(r["episode"] for r in stored) == [r["episode"] for r in records]
        return {r["episode"]: (r["success"], r["steps"]) for r in records}

    every = outcomes(4, 2)
    assert len({steps for _, steps in every.values()}) > 1  # layouts differ: lengths tell the episodes apart
    assert outcomes([3, 1], 1) == {1: every[1], 3: every[3]}


def test_a_sampling_policy_draws_the_same_noise_for_an_episode_however_the_evaluation_ran():
    """With a noise seed (a sampling policy's evaluation) torch is seeded per call from the episode and
    its step: episode 1 draws the same noise after episode 0 as alone; without one it does not. The
    caller's RNG is left as it was."""
    from rpt_torchrl.evaluate import run_episodes
    from rpt_torchrl.keys import EPISODE_KEY

    def draws(episodes, noise_seed):
        env = batched_policy_env("pick", num_envs=1, episodes=episodes, seed=1_000_000, parallel=False,
                                 encoder=None, context_length=4)
        policy = make_policy(ExpertChunkOracle("pick", chunk_size=16, advance=4), chunk_size=16, replan_interval=4)
        seen = {}
        policy.register_forward_pre_hook(
            lambda module, args: seen.setdefault(int(args[0][EPISODE_KEY].reshape(-1)[0]), []).append(float(torch.rand(()))))
        torch.manual_seed(123)
        run_episodes(env, policy, episodes=episodes, cameras=(), noise_seed=noise_seed)
        env.close()
        return seen

    both, alone = draws([0, 1], 7), draws([1], 7)
    assert both[1] == alone[1] and both[0] != both[1][:len(both[0])]
    assert draws([0, 1], None)[1] != draws([1], None)[1]
    torch.manual_seed(123)  # what draws() seeds before running: the hook's draws are the run's own
    expected = torch.rand(3)
    draws([1], 7)
    assert torch.equal(torch.rand(3), expected)


@pytest.mark.parametrize("interval, context_length", [(8, 3), (4, 1)])
def test_a_frame_schedule_renders_and_encodes_only_the_steps_the_queries_read(interval, context_length):
    """Open-loop chunks under a FrameSchedule: the env renders (and the encoder encodes) only the
    last ``context_length`` observations before each re-plan, and the executed actions, states and
    the latents the queries read are those of rendering every step, across partial resets."""
    from rpt_torchrl.envs.frames import FrameSchedule
    from rpt_torchrl.keys import RENDERED_KEY
    from rpt_torchrl.policy import frame_schedule_for
    from rpt_torchrl.vision import ViTEncoder

    torch.manual_seed(0)
    encoder = ViTEncoder(embed_dim=12, depth=1, num_heads=2, image_size=32, patch_size=16)
    config = RPTConfig(latent_dim=encoder.latent_dim, hidden_dim=16, num_heads=2, num_blocks=1,
                       context_length=context_length, cameras=("hand", "left"), chunk_size=8)
    policy = make_policy(ActionChunkActor(config, chunk_size=8).eval(), chunk_size=8, replan_interval=interval)
    schedule = frame_schedule_for(policy, context_length=context_length)
    assert schedule == FrameSchedule(interval=interval, context=context_length)
    make = functools.partial(batched_policy_env, "pick", num_envs=2, episodes=3, seed=1_000_000, parallel=False,
                             encoder=encoder, context_length=context_length, cameras=("hand", "left"),
                             image_size=32, max_steps=11)
    check_env_specs(make(frame_schedule=schedule))
    rollouts = {}
    for frames in (None, schedule):
        env = make(frame_schedule=frames)
        with torch.no_grad():
            rollouts[frames] = env.rollout(26, policy, break_when_any_done=False)
        env.close()
    every, scheduled = rollouts[None], rollouts[schedule]
    assert every["next", "done"].any() and RENDERED_KEY not in every.keys(True)  # episodes restarted within
    for key in (ACTION_KEY, ("next", *STATE_KEY)):
        assert torch.equal(scheduled[key], every[key]), key
    rendered = scheduled["next", *RENDERED_KEY].squeeze(-1)
    # the observation index within its episode: 0 after a reset, +1 per step
    index = torch.zeros_like(rendered, dtype=torch.long)
    for t in range(1, rendered.shape[1] + 1):
        previous = index[:, t - 2] if t >= 2 else torch.zeros(2, dtype=torch.long)
        index[:, t - 1] = torch.where(every["next", "done"][:, t - 2].squeeze(-1), 1, previous + 1) if t >= 2 \
            else torch.ones(2, dtype=torch.long)
    expected = torch.tensor([[schedule.renders(int(i)) for i in row] for row in index])
    assert torch.equal(rendered, expected)
    assert 0 < rendered.float().mean() < 1
    latents = ("next", *LATENT_KEY)
    assert torch.equal(scheduled[latents][rendered], every[latents][rendered])
    assert not scheduled[latents][~rendered].any()  # unread frames: never encoded
    assert not scheduled["next", "observation", "image", "hand"][~rendered].any()  # ... nor rendered
