"""RPT under TorchRL's TD3+BC: features, transitions, training, and the env policy."""

import torch

from rpt_torchrl.agents import AGENT_OBS_KEY, ObservationFeatures, env_policy, make_td3bc, offline_transitions, train_td3bc
from rpt_torchrl.models import RPTConfig, SensorimotorFeatures
from rpt_torchrl.train import TrainConfig, pretrain
from rpt_torchrl.data.encoded import load_encoded
from rpt_torchrl.train.pretrain import load_pretrained

CFG = RPTConfig(hidden_dim=32, num_heads=2, num_blocks=2, context_length=4)


def test_td3bc_on_frozen_and_partly_trainable_rpt_features(synthetic_encoded, tmp_path):
    pretrain(synthetic_encoded, tmp_path / "pre", model_config=CFG, progress=False,
             train_config=TrainConfig(epochs=1, batch_size=16, warmup_epochs=0.5))
    data, _ = load_encoded(synthetic_encoded, extra_keys=[("next", "reward")])
    net = load_pretrained(tmp_path / "pre").net
    norm = net.tokenizer.action_norm
    results = {}
    for name, featurize in (("rpt", SensorimotorFeatures(net, out_key=AGENT_OBS_KEY)), ("obs", ObservationFeatures(net))):
        transitions = offline_transitions(data, torch.arange(4), featurize=featurize, action_norm=norm, context=4)
        # 4 episodes of 24 steps, the last step of each left out
        assert transitions.shape == (4 * 23,) and transitions["next", "reward"].shape == (92, 1)
        torch.manual_seed(0)
        actor, _, loss = make_td3bc(transitions[AGENT_OBS_KEY].shape[-1], hidden=32)
        history = train_td3bc(loss, transitions, steps=150, batch_size=32)
        assert history[-1]["bc_loss"] < history[0]["bc_loss"]
        results[name] = transitions[AGENT_OBS_KEY].shape[-1]
        # the env-side policy: context window -> features -> standardized action -> joint targets
        window = {"context": {"latent": data["observation", "latent"][:4][None], "state": data["observation", "state"][:4][None],
                              "action": torch.zeros(1, 4, 8), "valid": torch.ones(1, 4, dtype=torch.bool)}}
        from tensordict import TensorDict

        action = env_policy(featurize, actor, norm)(TensorDict(window, [1]))["action"]
        assert action.shape == (1, 8) and torch.isfinite(action).all()
    assert results == {"rpt": 32, "obs": 3 * 16 + 8}


def test_partially_trainable_features_train_only_the_last_block():
    from rpt_torchrl.models import SensorimotorTransformer

    net = SensorimotorTransformer(CFG.replace(latent_dim=16))
    features = SensorimotorFeatures(net, trainable=1)
    assert features.trainable_names and all(n.startswith(("net.trunk.blocks.1", "net.trunk.norm"))
                                            for n in features.trainable_names)


def _toy_transitions(n=48, obs=6, seed=0):
    from tensordict import TensorDict

    g = torch.Generator().manual_seed(seed)
    return TensorDict({AGENT_OBS_KEY: torch.randn(n, obs, generator=g), "action": torch.randn(n, 8, generator=g).clamp(-2, 2),
                       ("next", *AGENT_OBS_KEY): torch.randn(n, obs, generator=g),
                       ("next", "reward"): torch.randn(n, 1, generator=g),
                       ("next", "done"): torch.zeros(n, 1, dtype=torch.bool),
                       ("next", "terminated"): torch.zeros(n, 1, dtype=torch.bool)}, [n])


def test_the_actor_is_an_mlp_squashed_by_torchrls_tanh_module():
    from torchrl.modules import TanhModule

    torch.manual_seed(0)
    actor, _, _ = make_td3bc(6, hidden=16, bound=5.0)
    assert isinstance(actor[-1], TanhModule)
    x = torch.randn(32, 6) * 3
    out = actor(_toy_transitions(32).set(AGENT_OBS_KEY, x))["action"]
    # TanhModule maps tanh to [low, high] as low + (high - low) (t + 1) / 2: bound * tanh up to float rounding
    torch.testing.assert_close(out, 5.0 * torch.tanh(actor[0].module(x)), atol=1e-6, rtol=0)
    assert out.abs().max() <= 5.0


def test_td3bc_trains_through_the_shared_loop_as_the_hand_written_one(monkeypatch):
    """The shared loop's two updates (critic every step, actor + target update every ``policy_delay``)
    reproduce TD3+BC's own loop bit for bit."""
    from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
    from torchrl.objectives import SoftUpdate

    from rpt_torchrl.train.loop import Trainer

    transitions = _toy_transitions()

    def reference(steps=30, batch_size=16, lr=3e-4, policy_delay=2, tau=0.005):
        torch.manual_seed(0)
        _, _, loss = make_td3bc(6, hidden=16)
        buffer = TensorDictReplayBuffer(storage=LazyTensorStorage(transitions.shape[0]), batch_size=batch_size)
        buffer.extend(transitions)
        updater = SoftUpdate(loss, tau=tau)
        # the fused kernel, as the shared loop's make_optimizer takes on a CPU
        actor_opt = torch.optim.Adam(loss.actor_network_params.flatten_keys().values(), lr=lr, fused=True)
        critic_opt = torch.optim.Adam(loss.qvalue_network_params.flatten_keys().values(), lr=lr, fused=True)
        for step in range(steps):
            out = loss(buffer.sample())
            critic_opt.zero_grad()
            out["loss_qvalue"].backward()
            critic_opt.step()
            if step % policy_delay == 0:
                out = loss(buffer.sample())
                actor_opt.zero_grad()
                out["loss_actor"].backward()
                actor_opt.step()
                updater.step()
        return out["loss_qvalue"].item(), out["loss_actor"].item(), loss.actor_network_params.clone()

    steps = []
    original = Trainer.train_step
    monkeypatch.setattr(Trainer, "train_step", lambda self: (steps.append(self.step), original(self))[1])
    torch.manual_seed(0)
    _, _, loss = make_td3bc(6, hidden=16)
    history = train_td3bc(loss, transitions, steps=30, batch_size=16)
    assert steps == list(range(30)) and [h["step"] for h in history] == [0, 29]
    q, a, params = reference()
    assert (history[-1]["loss_qvalue"], history[-1]["loss_actor"]) == (q, a)
    assert (loss.actor_network_params == params).all()
