"""Pre-training: the loop, validation, exact resume, errors, the CLI and DistributedDataParallel."""

import datetime
import os
import time
import subprocess
import sys

import pytest
import torch

from rpt_torchrl.data import DatasetError
from rpt_torchrl.models import RPTConfig
from rpt_torchrl.objectives import MaskedPredictionLoss
from rpt_torchrl.train import CheckpointError, TrainConfig, load_checkpoint, load_pretrained, pretrain
from rpt_torchrl.train.pretrain import build_model, input_statistics, load_encoded

TINY = RPTConfig(hidden_dim=32, num_heads=2, num_blocks=1, context_length=6)


def tiny_train(**changes):
    fields = dict(epochs=2, batch_size=16, warmup_epochs=0.5, val_fraction=0.25, logger="csv")
    fields.update(changes)
    return TrainConfig(**fields)


class TestPretrain:
    def test_learns_beyond_the_mean(self, synthetic_encoded, tmp_path):
        summary = pretrain(synthetic_encoded, tmp_path / "run", model_config=TINY,
                           train_config=tiny_train(epochs=8, lr=3e-3), progress=False)
        val = summary["validation"]
        assert summary["finished"] and summary["train_episodes"] == 9 and summary["val_episodes"] == 3
        assert val["masked_loss"] < 0.5 * val["mean_baseline"]
        for name in ("checkpoint.pt", "summary.json", "curves.png"):
            assert (tmp_path / "run" / name).exists()
        assert (tmp_path / "run" / "logs" / "pretrain" / "scalars" / "train" / "loss.csv").exists()
        payload = load_checkpoint(tmp_path / "run", kind="pretrain")
        assert set(payload) >= {"model", "optimizer", "scheduler", "rng", "model_config", "history", "split"}
        model = load_pretrained(tmp_path / "run")
        assert model.config.latent_dim == 16 and bool(model.net.tokenizer.latent_norm.is_set)

    def test_resume_reproduces_the_uninterrupted_run(self, synthetic_encoded, tmp_path):
        full = tiny_train(epochs=3)
        pretrain(synthetic_encoded, tmp_path / "a", model_config=TINY, train_config=full, progress=False)
        first = pretrain(synthetic_encoded, tmp_path / "b", model_config=TINY, train_config=full, progress=False,
                         stop_after=7)
        assert not first["finished"] and first["step"] == 7
        torch.manual_seed(123)  # a resumed process starts with other random state: the checkpoint restores it
        pretrain(synthetic_encoded, tmp_path / "b", model_config=TINY, train_config=full, progress=False, resume=True)
        a = load_checkpoint(tmp_path / "a")
        b = load_checkpoint(tmp_path / "b")
        assert a["history"]["train"] == b["history"]["train"]
        assert a["history"]["val"] == b["history"]["val"]
        for key in a["model"]:
            assert torch.equal(a["model"][key], b["model"][key]), key

    def test_an_existing_run_needs_resume_and_the_same_settings(self, synthetic_encoded, tmp_path):
        pretrain(synthetic_encoded, tmp_path / "run", model_config=TINY, train_config=tiny_train(epochs=1),
                 progress=False, stop_after=2)
        with pytest.raises(ValueError, match="--resume"):
            pretrain(synthetic_encoded, tmp_path / "run", model_config=TINY, train_config=tiny_train(epochs=1),
                     progress=False)
        with pytest.raises(CheckpointError, match="train_config"):
            pretrain(synthetic_encoded, tmp_path / "run", model_config=TINY, train_config=tiny_train(epochs=2),
                     progress=False, resume=True)

    def test_unencoded_data_is_explained(self, tmp_path, synthetic_encoded):
        from tensordict import TensorDict

        data = TensorDict.load_memmap(synthetic_encoded / "data-0").to_tensordict().exclude(("observation", "latent"))
        raw = tmp_path / "raw"
        (raw).mkdir()
        data.memmap(raw / "data-0")
        (raw / "meta.json").write_text((synthetic_encoded / "meta.json").read_text())
        with pytest.raises(DatasetError, match="rpt-torchrl encode"):
            load_encoded(raw)

    def test_latent_dim_and_cameras_must_match_the_data(self, synthetic_encoded, tmp_path):
        with pytest.raises(ValueError, match="latent_dim"):
            pretrain(synthetic_encoded, tmp_path / "r", model_config=TINY.replace(latent_dim=99),
                     train_config=tiny_train(), progress=False)
        with pytest.raises(ValueError, match="cameras"):
            pretrain(synthetic_encoded, tmp_path / "r", model_config=TINY.replace(cameras=("hand",)),
                     train_config=tiny_train(), progress=False)


    def test_bf16_autocast_trains(self, synthetic_encoded, tmp_path):
        summary = pretrain(synthetic_encoded, tmp_path / "bf16", model_config=TINY,
                           train_config=tiny_train(epochs=1, bf16=True), progress=False)
        assert summary["finished"] and 0 < summary["final_train_loss"] < 10
        assert summary["validation"]["masked_loss"] == summary["validation"]["masked_loss"]  # not NaN


