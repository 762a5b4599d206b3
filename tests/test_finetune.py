"""Fine-tuning windows, the BC run, and evaluation end to end."""

import json

import pytest
import torch
from tensordict import TensorDict

from rpt_torchrl.models import RPTConfig
from rpt_torchrl.train import TrainConfig, load_checkpoint, pretrain
from rpt_torchrl.train.finetune import finetune, load_actor
from rpt_torchrl.train.windows import context_windows

TINY = RPTConfig(hidden_dim=32, num_heads=2, num_blocks=2, context_length=4, chunk_size=3)


def train_config(**changes):
    fields = dict(epochs=2, batch_size=16, warmup_epochs=0.5, val_fraction=0.2)
    return TrainConfig(**(fields | changes))


def test_context_windows_pad_like_the_env():
    n = 8  # episodes of 5 and 3 steps; every entry is its row number
    rows = torch.arange(n).float()
    data = TensorDict({"observation": {"latent": rows.view(n, 1, 1).expand(n, 3, 2).clone(),
                                       "state": rows[:, None].expand(n, 8).clone()},
                       "action": rows[:, None].expand(n, 8).clone(), "episode": torch.tensor([0] * 5 + [1] * 3)}, [n])
    w = context_windows(data, torch.tensor([0, 3, 6]), context=3, chunk=3)
    assert w["context", "valid"].tolist() == [[False, False, True], [True, True, True], [False, True, True]]
    assert w["context", "state"][..., 0].tolist() == [[0, 0, 0], [1, 2, 3], [0, 5, 6]]
    assert w["context", "action"][..., 0].tolist() == [[0, 0, 0], [1, 2, 0], [0, 5, 0]]  # own action: placeholder
    assert w["vla_action", "chunk"][..., 0].tolist() == [[0, 1, 2], [3, 4, 4], [6, 7, 7]]
    assert w["action_is_pad"].tolist() == [[False] * 3, [False, False, True], [False, False, True]]


@pytest.fixture(scope="module")
def pretrained(synthetic_encoded, tmp_path_factory):
    run = tmp_path_factory.mktemp("ft") / "pretrain"
    pretrain(synthetic_encoded, run, model_config=TINY, train_config=train_config(epochs=2), progress=False)
    return run


