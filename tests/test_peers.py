"""RPT's peers (TorchRL's ACT and diffusion policy on RPT's inputs): contracts, losses, execution."""

import dataclasses
import math
import functools

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import set_interaction_type
from torchrl.data import Unbounded
from torchrl.envs import SerialEnv, Transform
from torchrl.envs.utils import check_env_specs

from rpt_torchrl.keys import ACTION_IS_PAD_KEY, CHUNK_KEY, CONTEXT_LATENT_KEY, CONTEXT_STATE_KEY, LATENT_KEY, STATE_KEY
from rpt_torchrl.models.normalization import flat_statistics
from rpt_torchrl.peers import (
    ACTChunkLoss,
    ACTConfig,
    DiffusionChunkLoss,
    DiffusionConfig,
    PeerInputs,
    build_peer,
    hold_last_valid,
    peer_from_record,
    peer_record,
)
from rpt_torchrl.peers.diffusion import reverse_chain, sampled_steps
from rpt_torchrl.policy import SensorimotorContext, make_policy
from rpt_torchrl.train.windows import context_windows

D, CAMS, H, T = 6, 3, 4, 2
METHODS = ("act", "diffusion")
CONFIGS = {
    "act": ACTConfig(hidden_dim=32, nheads=2, num_encoder_layers=1, num_decoder_layers=1, dropout=0.0),
    "diffusion": DiffusionConfig(num_steps=20, beta_end=0.5, hidden_dim=64, num_blocks=2),
}


def trajectories(episodes=4, length=12, seed=0) -> TensorDict:
    """Encoded-dataset rows: smooth states, actions leading them by a step, latents a fixed image of the state."""
    g = torch.Generator().manual_seed(seed)
    t = torch.arange(length + 1, dtype=torch.float32)[None, :, None]
    traj = torch.sin((0.1 + 0.2 * torch.rand(episodes, 1, 8, generator=g)) * t
                     + 6.28 * torch.rand(episodes, 1, 8, generator=g))
    state, action = traj[:, :-1], 0.5 + 2.0 * traj[:, 1:]  # actions off zero mean / unit std
    latent = torch.einsum("els,csd->elcd", state, torch.randn(CAMS, 8, D, generator=g))
    n = episodes * length
    return TensorDict({"observation": {"state": state.reshape(n, 8), "latent": latent.reshape(n, CAMS, D)},
                       "action": action.reshape(n, 8), "episode": torch.arange(episodes).repeat_interleave(length)},
                      [n])


DATA = trajectories()
STATS = {"latent": flat_statistics(DATA["observation", "latent"]),
         "state": flat_statistics(DATA["observation", "state"]), "action": flat_statistics(DATA["action"])}


def batch(rows=None) -> TensorDict:
    """A fine-tuning batch exactly as finetune builds it (targets at every step, the last ones padded)."""
    rows = torch.arange(DATA.shape[0]) if rows is None else rows
    return context_windows(DATA, rows, context=T, chunk=H)


def peer(method, *, statistics=STATS, **kwargs):
    return build_peer(method, latent_dim=D, n_cams=CAMS, chunk_size=H, statistics=statistics,
                      config=CONFIGS[method], **kwargs)


def seeded(fn, *args, seed=0):
    torch.manual_seed(seed)
    return fn(*args)


# -- configs and factory ----------------------------------------------------------------------------------
class TestConfigs:
    @pytest.mark.parametrize("fields, match", [
        ({"hidden_dim": 30, "nheads": 4}, "divisible"), ({"hidden_dim": 9, "nheads": 3}, "even"),
        ({"kl_weight": -1.0}, "kl_weight"), ({"dropout": 1.0}, "dropout"), ({"num_decoder_layers": 0}, "num_decoder"),
        ({"latent_dim": 2.5}, "latent_dim")])
    def test_act_config_is_validated(self, fields, match):
        with pytest.raises(ValueError, match=match):
            ACTConfig(**fields)

    @pytest.mark.parametrize("fields, match", [
        ({"num_steps": 0}, "num_steps"), ({"beta_start": 0.0}, "beta_start"), ({"beta_end": 1.0}, "beta_end"),
        ({"time_embed_dim": 7}, "even"), ({"dropout": -0.1}, "dropout")])
    def test_diffusion_config_is_validated(self, fields, match):
        with pytest.raises(ValueError, match=match):
            DiffusionConfig(**fields)

    @pytest.mark.parametrize("cls", [ACTConfig, DiffusionConfig])
    def test_dict_round_trip_and_unknown_fields(self, cls):
        assert cls.from_dict(cls().to_dict()) == cls()
        with pytest.raises(ValueError, match="unknown"):
            cls.from_dict({"num_layers": 3})

    def test_act_defaults_are_acts_kl_weight(self):
        actor, loss = build_peer("act", latent_dim=D, n_cams=CAMS, statistics=STATS)
        assert ACTConfig().kl_weight == 10.0 and loss.kl_weight == 10.0 and actor.chunk_size == 16

    def test_factory_rejects_a_config_of_the_other_method(self):
        with pytest.raises(TypeError, match="ACTConfig"):
            build_peer("act", latent_dim=D, n_cams=CAMS, statistics=STATS, config=DiffusionConfig())

    def test_statistics_must_be_complete(self):
        with pytest.raises(ValueError, match="missing \\['action'\\]"):
            peer("act", statistics={k: STATS[k] for k in ("latent", "state")})


