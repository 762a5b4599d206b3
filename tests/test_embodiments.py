"""Pre-training across robots: stems per embodiment on a shared trunk, mixed batches, fine-tuning each robot."""

import pytest
import torch
from conftest import write_synthetic_encoded_dataset
from tensordict import TensorDict

from rpt_torchrl.data import DatasetError
from rpt_torchrl.data.encoded import load_embodiments
from rpt_torchrl.models import (
    Embodiment,
    MultiEmbodimentTransformer,
    RPTConfig,
    SensorimotorTransformer,
    transfer_stems,
)
from rpt_torchrl.objectives import MixedEmbodimentLoss
from rpt_torchrl.train import CheckpointError, TrainConfig, load_checkpoint, load_pretrained, pretrain
from rpt_torchrl.train.checkpoint import save_atomic
from rpt_torchrl.train.distributed import DistInfo
from rpt_torchrl.train.finetune import build_actor, finetune, load_actor
from rpt_torchrl.train.pretrain import pretrained_embodiments, pretrained_views
from rpt_torchrl.train.windows import batch_shares, context_windows

TINY = RPTConfig(hidden_dim=32, num_heads=2, num_blocks=1, context_length=4, chunk_size=3)
FRANKA_CAMS = ("hand", "left", "right")
ALOHA_CAMS = ("top", "left_wrist")


def tiny_train(**changes):
    fields = dict(epochs=2, batch_size=16, warmup_epochs=0.5, val_fraction=0.25, logger="none")
    fields.update(changes)
    return TrainConfig(**fields)


@pytest.fixture(scope="module")
def robots(tmp_path_factory):
    """A Franka-shaped dataset (8-d, 3 cameras) and a second robot (14-d, 2 cameras of other names)."""
    root = tmp_path_factory.mktemp("robots")
    franka = write_synthetic_encoded_dataset(root / "franka", episodes=8, length=16, cameras=FRANKA_CAMS,
                                             robot="franka_panda (sim)")
    aloha = write_synthetic_encoded_dataset(root / "aloha", episodes=6, length=16, cameras=ALOHA_CAMS,
                                            state_dim=14, robot="aloha", seed=1)
    return {"franka": franka, "aloha": aloha, "root": root}


@pytest.fixture(scope="module")
def mixed_run(robots):
    """``rpt-torchrl pretrain --data franka aloha``: the mixed-robot pre-training from the CLI."""
    from rpt_torchrl.cli import main

    run = robots["root"] / "pretrain"
    args = ["pretrain", "--data", str(robots["franka"]), str(robots["aloha"]), "--out", str(run), "--epochs", "2",
            "--batch-size", "16", "--warmup-epochs", "0.5", "--val-fraction", "0.25", "--logger", "none", "--quiet",
            "--config", "hidden_dim=32", "num_heads=2", "num_blocks=1", "context_length=4", "chunk_size=3"]
    assert main(args) == 0
    return run


class TestData:
    def test_datasets_group_by_robot_with_their_own_sizes(self, robots):
        groups = load_embodiments([robots["franka"], robots["aloha"]])
        assert [g.embodiment for g in groups] == [
            Embodiment("franka_panda", FRANKA_CAMS, 8, 8, robot="franka_panda (sim)"),
            Embodiment("aloha", ALOHA_CAMS, 14, 14, robot="aloha")]
        assert groups[1].data.get(("observation", "state")).shape[-1] == 14

    def test_one_robot_of_two_sizes_is_named(self, robots, tmp_path):
        other = write_synthetic_encoded_dataset(tmp_path / "other", episodes=2, length=8, cameras=ALOHA_CAMS,
                                                state_dim=6, robot="aloha")
        with pytest.raises(DatasetError, match="both robot 'aloha' but differ"):
            load_embodiments([robots["aloha"], other])

    def test_robots_of_different_encoders_are_refused(self, robots, tmp_path):
        other = write_synthetic_encoded_dataset(tmp_path / "other", episodes=2, length=8, latent_dim=16,
                                                cameras=("top",), state_dim=6, robot="ur5")
        meta = (other / "meta.json").read_text().replace('"synthetic"', '"another"')
        (other / "meta.json").write_text(meta)
        with pytest.raises(DatasetError, match="different encoders"):
            load_embodiments([robots["franka"], other])

    def test_batch_shares_follow_the_data_and_hold_every_robot(self):
        assert batch_shares([96, 48], 16) == [11, 5] and sum(batch_shares([7, 5, 1], 9)) == 9
        assert batch_shares([10_000, 1], 4) == [3, 1]
        with pytest.raises(ValueError, match="at least one window per robot"):
            batch_shares([5, 5, 5], 2)


