"""Fine-tuning windows, the BC run, and evaluation end to end."""

import json
import pathlib

import pytest
import torch
from tensordict import TensorDict

from rpt_torchrl.models import RPTConfig
from rpt_torchrl.peers import ACTConfig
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
def test_collect_encode_finetune_evaluate(tmp_path, monkeypatch, pick_demos):
    """The whole chain on a tiny scale, through the CLI: results.json with a Wilson interval, a GIF."""
    from rpt_torchrl.cli import main

    encoded = pick_demos.encode("franka")
    assert main(["finetune", "--data", str(encoded), "--init", "scratch", "--epochs", "1", "--batch-size",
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
    assert result["encoder"]["sha256"]
    from rpt_torchrl.machine import machine_description

    assert result["machine"] == machine_description()  # pooled tables name each point's machine from it
    first_success = next((r["episode"] for r in result["per_episode"] if r["success"]), None)
    gif = f"episode_{first_success:04d}_success.gif" if first_success is not None else "episode_0000_failure.gif"
    assert [pathlib.Path(v).name for v in result["videos"]] == [gif] and (tmp_path / "ev" / gif).exists()
    # The rollouts run under TorchRL's DETERMINISTIC interaction type unless --exploration random.
    import rpt_torchrl.evaluate as evaluation
    from tensordict.nn import interaction_type

    seen, run_episodes = [], evaluation.run_episodes
    monkeypatch.setattr(evaluation, "run_episodes", lambda *a, **k: seen.append(interaction_type()) or run_episodes(*a, **k))
    for flag in ([], ["--exploration", "random"]):
        out = tmp_path / f"ev_{(flag[1:] or ['deterministic'])[0]}"
        assert main(["evaluate", "--policy", str(tmp_path / "bc"), "--task", "pick", "--episodes", "1", "--workers", "1",
                     "--out", str(out), "--quiet", *flag]) == 0
        assert json.loads((out / "results.json").read_text())["exploration"] == (flag[1:] or ["deterministic"])[0]
    assert [str(t) for t in seen] == ["deterministic", "random"]


@pytest.mark.slow
def test_evaluation_resumes_and_extends_with_the_outcomes_of_a_fresh_one(tmp_path, monkeypatch, pick_demos):
    """Finished episodes are kept as they end: a stopped or extended evaluation runs only the missing
    ones, on other workers, and ends with the per-episode outcomes of one uninterrupted run."""
    import rpt_torchrl.data.shards as shards
    from rpt_torchrl.cli import main
    from rpt_torchrl.evaluate import EPISODES_DIR, adopt_earlier_results, evaluate

    encoded = pick_demos.encode("franka")
    assert main(["finetune", "--data", str(encoded), "--init", "scratch", "--epochs", "1", "--batch-size",
                 "16", "--out", str(tmp_path / "bc"), "--quiet", "--val-fraction", "0", "--config", "hidden_dim=32",
                 "num_heads=2", "num_blocks=1", "context_length=4"]) == 0
    args = dict(task="pick", progress=False, temporal_ensemble=0.01)

    def outcomes(result):
        return [(r["episode"], r["seed"], r["success"], r["steps"]) for r in result["per_episode"]]

    fresh = evaluate(tmp_path / "bc", episodes=4, workers=2, out=tmp_path / "fresh", **args)
    assert fresh["episodes_run"] == 4 and len(list((tmp_path / "fresh" / EPISODES_DIR).glob("shard-*"))) == 4

    # stopped after its first finished episode (a kill between two episodes)
    write_shard, written = shards.write_shard, []

    def stop_after_one(*a, **k):
        if written:
            raise KeyboardInterrupt
        written.append(write_shard(*a, **k))

    monkeypatch.setattr(shards, "write_shard", stop_after_one)
    with pytest.raises(KeyboardInterrupt):
        evaluate(tmp_path / "bc", episodes=3, workers=1, out=tmp_path / "resumed", **args)
    monkeypatch.setattr(shards, "write_shard", write_shard)
    assert not (tmp_path / "resumed" / "results.json").exists()
    resumed = evaluate(tmp_path / "bc", episodes=3, workers=1, out=tmp_path / "resumed", **args)
    assert (resumed["episodes_reused"], resumed["episodes_run"]) == (1, 2)
    extended = evaluate(tmp_path / "bc", episodes=4, workers=2, out=tmp_path / "resumed", **args)
    assert (extended["episodes_reused"], extended["episodes_run"]) == (3, 1)
    assert outcomes(extended) == outcomes(fresh)
    # fewer episodes than stored: a summary of the first ones; the others stay for a later, larger one
    assert outcomes(evaluate(tmp_path / "bc", episodes=2, out=tmp_path / "resumed", **args)) == outcomes(fresh)[:2]
    assert evaluate(tmp_path / "bc", episodes=4, out=tmp_path / "resumed", **args)["episodes_run"] == 0

    # an evaluation from before the episode store: adopted if written after the checkpoint, with the same settings
    import os
    import shutil

    shutil.rmtree(tmp_path / "fresh" / EPISODES_DIR)
    earlier = {k: v for k, v in fresh.items() if k not in ("episodes_run", "episodes_reused")}
    (tmp_path / "fresh" / "results.json").write_text(json.dumps(earlier))
    checkpoint = tmp_path / "bc" / "checkpoint.pt"
    trained = (checkpoint.stat().st_atime, checkpoint.stat().st_mtime)
    os.utime(checkpoint, (trained[0], (tmp_path / "fresh" / "results.json").stat().st_mtime + 10))
    identity = {"checkpoint_sha256": "-", **{k: fresh[k] for k in ("task", "seed", "replan_interval",
                                                                    "temporal_ensemble", "exploration")}}
    assert adopt_earlier_results(tmp_path / "fresh", identity, checkpoint=checkpoint) == 0  # retrained since
    os.utime(checkpoint, trained)
    (tmp_path / "old").mkdir()
    (tmp_path / "old" / "results.json").write_text(json.dumps(earlier))
    adopted = evaluate(tmp_path / "bc", episodes=4, out=tmp_path / "old", **args)
    assert (adopted["episodes_reused"], outcomes(adopted)) == (4, outcomes(fresh))

    # other settings are refused with a one-line error naming the field; the stored episodes stay
    code = main(["evaluate", "--policy", str(tmp_path / "bc"), "--task", "pick", "--episodes", "4",
                 "--temporal-ensemble", "0.5", "--out", str(tmp_path / "resumed"), "--quiet"])
    assert code == 2
    assert len(list((tmp_path / "resumed" / EPISODES_DIR).glob("shard-*"))) == 4


def _encoded_by(path, sha256, spec):
    """A synthetic encoded dataset whose meta records an encoder file (same latent width for every sha256)."""
    from conftest import write_synthetic_encoded_dataset

    write_synthetic_encoded_dataset(path)
    meta = json.loads((path / "meta.json").read_text())
    meta["encoder"] = {"spec": spec, "name": spec.rsplit("/", 1)[-1], "sha256": sha256, "pool": "mean",
                       "embed_dim": 16}
    (path / "meta.json").write_text(json.dumps(meta))
    return path


def test_a_pretrained_run_refuses_latents_of_another_encoder(tmp_path):
    from rpt_torchrl.data import DatasetError

    ours = _encoded_by(tmp_path / "ours", "a" * 64, "runs/vision/encoder.pt")
    theirs = _encoded_by(tmp_path / "theirs", "b" * 64, "other/encoder.pt")
    copy = _encoded_by(tmp_path / "copy", "a" * 64, "elsewhere/encoder.pt")  # the same file, another path
    pretrain(ours, tmp_path / "pre", model_config=TINY, train_config=train_config(epochs=1), progress=False,
             stop_after=1)
    args = dict(init=tmp_path / "pre", trainable="head", episodes=4, train_config=train_config(epochs=1),
                progress=False, stop_after=1)
    with pytest.raises(DatasetError) as err:
        finetune(theirs, tmp_path / "ft", **args)
    message = str(err.value)
    assert "\n" not in message
    assert "runs/vision/encoder.pt (sha256 aaaaaaaaaaaa" in message and "other/encoder.pt (sha256 bbbbbbbbbbbb" in message
    assert not (tmp_path / "ft").exists()
    assert finetune(copy, tmp_path / "ft_copy", **args)["step"] == 1


class TestPeerMethods:
    """`finetune(method="act"|"diffusion")`: TorchRL's ACT and diffusion policy on the same windows as RPT."""

    @pytest.mark.parametrize("method", ["act", "diffusion"])
    def test_peer_learns_resumes_and_reloads(self, synthetic_encoded, tmp_path, method):
        from rpt_torchrl.peers import ACTConfig, DiffusionConfig

        peer = ACTConfig(hidden_dim=32, nheads=2) if method == "act" else DiffusionConfig(hidden_dim=64, num_steps=20, beta_end=0.5)
        args = dict(method=method, episodes=8, chunk_size=3, peer_config=peer,
                    train_config=train_config(epochs=4, lr=2e-3), progress=False)
        summary = finetune(synthetic_encoded, tmp_path / "a", **args)
        assert summary["finished"] and summary["method"] == method
        history = load_checkpoint(tmp_path / "a")["history"]
        val = history["val"]
        assert val[-1]["bc_loss"] < val[0]["bc_loss"] and "objective" in val[-1]
        # Exact resume holds for the peers too.
        finetune(synthetic_encoded, tmp_path / "b", stop_after=3, **args)
        finetune(synthetic_encoded, tmp_path / "b", resume=True, **args)
        assert load_checkpoint(tmp_path / "b")["history"]["train"] == history["train"]

        actor, payload = load_actor(tmp_path / "a")
        assert payload["method"] == method and type(actor).__name__ == {"act": "ACTChunkActor",
                                                                         "diffusion": "DiffusionChunkActor"}[method]
        from rpt_torchrl.train.finetune import actor_inputs

        cameras, context = actor_inputs(payload)
        assert len(cameras) == 3 and context == 1
        window = context_windows(load_encoded_td(synthetic_encoded), torch.arange(4), context=1, chunk=3)
        assert actor(window.select(*actor.in_keys))["vla_action", "chunk"].shape == (4, 3, 8)
        # The held-out BC loss scores the chunk evaluation executes: the diffusion policy's sampled one.
        from torchrl.envs.utils import ExplorationType

        from rpt_torchrl.evaluate import policy_exploration
        from rpt_torchrl.train.finetune import bc_loss, mean_loss

        held_out = bc_loss(actor)
        expected = {"act": ExplorationType.DETERMINISTIC, "diffusion": ExplorationType.RANDOM}[method]
        assert held_out.deterministic_sampling_mode == expected
        assert policy_exploration(actor) == {"act": "deterministic", "diffusion": "random"}[method]
        zero_start = bc_loss(actor)
        zero_start.deterministic_sampling_mode = ExplorationType.DETERMINISTIC
        scores = []
        for loss in (held_out, held_out, zero_start):
            torch.manual_seed(0)
            scores.append(mean_loss(loss, window))
        assert scores[0] == scores[1]  # a seeded score repeats
        assert (scores[0] != scores[2]) == (method == "diffusion")

    def test_rpt_only_options_are_refused_for_a_peer(self, synthetic_encoded, pretrained, tmp_path):
        for bad, match in ((dict(init=pretrained), "trains from scratch"), (dict(trainable="head"), "every parameter"),
                           (dict(mask_past=("action",)), "current step"), (dict(model_config=TINY), "architecture")):
            with pytest.raises(ValueError, match=match):
                finetune(synthetic_encoded, tmp_path / "x", method="act", progress=False, **bad)
        with pytest.raises(ValueError, match="unknown"):
            finetune(synthetic_encoded, tmp_path / "x", method="bc", progress=False)


def load_encoded_td(path):
    from rpt_torchrl.data.encoded import load_encoded

    return load_encoded(path)[0]


def test_cli_finetune_method_act(synthetic_encoded, tmp_path, capsys):
    from rpt_torchrl.cli import main

    out = tmp_path / "act"
    assert main(["finetune", "--data", str(synthetic_encoded), "--method", "act", "--episodes", "4", "--epochs", "1",
                 "--batch-size", "8", "--out", str(out), "--quiet"]) == 0
    assert "fine-tuning (act" in capsys.readouterr().out
    assert load_checkpoint(out)["method"] == "act"
    # RPT still needs --init (a run or 'scratch'); a peer's --config sets its own config's fields.
    assert main(["finetune", "--data", str(synthetic_encoded), "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert "--init" in capsys.readouterr().err
    tuned = tmp_path / "tuned"
    assert main(["finetune", "--data", str(synthetic_encoded), "--method", "act", "--config", "kl_weight=1",
                 "hidden_dim=32", "nheads=2", "dim_feedforward=64", "--episodes", "4", "--epochs", "1",
                 "--batch-size", "8", "--out", str(tuned), "--quiet"]) == 0
    assert load_checkpoint(tuned)["peer"]["config"] == ACTConfig(hidden_dim=32, nheads=2, kl_weight=1,
                                                                 dim_feedforward=64).to_dict()
    capsys.readouterr()
    assert main(["finetune", "--data", str(synthetic_encoded), "--method", "diffusion", "--config", "kl_weight=1",
                 "--out", str(tmp_path / "y"), "--quiet"]) == 2
    assert "NAME one of ['beta_end'" in capsys.readouterr().err  # RPT's and ACT's fields are not the diffusion's
    assert main(["finetune", "--data", str(synthetic_encoded), "--method", "act", "--config", "dim_feedforward=x",
                 "--out", str(tmp_path / "z"), "--quiet"]) == 2
    assert "dim_feedforward takes an int or none" in capsys.readouterr().err


def test_cli_ema_the_loaded_policy_is_the_average_validation_scored(synthetic_encoded, tmp_path):
    from rpt_torchrl.cli import main
    from rpt_torchrl.train.finetune import bc_loss, demo_split, mean_loss
    from rpt_torchrl.train.windows import episode_windows

    out = tmp_path / "ema"
    assert main(["finetune", "--data", str(synthetic_encoded), "--method", "diffusion", "--config", "hidden_dim=32",
                 "num_steps=20", "beta_end=0.5", "--episodes", "8", "--epochs", "2", "--batch-size", "8",
                 "--ema", "0.99", "--out", str(out), "--quiet"]) == 0
    payload = load_checkpoint(out)
    assert payload["train_config"]["ema"] == 0.99 and "ema_raw" in payload
    actor, _ = load_actor(out)
    data = load_encoded_td(synthetic_encoded)
    _, val_ids = demo_split(data, 8, 0.1)
    windows = episode_windows(data, val_ids, context=1, chunk=actor.chunk_size)
    torch.manual_seed(0)  # validation's own noise stream
    assert mean_loss(bc_loss(actor), windows) == pytest.approx(payload["history"]["val"][-1]["bc_loss"], rel=1e-5)
    raw = payload["ema_raw"]
    assert set(raw) == {f"model.{n}" for n, p in actor.named_parameters() if p.requires_grad}
    assert any(not torch.equal(p, raw[f"model.{n}"]) for n, p in actor.named_parameters() if f"model.{n}" in raw)