# -- the input adapter ------------------------------------------------------------------------------------
class TestInputs:
    def test_standardized_flat_current_step(self):
        inputs = PeerInputs(latent_dim=D, n_cams=CAMS)
        inputs.set_statistics(STATS)
        latent, state = torch.randn(2, T, CAMS, D), torch.randn(2, T, 8)
        out = inputs(latent, state)
        expected_latent = ((latent[:, -1] - STATS["latent"]["mean"]) / STATS["latent"]["std"]).flatten(-2)
        expected_state = (state[:, -1] - STATS["state"]["mean"]) / STATS["state"]["std"]
        torch.testing.assert_close(out, torch.cat([expected_latent, expected_state], -1))

    def test_shapes_are_checked(self):
        inputs = PeerInputs(latent_dim=D, n_cams=CAMS)
        with pytest.raises(ValueError, match="latent window"):
            inputs(torch.randn(2, T, CAMS + 1, D), torch.randn(2, T, 8))
        with pytest.raises(ValueError, match="batch dimensions"):
            inputs(torch.randn(2, T, CAMS, D), torch.randn(3, T, 8))

    def test_hold_last_valid(self):
        chunk = torch.arange(8.0).view(2, 4, 1)
        pad = torch.tensor([[False, False, True, True], [False, False, False, False]])
        assert hold_last_valid(chunk, pad).flatten().tolist() == [0, 1, 1, 1, 4, 5, 6, 7]


# -- actors -----------------------------------------------------------------------------------------------
def context(batch_dims=(3,), seed=0) -> TensorDict:
    g = torch.Generator().manual_seed(seed)
    return TensorDict({"context": {
        "latent": torch.randn(*batch_dims, T, CAMS, D, generator=g),
        "state": torch.randn(*batch_dims, T, 8, generator=g), "action": torch.randn(*batch_dims, T, 8, generator=g),
        "valid": torch.ones(*batch_dims, T, dtype=torch.bool)},
        "is_init": torch.ones(*batch_dims, 1, dtype=torch.bool)}, list(batch_dims))