class TestOneEmbodiment:
    """A model of one robot is today's model: same names, same initial weights, same outputs."""

    def test_a_one_robot_model_is_the_single_robot_model(self):
        config = TINY.replace(latent_dim=16)
        torch.manual_seed(0)
        single = SensorimotorTransformer(config)
        torch.manual_seed(0)
        multi = MultiEmbodimentTransformer(config, [Embodiment.of_config(config, name="franka")])
        view = multi.view("franka")
        assert list(view.state_dict()) == list(single.state_dict())
        for key, value in single.state_dict().items():
            assert torch.equal(value, view.state_dict()[key]), key
        args = (torch.randn(2, 4, 3, 16), torch.randn(2, 4, 8), torch.randn(2, 4, 8),
                torch.rand(2, 4, 5) < 0.5)
        for a, b in zip(single(*args)[0], multi("franka", *args)[0]):
            assert torch.equal(a, b)

    def test_the_first_robot_starts_as_a_single_robot_model_would(self):
        config = TINY.replace(latent_dim=16)
        torch.manual_seed(0)
        single = SensorimotorTransformer(config)
        torch.manual_seed(0)
        multi = MultiEmbodimentTransformer(config, [Embodiment("franka", FRANKA_CAMS, 8, 8),
                                                    Embodiment("aloha", ALOHA_CAMS, 14, 14)])
        for key, value in single.state_dict().items():
            assert torch.equal(value, multi.view("franka").state_dict()[key]), key

    def test_an_old_checkpoint_loads_and_fine_tunes(self, robots, tmp_path):
        run = tmp_path / "old"
        pretrain(robots["franka"], run, model_config=TINY, train_config=tiny_train(epochs=1), progress=False)
        payload = load_checkpoint(run)
        assert [e["name"] for e in payload["embodiments"]] == ["franka_panda"]
        assert list(payload["model"]) == list(SensorimotorTransformer(TINY.replace(latent_dim=16)).state_dict())
        del payload["embodiments"]  # as written before pre-training across robots
        save_atomic(payload, run / "checkpoint.pt")
        assert [e.name for e in pretrained_embodiments(load_checkpoint(run))] == ["robot"]
        model = load_pretrained(run)
        for key, value in payload["model"].items():
            assert torch.equal(model.net.state_dict()[key], value), key
        summary = finetune(robots["franka"], tmp_path / "ft", init=run, train_config=tiny_train(epochs=1),
                           progress=False)
        assert summary["stems"]["fresh"] == [] and summary["stems"]["embodiment"] == "robot"
        # the same old run under another robot's data: the trunk transfers, the robot's stems start fresh
        summary = finetune(robots["aloha"], tmp_path / "ft14", init=run, train_config=tiny_train(epochs=1),
                           progress=False)
        assert {"state", "action", "camera:top"} <= set(summary["stems"]["fresh"])
        assert "trunk" in summary["stems"]["loaded"]