class TestTrainConfig:
    @pytest.mark.parametrize("bad, field", [(dict(epochs=0), "epochs"), (dict(warmup_epochs=5, epochs=2), "warmup"),
                                            (dict(val_fraction=1.0), "val_fraction"), (dict(logger="mlflow"), "logger")])
    def test_invalid_fields_are_named(self, bad, field):
        with pytest.raises(ValueError, match=field):
            TrainConfig(**bad)


def test_cli_pretrain_then_resume(synthetic_encoded, tmp_path):
    from rpt_torchrl.cli import main

    args = ["pretrain", "--data", str(synthetic_encoded), "--out", str(tmp_path / "run"), "--epochs", "2",
            "--batch-size", "16", "--quiet", "--config", "hidden_dim=32", "num_heads=2", "num_blocks=1",
            "context_length=6"]
    assert main(args + ["--stop-after", "3"]) == 0
    assert main(args) == 2  # refuses to overwrite
    assert main(args + ["--resume"]) == 0
    assert load_checkpoint(tmp_path / "run")["step"] == load_checkpoint(tmp_path / "run")["total_steps"]


# -- DistributedDataParallel --------------------------------------------------------------------

def _ddp_worker(rank, world, init_file, data_dir, out_file, mask):
    import faulthandler
    import gc

    import torch.distributed as dist

    # a stuck worker prints where it is stuck and exits, which fails the test with a traceback
    faulthandler.dump_traceback_later(150, exit=True)
    torch.set_num_threads(1)
    # a bounded timeout: a lost peer fails the collective in seconds instead of hanging the suite
    dist.init_process_group("gloo", init_method=f"file://{init_file}", rank=rank, world_size=world,
                            timeout=datetime.timedelta(seconds=120))
    _ddp_first_step(rank, world, data_dir, out_file, mask)
    # the DDP wrapper (its reducer holds gloo work) must be gone while the group still exists:
    # freeing it after destroy_process_group hung one run in ten in the frame's teardown
    gc.collect()
    dist.barrier()
    dist.destroy_process_group()


def _ddp_first_step(rank, world, data_dir, out_file, mask):
    from rpt_torchrl.train.distributed import DistInfo, wrap_ddp

    batch, stats = _union_batch(data_dir)
    half = batch.shape[0] // world
    torch.manual_seed(0)
    model = build_model(TINY.replace(latent_dim=16), stats)
    net = model.net
    model.net = wrap_ddp(net, DistInfo(rank=rank, world_size=world))
    part = batch[rank * half:(rank + 1) * half].set(("rpt", "mask"), mask)
    out = MaskedPredictionLoss(model)(part)
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    if rank == 0:
        torch.save({k: p.grad for k, p in net.named_parameters()}, out_file)


def _union_batch(data_dir):
    from rpt_torchrl.train.windows import tiled_windows

    data, _ = load_encoded(data_dir)
    return tiled_windows(data, 6)[:8], input_statistics(data)


def test_ddp_first_step_gradient_equals_one_process_on_the_union_batch(synthetic_encoded, tmp_path):
    import torch.multiprocessing as mp

    mask = build_model(TINY.replace(latent_dim=16)).sample_mask(4, 6)
    context = mp.spawn(_ddp_worker, args=(2, str(tmp_path / "init"), str(synthetic_encoded), str(tmp_path / "g.pt"),
                                          mask), nprocs=2, join=False)
    deadline = time.monotonic() + 300
    while not context.join(timeout=5):  # raises as soon as a worker fails
        if time.monotonic() > deadline:
            for process in context.processes:
                process.kill()
            pytest.fail(f"DDP workers still running after 300 s: exit codes "
                        f"{[process.exitcode for process in context.processes]}")
    ddp_grads = torch.load(tmp_path / "g.pt")
    batch, stats = _union_batch(synthetic_encoded)
    torch.manual_seed(0)
    model = build_model(TINY.replace(latent_dim=16), stats)
    # the same mask on both halves: equal masked-token counts, so the mean of the halves' losses is the union's
    out = MaskedPredictionLoss(model)(batch.set(("rpt", "mask"), torch.cat([mask, mask])))
    sum(v for k, v in out.items() if k.startswith("loss_")).backward()
    for name, param in model.net.named_parameters():
        assert torch.allclose(param.grad, ddp_grads[name], atol=1e-6, rtol=1e-4), name


@pytest.mark.slow
def test_torchrun_two_processes(synthetic_encoded, tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2", "--master_port", "29517",
           "-m", "rpt_torchrl.cli", "pretrain", "--data", str(synthetic_encoded), "--out", str(tmp_path / "run"),
           "--epochs", "1", "--batch-size", "16", "--quiet", "--config", "hidden_dim=32", "num_heads=2",
           "num_blocks=1", "context_length=6"]
    proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    payload = load_checkpoint(tmp_path / "run")
    assert len(payload["rng"]) == 2 and payload["identity"]["world_size"] == 2
    assert payload["step"] == payload["total_steps"]