@pytest.mark.parametrize("method", METHODS)
class TestActor:
    def test_chunk_shape_for_any_batch_dims(self, method):
        actor, _ = peer(method)
        assert actor.eval()(context((2, 3)))[CHUNK_KEY].shape == (2, 3, H, 8)
        assert actor.in_keys == [CONTEXT_LATENT_KEY, CONTEXT_STATE_KEY] and actor.out_keys == [CHUNK_KEY]

    def test_in_keys_are_all_it_reads(self, method):
        actor, _ = peer(method)
        actor.eval()
        td = context()
        full = seeded(actor, td.clone())[CHUNK_KEY]
        assert torch.equal(seeded(actor, td.select(*actor.in_keys))[CHUNK_KEY], full)
        with pytest.raises(KeyError) as error:
            actor(td.exclude(CONTEXT_STATE_KEY))
        assert "reads ('context', 'state')" in error.value.args[0]  # args[0]: str() of a KeyError escapes quotes

    def test_reads_the_current_step_only(self, method):
        actor, _ = peer(method)
        actor.eval()
        td = context()
        past = td.clone()
        for key in (CONTEXT_LATENT_KEY, CONTEXT_STATE_KEY):
            past[key][:, :-1] = 100.0
        assert torch.equal(seeded(actor, td)[CHUNK_KEY], seeded(actor, past)[CHUNK_KEY])
        # RPT's context windows of any length T work: the peers read their last step
        longer = context()
        longer.set(CONTEXT_LATENT_KEY, torch.cat([torch.zeros(3, 5, CAMS, D), td[CONTEXT_LATENT_KEY]], 1))
        longer.set(CONTEXT_STATE_KEY, torch.cat([torch.zeros(3, 5, 8), td[CONTEXT_STATE_KEY]], 1))
        assert torch.equal(seeded(actor, longer.select(*actor.in_keys))[CHUNK_KEY], seeded(actor, td)[CHUNK_KEY])

    def test_output_is_denormalized_to_joint_targets(self, method):
        actor, _ = peer(method)
        if method == "act":
            torch.nn.init.zeros_(actor.net.model.action_head.weight)
            torch.nn.init.zeros_(actor.net.model.action_head.bias)
        else:  # ε = 0 from a zero start: the deterministic reverse chain stays at 0
            torch.nn.init.zeros_(actor.net.diffusion.module.score_network.out[-1].weight)
            torch.nn.init.zeros_(actor.net.diffusion.module.score_network.out[-1].bias)
        with set_interaction_type("deterministic"):
            chunk = actor.eval()(context())[CHUNK_KEY]
        torch.testing.assert_close(chunk, STATS["action"]["mean"].expand(3, H, 8))
        assert not torch.allclose(STATS["action"]["mean"], torch.zeros(8))

    def test_state_dict_round_trip_carries_the_statistics(self, method):
        actor, _ = peer(method)
        actor.eval()
        again = peer_from_record(peer_record(actor)).eval()
        assert not again.net.inputs.statistics_set
        again.load_state_dict(actor.state_dict())
        assert again.net.inputs.statistics_set
        torch.testing.assert_close(again.net.inputs.action_norm.std, STATS["action"]["std"])
        td = context()
        assert torch.equal(seeded(again, td.clone())[CHUNK_KEY], seeded(actor, td.clone())[CHUNK_KEY])


    def test_partial_replan_queries_only_the_reset_envs(self, method):
        actor, _ = peer(method)
        policy = make_policy(actor.eval(), chunk_size=H)
        td = seeded(policy, context((2,)))
        first = td[CHUNK_KEY].clone()
        td.set("is_init", torch.tensor([[False], [True]]))
        td = seeded(policy, td, seed=1)
        assert torch.equal(td[CHUNK_KEY][0], first[0]) and td["action"].shape == (2, 8)
        assert torch.equal(td["action"][0], first[0, 1])  # env 0 goes on with its chunk


class TestDiffusionNoise:
    def test_deterministic_given_the_global_rng(self):
        actor, _ = peer("diffusion")
        td = context()
        a, b = seeded(actor, td.clone(), seed=1)[CHUNK_KEY], seeded(actor, td.clone(), seed=1)[CHUNK_KEY]
        c = seeded(actor, td.clone(), seed=2)[CHUNK_KEY]
        assert torch.equal(a, b) and not torch.equal(a, c)

    def test_deterministic_interaction_draws_no_noise(self):
        actor, _ = peer("diffusion")
        with set_interaction_type("deterministic"):
            a = seeded(actor, context(), seed=1)[CHUNK_KEY]
            b = seeded(actor, context(), seed=2)[CHUNK_KEY]
        assert torch.equal(a, b)



class PointOracle(torch.nn.Module):
    """The exact ε of a data distribution that is one point: ``(x_t - sqrt(ᾱ_t) x*) / sqrt(1 - ᾱ_t)``."""

    def __init__(self, alpha_bar, target, bias=0.0):
        super().__init__()
        self.alpha_bar, self.target, self.bias = alpha_bar, target, bias

    def forward(self, x):
        noisy, t = x[..., : self.target.numel()], x[..., -1].long()
        a = self.alpha_bar[t].unsqueeze(-1)
        return (noisy - a.sqrt() * self.target) / (1 - a).sqrt() + self.bias