class TestMixedPretraining:
    def test_one_model_with_a_stem_per_robot_and_a_shared_trunk(self, mixed_run):
        payload = load_checkpoint(mixed_run, kind="pretrain")
        assert [e["name"] for e in payload["embodiments"]] == ["franka_panda", "aloha"]
        assert payload["batch_shares"] == {"franka_panda": 10, "aloha": 6}  # 78 and 52 training windows
        assert payload["step"] == payload["total_steps"] and payload["identity"]["embodiments"]
        views = pretrained_views(payload)
        for key in views["franka_panda"]:
            if key.startswith("trunk.") or key == "tokenizer.pos_embed":
                assert torch.equal(views["franka_panda"][key], views["aloha"][key]), key
        assert views["aloha"]["tokenizer.encoders.state.weight"].shape == (32, 14)
        assert views["franka_panda"]["tokenizer.state_norm.mean"].shape == (8,)  # statistics per robot
        assert views["aloha"]["tokenizer.state_norm.mean"].shape == (14,)
        val = payload["history"]["val"][-1]
        assert {"masked_loss", "mean_baseline", "masked_loss_aloha", "mse_aloha_top"} <= set(val)
        assert load_pretrained(mixed_run, embodiment="aloha").config.cameras == ALOHA_CAMS
        with pytest.raises(CheckpointError, match=r"robots \['franka_panda', 'aloha'\]"):
            load_pretrained(mixed_run)

    def test_resume_reproduces_the_uninterrupted_run(self, robots, tmp_path):
        data, full = [robots["franka"], robots["aloha"]], tiny_train(epochs=1)
        pretrain(data, tmp_path / "a", model_config=TINY, train_config=full, progress=False)
        first = pretrain(data, tmp_path / "b", model_config=TINY, train_config=full, progress=False, stop_after=4)
        assert not first["finished"]
        torch.manual_seed(123)  # the checkpoint restores the random state the grouped sampler draws from
        pretrain(data, tmp_path / "b", model_config=TINY, train_config=full, progress=False, resume=True)
        a, b = load_checkpoint(tmp_path / "a"), load_checkpoint(tmp_path / "b")
        assert a["history"] == b["history"]
        for key in a["model"]:
            assert torch.equal(a["model"][key], b["model"][key]), key

    @pytest.mark.parametrize("robot, dim", [("franka", 8), ("aloha", 14)])
    def test_fine_tuning_each_robot_loads_the_trunk_and_its_stems(self, robots, mixed_run, robot, dim, tmp_path):
        name = {"franka": "franka_panda", "aloha": "aloha"}[robot]
        groups = load_embodiments(robots[robot])
        view = pretrained_views(load_checkpoint(mixed_run))[name]
        actor, origin = build_actor(mixed_run, latent_dim=16, statistics={}, trainable="all", model_config=None,
                                    chunk_size=None, encoder=groups[0].info["encoder"],
                                    embodiment=groups[0].embodiment)
        assert origin["stems"] == {"embodiment": name, "fresh": [], "loaded": [
            "trunk", "positions", *[f"camera:{c}" for c in groups[0].embodiment.cameras], "state", "action",
            "statistics"]}
        for key, value in actor.net.state_dict().items():
            assert torch.equal(value, view[key]), key
        summary = finetune(robots[robot], tmp_path / "ft", init=mixed_run, train_config=tiny_train(epochs=1),
                           progress=False)
        assert summary["finished"] and summary["stems"]["embodiment"] == name
        loaded, payload = load_actor(tmp_path / "ft")  # as evaluation loads it
        data = groups[0].data
        chunk = loaded(context_windows(data, torch.arange(4), context=4, chunk=3))["vla_action", "chunk"]
        assert chunk.shape == (4, 3, dim) and torch.isfinite(chunk).all()

    def test_a_robot_never_pre_trained_gets_fresh_stems_on_the_trunk(self, robots, mixed_run, tmp_path):
        ur5 = write_synthetic_encoded_dataset(tmp_path / "ur5", episodes=4, length=12, cameras=("top", "wrist"),
                                              state_dim=6, robot="ur5", seed=2)
        summary = finetune(ur5, tmp_path / "ft", init=mixed_run, train_config=tiny_train(epochs=1), progress=False)
        stems = summary["stems"]
        assert stems["embodiment"] is None
        assert stems["loaded"] == ["trunk", "positions", "camera:top"]
        assert stems["fresh"] == ["camera:wrist", "state", "action", "statistics"]
        with pytest.raises(ValueError, match="--trainable head: .* no pre-trained camera:wrist, state, action"):
            finetune(ur5, tmp_path / "probe", init=mixed_run, trainable="head", train_config=tiny_train(epochs=1),
                     progress=False)

    def test_the_cli_says_which_stems_start_fresh(self, mixed_run, tmp_path, capsys):
        from rpt_torchrl.cli import main

        ur5 = write_synthetic_encoded_dataset(tmp_path / "ur5", episodes=4, length=12, cameras=("top",), state_dim=6,
                                              robot="ur5", seed=3)
        args = ["finetune", "--data", str(ur5), "--out", str(tmp_path / "ft"), "--init", str(mixed_run), "--epochs",
                "1", "--batch-size", "8", "--warmup-epochs", "0", "--logger", "none", "--quiet"]
        assert main(args) == 0
        assert "fresh stems for a robot the pre-training never saw: state, action, statistics" in capsys.readouterr().out
        assert main(args[:-1] + ["--resume", "--trainable", "1", "--out", str(tmp_path / "k1")]) == 2
        assert "--trainable 1: " in capsys.readouterr().err

    def test_a_camera_subset_of_a_known_robot_keeps_its_stems(self, mixed_run):
        payload = load_checkpoint(mixed_run)
        embodiments = {e.name: e for e in pretrained_embodiments(payload)}
        net = SensorimotorTransformer(TINY.replace(latent_dim=16, cameras=("left_wrist",), state_dim=14, action_dim=14))
        stems = transfer_stems(net, pretrained_views(payload), embodiments, same_robot="aloha")
        assert stems["fresh"] == []
        aloha = pretrained_views(payload)["aloha"]
        assert torch.equal(net.tokenizer.mask_token[0], aloha["tokenizer.mask_token"][1])  # left_wrist's row
        assert torch.equal(net.tokenizer.mask_token[1:], aloha["tokenizer.mask_token"][2:])  # state, action


