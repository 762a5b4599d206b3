"""RPT under TorchRL's TD3+BC: features, transitions, training, and the env policy."""

import torch

from rpt_torchrl.agents import AGENT_OBS_KEY, ObservationFeatures, env_policy, make_td3bc, offline_transitions, train_td3bc
from rpt_torchrl.models import RPTConfig, SensorimotorFeatures
from rpt_torchrl.train import TrainConfig, pretrain
from rpt_torchrl.train.pretrain import load_encoded, load_pretrained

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
