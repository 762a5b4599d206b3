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
from rpt_torchrl.data.encoded import input_statistics, load_encoded
from rpt_torchrl.train.pretrain import build_model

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

    def test_a_per_tensor_run_resumes_per_tensor_and_its_summary_says_so(self, synthetic_encoded, tmp_path):
        # the --no-fused-optimizer path: runs recorded before the fused kernel reproduce to the bit
        loop = tiny_train(epochs=2, fused=False)
        assert loop.to_dict()["fused"] is False and "fused" not in tiny_train().to_dict()
        whole = pretrain(synthetic_encoded, tmp_path / "a", model_config=TINY, train_config=loop, progress=False)
        pretrain(synthetic_encoded, tmp_path / "b", model_config=TINY, train_config=loop, progress=False, stop_after=5)
        resumed = pretrain(synthetic_encoded, tmp_path / "b", model_config=TINY, train_config=loop, progress=False,
                           resume=True)
        assert whole["optimizer"] == resumed["optimizer"] == "AdamW"
        a, b = load_checkpoint(tmp_path / "a"), load_checkpoint(tmp_path / "b")
        assert all(torch.equal(a["model"][k], b["model"][k]) for k in a["model"])
        fused = pretrain(synthetic_encoded, tmp_path / "c", model_config=TINY, train_config=tiny_train(epochs=1),
                         progress=False)
        assert fused["optimizer"] == "AdamW, fused"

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


# -- checkpoints: every device's random state, old checkpoints, one error class --------------------

def _fake_cuda(monkeypatch, states, restored):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "is_initialized", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: len(states))
    monkeypatch.setattr(torch.cuda, "get_rng_state_all", lambda: [s.clone() for s in states])
    monkeypatch.setattr(torch.cuda, "set_rng_state_all", lambda new: restored.extend(new))


def test_checkpoints_hold_and_restore_the_cuda_generators(synthetic_encoded, tmp_path, monkeypatch):
    from rpt_torchrl.train.distributed import DistInfo

    # masks are drawn on the model's device: on a GPU an exact resume needs its generator too
    states, restored = [torch.arange(16, dtype=torch.uint8), torch.arange(16, 32, dtype=torch.uint8)], []
    _fake_cuda(monkeypatch, states, restored)
    args = dict(model_config=TINY, train_config=tiny_train(epochs=1), progress=False, dist_info=DistInfo())
    pretrain(synthetic_encoded, tmp_path / "run", stop_after=2, **args)
    saved = torch.load(tmp_path / "run" / "checkpoint.pt", map_location="cpu", weights_only=True)["rng"][0]
    assert [torch.equal(a, b) for a, b in zip(saved["torch_cuda"], states)] == [True, True]
    pretrain(synthetic_encoded, tmp_path / "run", resume=True, **args)
    assert len(restored) == 2 and all(torch.equal(a, b) for a, b in zip(restored, states))


def test_cuda_generators_on_a_machine_without_cuda_are_refused(monkeypatch):
    from rpt_torchrl.train.checkpoint import rng_state, set_rng_state

    _fake_cuda(monkeypatch, [torch.zeros(16, dtype=torch.uint8)], [])
    state = rng_state()
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(CheckpointError, match=r"random state of 1 CUDA device\(s\), this machine has 0"):
        set_rng_state(state)


def test_checkpoints_from_before_device_generators_still_resume():
    import random

    import numpy as np

    from rpt_torchrl.train.checkpoint import set_rng_state

    # the layout rpt_torchrl wrote before GlobalRNGState: "torch" for the CPU generator, lists for tuples
    torch.manual_seed(5)
    expected = torch.rand(3)
    torch.manual_seed(5)
    name, keys, pos, has_gauss, gauss = np.random.get_state()
    version, internal, py_gauss = random.getstate()
    old = {"python": [version, list(internal), py_gauss], "torch": torch.get_rng_state(),
           "numpy": [name, torch.from_numpy(keys.astype(np.int64)), int(pos), int(has_gauss), float(gauss)]}
    torch.manual_seed(123)
    set_rng_state(old)
    assert torch.equal(torch.rand(3), expected)


def test_one_checkpoint_error_class():
    import pathlib

    import rpt_torchrl
    from rpt_torchrl import errors, vision

    assert CheckpointError is errors.CheckpointError is vision.CheckpointError
    root = pathlib.Path(rpt_torchrl.__file__).parent
    defining = [p.relative_to(root).as_posix() for p in root.rglob("*.py") if "class CheckpointError" in p.read_text()]
    assert defining == ["errors.py"]


# -- one optimizer recipe and one loop ----------------------------------------------------------------