class TestMixedEmbodimentLoss:
    def _batch(self):
        def windows(n, cams, dim):
            return TensorDict({"observation": {"latent": torch.randn(n, 4, cams, 16), "state": torch.randn(n, 4, dim)},
                               "action": torch.randn(n, 4, dim)}, [n, 4])
        return TensorDict({"franka": windows(3, 3, 8), "aloha": windows(1, 2, 14)}, [])

    def _loss(self):
        net = MultiEmbodimentTransformer(TINY.replace(latent_dim=16), [Embodiment("franka", FRANKA_CAMS, 8, 8),
                                                                       Embodiment("aloha", ALOHA_CAMS, 14, 14)])
        return MixedEmbodimentLoss(net)

    def test_the_loss_never_writes_into_its_input(self):
        batch = self._batch()
        before = batch.clone()
        out = self._loss()(batch)
        assert set(batch.keys(True, True)) == set(before.keys(True, True))
        assert (batch == before).all()
        assert torch.isfinite(out["total"])

    def test_the_total_is_the_window_weighted_mean_of_the_robots(self):
        loss, batch = self._loss(), self._batch()
        for name in ("franka", "aloha"):  # fixed masks, so each robot's own loss is reproducible
            group = batch.get(name)
            modalities = 5 if name == "franka" else 4
            group.set(("rpt", "mask"), torch.rand(group.shape[0], 4, modalities) < 0.5)
        out = loss(batch)
        alone = {name: loss.losses[name](batch.get(name))["total"] for name in ("franka", "aloha")}
        assert torch.allclose(out["total"], 0.75 * alone["franka"] + 0.25 * alone["aloha"])
        assert torch.allclose(sum(v for k, v in out.items() if k.startswith("loss_")), out["total"])
        assert loss.in_keys[-1] == ("aloha", "rpt", "mask")

    def test_a_batch_without_groups_is_explained(self):
        with pytest.raises(KeyError, match="one group per robot"):
            self._loss()(TensorDict({"observation": {}}, []))


class TestErrors:
    def test_mixed_settings_that_cannot_apply_to_every_robot(self, robots, tmp_path):
        data = [robots["franka"], robots["aloha"]]
        with pytest.raises(ValueError, match="come from its data"):
            pretrain(data, tmp_path / "r", model_config=TINY.replace(cameras=("hand", "left", "top")),
                     train_config=tiny_train(), progress=False)
        with pytest.raises(ValueError, match="one process"):
            pretrain(data, tmp_path / "r", model_config=TINY, train_config=tiny_train(), progress=False,
                     dist_info=DistInfo(world_size=2))

    def test_fine_tuning_takes_one_robot(self, robots, mixed_run, tmp_path):
        with pytest.raises(ValueError, match="one robot's data"):
            finetune([robots["franka"], robots["aloha"]], tmp_path / "ft", init=mixed_run, progress=False)

    def test_a_known_robot_of_other_sizes_is_named(self, mixed_run, tmp_path):
        other = write_synthetic_encoded_dataset(tmp_path / "aloha6", episodes=4, length=12, cameras=ALOHA_CAMS,
                                                state_dim=6, robot="aloha")
        with pytest.raises(ValueError, match=r"robot 'aloha' with state/action sizes \(14, 14\)"):
            finetune(other, tmp_path / "ft", init=mixed_run, train_config=tiny_train(epochs=1), progress=False)

    def test_state_dim_set_against_the_data_is_named(self, robots, tmp_path):
        with pytest.raises(ValueError, match="state_dim=9 but the data's state has 14 dims"):
            pretrain(robots["aloha"], tmp_path / "r", model_config=TINY.replace(state_dim=9),
                     train_config=tiny_train(), progress=False)