class TestFinetune:
    def test_linear_probe_keeps_the_pretrained_trunk(self, synthetic_encoded, pretrained, tmp_path):
        summary = finetune(synthetic_encoded, tmp_path / "probe", init=pretrained, trainable="head", episodes=6,
                           train_config=train_config(), progress=False)
        assert summary["finished"] and summary["train_episodes"] == 6 and summary["val_episodes"] == 1
        actor, payload = load_actor(tmp_path / "probe")
        base = load_checkpoint(pretrained)["model"]
        for name, value in actor.net.state_dict().items():
            assert torch.equal(value, base[name]), name
        assert payload["demos"]["train"] == list(range(6)) and payload["demos"]["val"] == [6]
        assert payload["encoder"] == {"name": "synthetic", "embed_dim": 16}
        assert (tmp_path / "probe" / "curves.png").exists()

    def test_scratch_learns_and_resumes_exactly(self, synthetic_encoded, tmp_path):
        args = dict(init="scratch", model_config=TINY, episodes=8, train_config=train_config(epochs=3, lr=2e-3),
                    progress=False)
        full = finetune(synthetic_encoded, tmp_path / "a", **args)
        history = load_checkpoint(tmp_path / "a")["history"]["train"]
        assert full["final_train_loss"] < history[0][1]
        finetune(synthetic_encoded, tmp_path / "b", stop_after=5, **args)
        finetune(synthetic_encoded, tmp_path / "b", resume=True, **args)
        assert load_checkpoint(tmp_path / "b")["history"] == load_checkpoint(tmp_path / "a")["history"]

    def test_bad_requests_are_explained(self, synthetic_encoded, pretrained, tmp_path):
        with pytest.raises(ValueError, match="episodes=99"):
            finetune(synthetic_encoded, tmp_path / "x", init="scratch", model_config=TINY, episodes=99,
                     train_config=train_config(), progress=False)
        with pytest.raises(ValueError, match="scratch only"):
            finetune(synthetic_encoded, tmp_path / "x", init=pretrained, model_config=TINY,
                     train_config=train_config(), progress=False)

    def test_cli(self, synthetic_encoded, pretrained, tmp_path):
        from rpt_torchrl.cli import main

        assert main(["finetune", "--data", str(synthetic_encoded), "--init", str(pretrained), "--trainable", "1",
                     "--episodes", "4", "--epochs", "1", "--batch-size", "16", "--out", str(tmp_path / "r"),
                     "--quiet"]) == 0
        assert load_checkpoint(tmp_path / "r", kind="finetune")["trainable"] == 1

    def test_mask_past_is_kept_by_the_run_and_measured_by_importance(self, synthetic_encoded, pretrained, tmp_path):
        from rpt_torchrl.cli import main
        from rpt_torchrl.train.importance import run_importance

        assert main(["finetune", "--data", str(synthetic_encoded), "--init", str(pretrained), "--mask-past", "action",
                     "--episodes", "6", "--epochs", "1", "--batch-size", "16", "--out", str(tmp_path / "r"),
                     "--quiet"]) == 0
        actor, payload = load_actor(tmp_path / "r")
        assert actor.mask_past == ("action",) and payload["mask_past"] == ["action"]
        figures = run_importance(tmp_path / "r")
        assert figures["val_episodes"] == [6]
        # hidden past actions cannot matter (the current one is masked too): exactly the intact loss
        assert figures["loss"]["past actions"] == pytest.approx(figures["loss"]["intact"], rel=1e-6)
        assert figures["loss"]["state"] != pytest.approx(figures["loss"]["intact"], rel=1e-6)


@pytest.mark.slow
def test_collect_encode_finetune_evaluate(tmp_path):
    """The whole chain on a tiny scale, through the CLI: results.json with a Wilson interval, a GIF."""
    from rpt_torchrl.cli import main
    from rpt_torchrl.vision import ViTEncoder, save_encoder

    torch.manual_seed(0)
    encoder = save_encoder(tmp_path / "enc.pt", ViTEncoder(embed_dim=32, depth=1, num_heads=2, image_size=32,
                                                           patch_size=8), source={"method": "test"})
    assert main(["collect", "--task", "pick", "--episodes", "2", "--image-size", "32", "--out",
                 str(tmp_path / "raw"), "--quiet"]) == 0
    assert main(["encode", "--data", str(tmp_path / "raw"), "--encoder", str(encoder), "--out",
                 str(tmp_path / "enc"), "--quiet"]) == 0
    assert main(["finetune", "--data", str(tmp_path / "enc"), "--init", "scratch", "--epochs", "1", "--batch-size",
                 "16", "--out", str(tmp_path / "bc"), "--quiet", "--val-fraction", "0", "--config", "hidden_dim=32",
                 "num_heads=2", "num_blocks=1", "context_length=4"]) == 0
    # seeds 0 and 1 made the demonstrations: evaluating on them is refused
    assert main(["evaluate", "--policy", str(tmp_path / "bc"), "--task", "pick", "--episodes", "2", "--seed", "0",
                 "--out", str(tmp_path / "ev0"), "--quiet"]) == 2
    assert main(["evaluate", "--policy", str(tmp_path / "bc"), "--task", "pick", "--episodes", "3", "--workers", "2",
                 "--video", "1", "--out", str(tmp_path / "ev"), "--quiet"]) == 0
    result = json.loads((tmp_path / "ev" / "results.json").read_text())
    assert result["episodes"] == 3 and 0 <= result["ci95"][0] <= result["success_rate"] <= result["ci95"][1]
    assert [r["seed"] for r in result["per_episode"]] == [1_000_000, 1_000_001, 1_000_002]
    assert result["encoder"]["sha256"] and (tmp_path / "ev" / "episode_0000.gif").exists()