def test_one_param_group_rule_for_rpt_and_mae():
    from rpt_torchrl.train.optim import param_groups
    from rpt_torchrl.vision import MAE, ViTEncoder

    def names(module, groups):
        ids = {id(p): n for n, p in module.named_parameters()}
        return [sorted(ids[id(p)] for p in g["params"]) for g in groups]

    rpt = build_model(TINY.replace(latent_dim=16)).net
    decay, no_decay = names(rpt, param_groups(rpt.named_parameters(), 0.01))
    assert "tokenizer.encoders.hand.weight" in decay
    assert {"tokenizer.mask_token", "tokenizer.pos_embed"} <= set(no_decay)
    mae = MAE(ViTEncoder(embed_dim=32, depth=1, num_heads=2, image_size=32, patch_size=8), decoder_dim=16,
              decoder_depth=1, decoder_heads=2)
    decay, no_decay = names(mae, param_groups(mae.named_parameters(), 0.05))
    assert {"mask_token", "encoder.cls_token"} <= set(no_decay) and "encoder.patch_embed.proj.weight" in decay
    assert "encoder.pos_embed" not in decay + no_decay  # fixed sin-cos: not trained


def test_fused_adamw_is_the_same_update_and_a_resumed_run_keeps_its_kernel():
    from rpt_torchrl.train.optim import make_optimizer

    def trained(fused, steps=5):
        torch.manual_seed(0)
        net = torch.nn.Sequential(torch.nn.Linear(6, 16), torch.nn.LayerNorm(16), torch.nn.Linear(16, 2))
        opt = make_optimizer(net.named_parameters(), lr=1e-2, weight_decay=0.01, fused=fused)
        for _ in range(steps):
            opt.zero_grad()
            net(torch.randn(32, 6)).square().mean().backward()
            opt.step()
        return net, opt

    (fused_net, fused_opt), (loop_net, loop_opt) = trained(None), trained(False)
    assert fused_opt.param_groups[0]["fused"] and not loop_opt.param_groups[0]["fused"]
    gaps = [(a - b).abs().max().item() for a, b in zip(fused_net.parameters(), loop_net.parameters())]
    assert 0 < max(gaps) < 1e-5  # other rounding, the same update
    # A checkpoint from the per-tensor loop resumes with it, so an old run goes on to the bit.
    resumed = make_optimizer(loop_net.named_parameters(), lr=1e-2, weight_decay=0.01)
    resumed.load_state_dict(loop_opt.state_dict())
    assert not resumed.param_groups[0]["fused"]
    frozen = torch.nn.Linear(2, 2).requires_grad_(False)  # nothing to train: no device to choose a kernel for
    assert not make_optimizer(frozen.named_parameters(), lr=1e-2, weight_decay=0.0).param_groups[0]["fused"]


def test_train_config_records_new_fields_only_when_set():
    old_fields = {"epochs", "batch_size", "lr", "weight_decay", "warmup_epochs", "grad_clip", "val_fraction",
                  "val_every", "seed", "bf16", "logger", "log_every"}
    assert set(TrainConfig().to_dict()) == old_fields  # runs recorded before betas/schedule keep their identity
    assert TrainConfig(betas=(0.9, 0.95)).to_dict()["betas"] == (0.9, 0.95)
    with pytest.raises(ValueError, match="schedule='step' is unknown"):
        TrainConfig(schedule="step")


def test_two_updates_resume_exactly(tmp_path):
    from rpt_torchrl.train import Trainer, Update

    def run(out, stop_after=None, resume=False):
        torch.manual_seed(0)
        a, b = torch.nn.Linear(3, 1), torch.nn.Linear(3, 1)
        x = torch.randn(64, 3)
        steps = []

        def loss(batch):
            return {"loss_a": (a(batch) - 1).pow(2).mean(), "loss_b": (b(batch) + a(batch).detach()).pow(2).mean()}

        trainer = Trainer(
            kind="demo", loss_module=loss, sample=lambda: x[torch.randint(64, (8,))], steps_per_epoch=5,
            config=TrainConfig(epochs=2, warmup_epochs=0.5, logger="none"), out=out, identity={"demo": 1},
            updates=[Update(a.named_parameters(), loss_keys=["loss_a"], name="a"),
                     Update(b.named_parameters(), loss_keys=["loss_b"], every=3, name="b", after=lambda: steps.append(1))],
            model_state=lambda: {"a": a.state_dict(), "b": b.state_dict()},
            load_model_state=lambda s: (a.load_state_dict(s["a"]), b.load_state_dict(s["b"])), progress=False)
        trainer.restore(resume)
        trainer.run(stop_after=stop_after)
        return trainer.history, len(steps), b.weight.detach().clone()

    full, b_steps, weight = run(tmp_path / "full")
    assert b_steps == 4  # steps 0, 3, 6, 9
    run(tmp_path / "cut", stop_after=4)
    resumed, _, resumed_weight = run(tmp_path / "cut", resume=True)
    assert resumed == full and torch.equal(resumed_weight, weight)
    payload = load_checkpoint(tmp_path / "cut")
    assert set(payload["optimizer"]) == {"a", "b"}