class TestReverseChain:
    """Our sampler on TorchRL's schedule: DDIM / DDPM steps with the clean estimate clipped."""

    ALPHA_BAR = torch.cumprod(1 - torch.linspace(1e-3, 0.2, 100), 0)
    TARGET = torch.tensor([0.5, -1.0, 2.0])

    @pytest.mark.parametrize("steps, eta", [(100, 1.0), (100, 0.0), (10, 0.0), (10, 0.5), (1, 0.0)])
    def test_an_exact_score_recovers_the_point(self, steps, eta):
        torch.manual_seed(0)
        x = reverse_chain(PointOracle(self.ALPHA_BAR, self.TARGET), self.ALPHA_BAR, torch.zeros(64, 1),
                          sample_dim=3, inference_steps=steps, eta=eta, clip_sample=4.0)
        torch.testing.assert_close(x, self.TARGET.expand(64, 3), atol=1e-4, rtol=0)

    def test_clipping_bounds_a_wrong_score(self):
        """A score that points 50 units away: unclipped the sample follows it, clipped it stays in bounds."""
        oracle = PointOracle(self.ALPHA_BAR, torch.full((3,), 50.0))
        free = reverse_chain(oracle, self.ALPHA_BAR, torch.zeros(8, 1), sample_dim=3, inference_steps=10)
        clipped = reverse_chain(oracle, self.ALPHA_BAR, torch.zeros(8, 1), sample_dim=3, inference_steps=10,
                                clip_sample=3.0)
        assert free.min() > 45 and clipped.abs().max() <= 3.0

    def test_ddpm_step_matches_torchrls_chain_in_the_mean(self):
        """Every step with eta=1 is DDPM's posterior: same mean as DiffusionActor's chain over many samples."""
        from torchrl.modules import DiffusionActor

        oracle = PointOracle(self.ALPHA_BAR, self.TARGET, bias=0.3)  # a biased score: the chains' own answer
        actor = DiffusionActor(action_dim=3, score_network=oracle, num_steps=100, beta_start=1e-3, beta_end=0.2)
        torch.manual_seed(0)
        theirs = actor(TensorDict({"observation": torch.zeros(4000, 1)}, [4000]))["action"].mean(0)
        ours = reverse_chain(oracle, actor.module.alphas_cumprod, torch.zeros(4000, 1), sample_dim=3,
                             inference_steps=100, eta=1.0).mean(0)
        torch.testing.assert_close(ours, theirs, atol=0.02, rtol=0)

    def test_steps_visited_are_evenly_spaced_down_to_zero(self):
        assert sampled_steps(100, 10) == [90, 80, 70, 60, 50, 40, 30, 20, 10, 0]
        assert sampled_steps(100, 100) == list(range(99, -1, -1))

    def test_a_short_chain_does_not_start_where_the_squared_cosine_signal_is_gone(self):
        from rpt_torchrl.peers.diffusion import squared_cosine_betas

        alpha_bar = torch.cumprod(1 - squared_cosine_betas(100), 0)
        assert alpha_bar[-1] < 1e-6  # the capped last step
        assert alpha_bar[sampled_steps(100, 10)[0]] > 1e-2  # the first clean estimate divides by sqrt of this

    def test_squared_cosine_with_torchrls_ddpm_step_is_refused(self):
        with pytest.raises(ValueError, match="set sampler=ddim"):
            DiffusionConfig(schedule="squaredcos", sampler="ddpm")

    @pytest.mark.parametrize("fields, match", [
        ({"inference_steps": 0}, "inference_steps"), ({"inference_steps": 101}, "inference_steps"),
        ({"eta": 1.5}, "eta"), ({"clip_sample": 0.0}, "clip_sample"), ({"sampler": "dpm"}, "sampler")])
    def test_sampler_fields_are_validated(self, fields, match):
        with pytest.raises(ValueError, match=match):
            DiffusionConfig(**fields)

    def test_a_record_from_before_the_sampler_reads_as_torchrls_chain(self):
        old = {k: v for k, v in DiffusionConfig().to_dict().items()
               if k not in ("sampler", "inference_steps", "eta", "clip_sample", "schedule")}
        config = DiffusionConfig.from_dict(old)
        assert (config.sampler, config.schedule) == ("ddpm", "linear")
        assert DiffusionConfig.from_dict(DiffusionConfig().to_dict()) == DiffusionConfig()  # today's record: as written
        assert (DiffusionConfig().sampler, DiffusionConfig().schedule) == ("ddim", "squaredcos")

    def test_the_squared_cosine_schedule_is_what_the_chain_and_the_loss_read(self):
        from rpt_torchrl.peers.diffusion import DiffusionChunkNet, squared_cosine_betas

        config = DiffusionConfig(schedule="squaredcos", sampler="ddim", hidden_dim=16, num_blocks=1)
        ddpm = DiffusionChunkNet(config, latent_dim=4, n_cams=3, chunk_size=5).diffusion.module
        betas = squared_cosine_betas(config.num_steps)
        torch.testing.assert_close(ddpm.betas, betas.float())
        torch.testing.assert_close(ddpm.alphas_cumprod, torch.cumprod(1 - betas, 0).float())
        # ᾱ(t) = f(t) / f(0), f = cos² of the offset normalized step: the definition at the middle step
        f = [math.cos((u + 0.008) / 1.008 * math.pi / 2) ** 2 for u in (0.0, 0.5)]
        middle = f[1] / f[0]
        assert abs(float(torch.prod(1 - betas[:50])) - middle) < 1e-9
        assert config.terminal_alpha_bar < 1e-6 and DiffusionConfig(schedule="linear").terminal_alpha_bar > 1e-6
        # DiffusionBCLoss noises through add_noise: x_t = sqrt(ᾱ_t) x_0 + sqrt(1 - ᾱ_t) ε, with these ᾱ
        clean, t = torch.ones(3, 40), torch.tensor([0, 50, 99])
        noisy, noise = ddpm.add_noise(clean, t)
        alpha_bar = ddpm.alphas_cumprod[t].unsqueeze(-1)
        torch.testing.assert_close(noisy, alpha_bar.sqrt() * clean + (1 - alpha_bar).sqrt() * noise)

    def test_the_schedule_is_validated(self):
        with pytest.raises(ValueError, match="schedule='cosine'"):
            DiffusionConfig(schedule="cosine")

    @pytest.mark.parametrize("sampler", ["ddpm", "ddim"])
    def test_the_actor_runs_the_configured_sampler(self, sampler):
        actor, _ = peer("diffusion")
        linear = {"schedule": "linear"} if sampler == "ddpm" else {}  # TorchRL's chain runs the linear schedule only
        actor.net.config = dataclasses.replace(actor.net.config, sampler=sampler, inference_steps=5, **linear)
        calls = []
        score = actor.net.diffusion.module.score_network
        handle = score.register_forward_hook(lambda *_: calls.append(1))
        try:
            with set_interaction_type("deterministic"):
                actor.eval()(context())
        finally:
            handle.remove()
        assert len(calls) == {"ddpm": actor.net.config.num_steps, "ddim": 5}[sampler]

# -- losses -----------------------------------------------------------------------------------------------
LOSS_KEY = {"act": "loss_act", "diffusion": "loss_diffusion_bc"}


@pytest.mark.parametrize("method", METHODS)
class TestLoss:
    def test_types_and_keys(self, method):
        _, loss = peer(method)
        assert isinstance(loss, {"act": ACTChunkLoss, "diffusion": DiffusionChunkLoss}[method])
        assert loss.in_keys == [CONTEXT_LATENT_KEY, CONTEXT_STATE_KEY, CHUNK_KEY, ACTION_IS_PAD_KEY]

    def test_does_not_modify_its_input_and_reads_only_its_in_keys(self, method):
        _, loss = peer(method)
        td = batch()
        before = td.clone()
        out = seeded(loss, td)
        assert set(td.keys(True, True)) == set(before.keys(True, True)) and (td == before).all()
        assert torch.equal(seeded(loss, td.select(*loss.in_keys))[LOSS_KEY[method]], out[LOSS_KEY[method]])

    def test_train_and_eval_reach_the_actor(self, method):
        actor, loss = peer(method)
        loss.eval()
        assert not actor.training and not any(m.training for m in actor.modules())
        loss.train()
        assert all(m.training for m in actor.modules())

    def test_loss_entries_sum_to_the_objective(self, method):
        _, loss = peer(method)
        out = seeded(loss, batch())
        losses = [k for k in out.keys() if k.startswith("loss_")]
        assert losses == [LOSS_KEY[method]] and out[losses[0]].requires_grad and out[losses[0]].ndim == 0
        if method == "act":
            torch.testing.assert_close(out["loss_act"], out["reconstruction"] + loss.kl_weight * out["kl"])

    def test_padded_steps_do_not_count(self, method):
        _, loss = peer(method)
        td = batch()
        pad = td[ACTION_IS_PAD_KEY]
        assert pad.any() and not pad.all()
        garbage = td.clone()
        garbage[CHUNK_KEY][pad] = 1e3
        reference = seeded(loss, td)[LOSS_KEY[method]]
        torch.testing.assert_close(seeded(loss, garbage)[LOSS_KEY[method]], reference)
        # the mask is what hides them: marked valid, the garbage counts
        garbage.set(ACTION_IS_PAD_KEY, torch.zeros_like(pad))
        assert not torch.allclose(seeded(loss, garbage)[LOSS_KEY[method]], reference, rtol=1e-3)

    def test_targets_are_standardized_with_the_action_statistics(self, method):
        """Absolute targets in other units, with statistics in the same units: the same loss."""
        actor, loss = peer(method)
        td = batch()
        scaled_actor = peer_from_record(peer_record(actor))
        scaled_actor.load_state_dict(actor.state_dict())
        scaled_actor.net.inputs.set_statistics(dict(STATS, action={"mean": 3.0 * STATS["action"]["mean"] - 1.0,
                                                                   "std": 3.0 * STATS["action"]["std"]}))
        scaled_loss = type(loss)(scaled_actor)
        scaled = td.clone().set(CHUNK_KEY, 3.0 * td[CHUNK_KEY] - 1.0)
        torch.testing.assert_close(seeded(scaled_loss, scaled)[LOSS_KEY[method]], seeded(loss, td)[LOSS_KEY[method]])

    def test_overfits_a_small_batch(self, method, one_thread):
        torch.manual_seed(0)
        actor, loss = peer(method)
        td = batch(torch.arange(0, DATA.shape[0], 3))  # 16 samples, some padded
        probe = torch.cat([td] * 8)  # the same samples under more draws of z / (t, ε): a steadier measure
        key = "reconstruction" if method == "act" else "loss_diffusion_bc"  # ACT: the KL alone collapses at once
        with torch.no_grad():
            before = float(seeded(loss, probe, seed=123)[key])
        optim = torch.optim.Adam(actor.parameters(), lr=3e-3)  # the actor's parameters: the loss shares them
        for _ in range(200):
            optim.zero_grad()
            sum(v for k, v in loss(td).items() if k.startswith("loss_")).backward()
            optim.step()
        with torch.no_grad():
            after = float(seeded(loss, probe, seed=123)[key])
        assert after < 0.3 * before, (before, after)