class _Regression(torch.nn.Module):
    """A linear fit of the sum of the inputs: the loss module of the moving-average tests."""

    def __init__(self):
        super().__init__()
        self.net = torch.nn.Linear(3, 1)

    def forward(self, batch):
        return {"loss_mse": (self.net(batch) - batch.sum(-1, keepdim=True)).pow(2).mean()}


def _ema_run(out, *, ema, stop_after=None, resume=False, seen=None, steps=None):
    from rpt_torchrl.train import Trainer, Update

    torch.manual_seed(0)
    loss = _Regression()
    x = torch.randn(64, 3)
    trainer = Trainer(
        kind="demo", loss_module=loss, sample=lambda: x[torch.randint(64, (8,))], steps_per_epoch=5,
        config=TrainConfig(epochs=4, warmup_epochs=0, lr=0.05, logger="none", ema=ema), out=out,
        identity={"demo": 1}, updates=[Update(loss.net.named_parameters())], model_state=loss.net.state_dict,
        load_model_state=loss.net.load_state_dict, progress=False,
        on_step=(lambda step, _: steps.append(loss.net.weight.detach().clone())) if steps is not None else None,
        validate=(lambda: seen.append(loss.net.weight.detach().clone()) or {}) if seen is not None else None)
    trainer.restore(resume)
    trainer.run(stop_after=stop_after)
    return loss.net.weight.detach().clone()


def test_ema_is_what_validation_the_checkpoint_and_the_finished_model_hold_and_resume_is_exact(tmp_path):
    seen = []
    finished = _ema_run(tmp_path / "full", ema=0.9, seen=seen)
    raw = _ema_run(tmp_path / "plain", ema=None)
    payload = load_checkpoint(tmp_path / "full")
    assert torch.equal(payload["ema_raw"]["model.weight"], raw)  # the average never feeds back into training
    assert torch.equal(payload["model"]["weight"], seen[-1]) and torch.equal(finished, seen[-1])
    assert not torch.equal(seen[-1], raw)
    _ema_run(tmp_path / "cut", ema=0.9, stop_after=7)  # cut mid-epoch, then resumed
    assert torch.equal(_ema_run(tmp_path / "cut", ema=0.9, resume=True), finished)
    resumed = load_checkpoint(tmp_path / "cut")
    assert torch.equal(resumed["model"]["weight"], payload["model"]["weight"])
    assert torch.equal(resumed["ema_raw"]["model.weight"], raw)


def test_ema_a_save_after_the_finish_still_writes_the_raw_weights_and_the_average_is_part_of_the_identity(tmp_path):
    from rpt_torchrl.train import Trainer, Update

    raw = _ema_run(tmp_path / "plain", ema=None)
    torch.manual_seed(0)
    loss = _Regression()
    x = torch.randn(64, 3)
    trainer = Trainer(kind="demo", loss_module=loss, sample=lambda: x[torch.randint(64, (8,))], steps_per_epoch=5,
                      config=TrainConfig(epochs=4, warmup_epochs=0, lr=0.05, logger="none", ema=0.9),
                      out=tmp_path / "late", identity={"demo": 1}, updates=[Update(loss.net.named_parameters())],
                      model_state=loss.net.state_dict, load_model_state=loss.net.load_state_dict, progress=False)
    trainer.restore()
    trainer.run(checkpoint=False)  # as RL fine-tuning runs it, saving itself afterwards
    trainer.save()
    payload = load_checkpoint(tmp_path / "late")
    assert torch.equal(payload["ema_raw"]["model.weight"], raw)
    assert torch.equal(payload["model"]["weight"], loss.net.weight) and not torch.equal(loss.net.weight, raw)
    with pytest.raises(CheckpointError, match="ema"):  # an averaged run is not resumed without the average
        _ema_run(tmp_path / "late", ema=None, resume=True)


def test_ema_average_follows_its_definition(tmp_path):
    from rpt_torchrl.train.loop import ema_decay

    weights = []  # the raw weights after each step, from a run without the average
    _ema_run(None, ema=None, steps=weights)
    average = torch.zeros_like(weights[0])
    for step, w in enumerate(weights):
        average = average.lerp(w, 1 - ema_decay(step, max_decay=0.8))
    _ema_run(tmp_path / "ema", ema=0.8)
    assert torch.allclose(load_checkpoint(tmp_path / "ema")["model"]["weight"], average, atol=1e-6)
    assert ema_decay(0, max_decay=0.8) == 0.0 and len(weights) == 20


def test_ema_is_recorded_only_when_set_and_checked():
    assert "ema" not in TrainConfig().to_dict() and TrainConfig(ema=0.999).to_dict()["ema"] == 0.999
    with pytest.raises(ValueError, match="ema=1.0 must be a decay in"):
        TrainConfig(ema=1.0)