@pytest.fixture
def one_thread():
    """Tiny models train faster on one thread than on two contended ones (the CI machine has 2 cores)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


# -- execution in a batched env -----------------------------------------------------------------------------
class StateLatent(Transform):
    """A stand-in for the frozen encoder: ``("observation", "latent")`` ``[CAMS, D]`` = a fixed image of the state."""

    def __init__(self):
        super().__init__(in_keys=[STATE_KEY], out_keys=[LATENT_KEY])
        self.register_buffer("proj", torch.randn(8, CAMS * D, generator=torch.Generator().manual_seed(0)))

    def _apply_transform(self, state):
        return torch.tanh(state @ self.proj).unflatten(-1, (CAMS, D))

    def _reset(self, tensordict, tensordict_reset):
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec):
        observation_spec[LATENT_KEY] = Unbounded(shape=(*observation_spec.shape, CAMS, D), dtype=torch.float32,
                                                 device=observation_spec.device)
        return observation_spec


def latent_env(seed):
    """``policy_env``'s pipeline with the stand-in encoder: make_env + latents + SensorimotorContext."""
    from rpt_torchrl.envs import make_env

    env = make_env("pick", from_pixels=False, seed=seed)
    env.append_transform(StateLatent())
    env.append_transform(SensorimotorContext(T))
    return env


@pytest.fixture(scope="module")
def env():
    env = SerialEnv(2, [functools.partial(latent_env, s) for s in (0, 1)])
    yield env
    env.close()


def test_latent_env_specs(env):
    check_env_specs(env)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("ensemble", [None, 0.01])
def test_runs_under_the_executors_in_a_batched_env(env, method, ensemble):
    actor, _ = peer(method)
    policy = make_policy(actor.eval(), chunk_size=H, temporal_ensemble=ensemble)
    torch.manual_seed(0)
    with torch.no_grad():
        rollout = env.rollout(H + 2, policy, break_when_any_done=False)
    assert rollout["action"].shape == (2, H + 2, 8) and rollout[CHUNK_KEY].shape == (2, H + 2, H, 8)
    assert torch.isfinite(rollout["action"]).all()
    if ensemble is None:  # open loop: the first chunk's actions, in order, then a new chunk
        first = rollout[CHUNK_KEY][:, 0]
        torch.testing.assert_close(rollout["action"][:, :H], first)
        assert not torch.equal(rollout[CHUNK_KEY][:, H], first)
    else:  # the first step executes the fresh chunk's first action
        torch.testing.assert_close(rollout["action"][:, 0], rollout[CHUNK_KEY][:, 0, 0])
