"""The one device rule (``--device``), the device in each run's record, and cross-device checkpoints."""

import functools
import json
import pathlib
import re
import subprocess
import sys

import pytest
import torch
from tensordict import TensorDict

import rpt_torchrl
from rpt_torchrl.cli import main
from rpt_torchrl.device import resolve_device, to_device, use_bf16
from rpt_torchrl.models import RPTConfig
from rpt_torchrl.train import TrainConfig, load_checkpoint, load_pretrained, pretrain
from rpt_torchrl.train.distributed import init_distributed

TINY = RPTConfig(hidden_dim=16, num_heads=2, num_blocks=1, context_length=4, chunk_size=3)
ROOT = pathlib.Path(__file__).resolve().parents[1]


def tiny_train(**changes):
    return TrainConfig(**({"epochs": 1, "batch_size": 16, "warmup_epochs": 0.5, "val_fraction": 0.2,
                           "logger": "none"} | changes))


def fake_cuda(monkeypatch, count: int) -> None:
    """A machine with ``count`` CUDA devices, as far as the device rule can tell (0: none)."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: count > 0)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: count)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)


# -- the rule -----------------------------------------------------------------------------------

def test_auto_is_the_cuda_device_when_there_is_one_else_the_cpu(monkeypatch):
    fake_cuda(monkeypatch, 1)
    assert resolve_device("auto") == resolve_device(None) == resolve_device() == torch.device("cuda", 0)
    assert resolve_device("cuda") == resolve_device("cuda:0") == torch.device("cuda", 0)
    assert resolve_device("cpu") == torch.device("cpu")
    assert init_distributed(None).device == init_distributed().device == torch.device("cuda", 0)  # None: auto
    fake_cuda(monkeypatch, 0)
    assert resolve_device("auto") == resolve_device(None) == torch.device("cpu")
    assert init_distributed(None).device == torch.device("cpu")


def test_devices_are_taken_as_torch_devices_too(monkeypatch):
    assert resolve_device(torch.device("cpu")) == torch.device("cpu")
    fake_cuda(monkeypatch, 2)
    assert resolve_device(torch.device("cuda", 1)) == torch.device("cuda", 1)


@pytest.mark.parametrize("spec", ["gpu", "CPU", "cuda:x", "cuda:-1", "cuda0", "mps", ""])
def test_an_unknown_device_is_one_line_naming_the_option_and_the_fix(spec):
    with pytest.raises(ValueError) as err:
        resolve_device(spec)
    assert str(err.value) == f"--device {spec}: not a device; use auto, cpu, cuda or cuda:K."


def test_cuda_without_a_cuda_device_is_refused(monkeypatch):
    fake_cuda(monkeypatch, 0)
    for spec in ("cuda", "cuda:0"):
        with pytest.raises(ValueError, match=rf"^--device {spec}: no CUDA device here .*; use --device auto or cpu\.$"):
            resolve_device(spec)


def test_a_cuda_index_beyond_the_devices_is_refused(monkeypatch):
    fake_cuda(monkeypatch, 1)
    with pytest.raises(ValueError) as err:
        resolve_device("cuda:3")
    assert str(err.value) == "--device cuda:3: this machine has 1 CUDA device(s) (cuda:0); use --device auto or cpu."
    fake_cuda(monkeypatch, 2)
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    with pytest.raises(ValueError, match=r"has 2 CUDA device\(s\) \(cuda:0, cuda:1\)"):
        resolve_device(torch.device("cuda", 2))


def test_bf16_autocast_is_the_cuda_default_and_fp32_the_cpu_one():
    cpu, cuda = torch.device("cpu"), torch.device("cuda", 0)
    assert (use_bf16(cpu), use_bf16(cuda)) == (False, True)
    assert (use_bf16(cpu, True), use_bf16(cuda, False)) == (True, False)


def test_a_cpu_batch_stays_as_it_is():
    td = TensorDict({"x": torch.arange(3)}, [3])
    assert to_device(td, torch.device("cpu"))["x"].data_ptr() == td["x"].data_ptr()  # no copy


# -- the command line ---------------------------------------------------------------------------

class _Called(Exception):
    """Raised by a stand-in stage function: the command got that far, with these arguments."""


def _stand_in(*args, **kwargs):
    raise _Called(kwargs)


COMMANDS = {  # subcommand: (its smallest arguments, where its stage function lives, its name there)
    "pretrain-vision": (["--data", "d", "--out", "e.pt"], "rpt_torchrl.vision", "pretrain_mae"),
    "encode": (["--data", "d", "--encoder", "e.pt", "--out", "o"], "rpt_torchrl.vision", "encode_dataset"),
    "pretrain": (["--data", "d", "--out", "o"], "rpt_torchrl.train", "pretrain"),
    "finetune": (["--data", "d", "--init", "scratch", "--out", "o"], "rpt_torchrl.train.finetune", "finetune"),
    "evaluate": (["--policy", "p", "--task", "pick", "--out", "o"], "rpt_torchrl.evaluate", "evaluate"),
    "pipeline": (["--out", "o"], "rpt_torchrl.pipeline", "run_pipeline"),
}


@pytest.mark.parametrize("command", list(COMMANDS))
def test_every_stage_takes_device_cpu(command, monkeypatch, tmp_path):
    import importlib

    argv, module, name = COMMANDS[command]
    monkeypatch.chdir(tmp_path)
    where = importlib.import_module(module)
    # the stand-in keeps the signature: the command line takes its defaults from it
    monkeypatch.setattr(where, name, functools.wraps(getattr(where, name))(_stand_in))
    with pytest.raises(_Called) as called:
        main([command, *argv, "--device", "cpu"])
    kwargs = called.value.args[0]
    given = kwargs["dist_info"].device if command == "pretrain" else kwargs["device"]
    assert resolve_device(given) == torch.device("cpu")
    if command in ("pretrain", "finetune"):  # the CPU keeps fp32
        assert kwargs["train_config"].bf16 is False


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("spec, says", [("gpu", "not a device"), ("cuda:3", "no CUDA device here")])
def test_every_stage_refuses_a_bad_device_in_one_line(command, spec, says, monkeypatch, tmp_path, capsys):
    fake_cuda(monkeypatch, 0)
    monkeypatch.chdir(tmp_path)
    argv, _, _ = COMMANDS[command]
    assert main([command, *argv, "--device", spec]) == 2
    err = capsys.readouterr().err
    assert re.fullmatch(rf"rpt-torchrl {command}: error: --device {spec}: {says}[^\n]*\n", err), err
    assert list(tmp_path.iterdir()) == []  # refused before anything was read or written


def test_bf16_follows_the_device_unless_given(monkeypatch):
    from rpt_torchrl import cli

    args = cli.build_parser().parse_args(["finetune", "--data", "d", "--init", "scratch", "--out", "o"])
    assert args.bf16 is None and args.device == "auto"
    assert cli._train_config(args, torch.device("cpu")).bf16 is False
    assert cli._train_config(args, torch.device("cuda", 0)).bf16 is True
    args = cli.build_parser().parse_args(["finetune", "--data", "d", "--init", "scratch", "--out", "o", "--no-bf16"])
    assert cli._train_config(args, torch.device("cuda", 0)).bf16 is False


# -- the device in each run's record, never in its identity ---------------------------------------

def _json_mentions_device(value) -> bool:
    return '"device"' in json.dumps(value, default=str)


def test_training_runs_record_their_device_outside_their_identity(synthetic_encoded, tmp_path):
    from rpt_torchrl.train.finetune import finetune

    summary = pretrain(synthetic_encoded, tmp_path / "pre", model_config=TINY, train_config=tiny_train(),
                       progress=False, device="cpu")
    assert summary["device"] == "cpu"
    assert json.loads((tmp_path / "pre" / "summary.json").read_text())["device"] == "cpu"
    assert not _json_mentions_device(load_checkpoint(tmp_path / "pre")["identity"])
    summary = finetune(synthetic_encoded, tmp_path / "ft", init="scratch", model_config=TINY, episodes=4,
                       train_config=tiny_train(), progress=False, device="cpu")
    assert summary["device"] == "cpu" and json.loads((tmp_path / "ft" / "summary.json").read_text())["device"] == "cpu"
    assert not _json_mentions_device(load_checkpoint(tmp_path / "ft")["identity"])
    # the machine is recorded beside the device, and is no more part of the identity than it is
    from rpt_torchrl.machine import machine_description

    assert summary["machine"] == machine_description()
    assert "machine" not in json.dumps(load_checkpoint(tmp_path / "ft")["identity"], default=str)


def write_image_dataset(path: pathlib.Path, *, episodes: int = 2, length: int = 6, size: int = 32) -> pathlib.Path:
    """A tiny raw dataset with random camera frames (what ``collect`` writes, without rendering)."""
    from rpt_torchrl.data.format import FORMAT_VERSION, statistics, write_json_atomic
    from rpt_torchrl.keys import CAMERAS

    g = torch.Generator().manual_seed(0)
    n = episodes * length
    data = TensorDict({
        "observation": {"state": torch.randn(n, 8, generator=g),
                        "image": {c: torch.randint(0, 256, (n, size, size, 3), dtype=torch.uint8, generator=g)
                                  for c in CAMERAS}},
        "action": torch.randn(n, 8, generator=g), "episode": torch.arange(episodes).repeat_interleave(length)}, [n])
    path.mkdir(parents=True)
    data.memmap(path / "data-0")
    write_json_atomic(path / "meta.json", {
        "format_version": FORMAT_VERSION, "data_dir": "data-0", "task": "pick", "num_episodes": episodes,
        "num_steps": n, "cameras": list(CAMERAS), "image_size": size,
        "statistics": {"state": statistics(data["observation", "state"]), "action": statistics(data["action"])}})
    return path


def test_mae_and_encoding_record_their_device_and_keep_their_settings(tmp_path):
    from rpt_torchrl.pipeline import _mae_settings
    from rpt_torchrl.vision import MAEConfig, encode_dataset, load_encoder, pretrain_mae

    data = write_image_dataset(tmp_path / "pick")
    config = MAEConfig(depth=1, image_size=32, patch_size=16, steps=2, batch_size=4, decoder_depth=1, decoder_dim=16)
    result = pretrain_mae([data], tmp_path / "enc.pt", config, progress=False, run_dir=tmp_path / "mae", device="cpu")
    assert result["device"] == "cpu" and load_encoder(str(tmp_path / "enc.pt"))[1]["source"]["device"] == "cpu"
    assert not _json_mentions_device(load_checkpoint(tmp_path / "mae")["identity"])
    assert "device" not in _mae_settings(config)  # the pipeline's vision stage: same settings on any device
    meta = encode_dataset(data, tmp_path / "encoded", str(tmp_path / "enc.pt"), progress=False, device="cpu")
    assert meta["device"] == "cpu" and "device" not in meta["encoder"]
    assert encode_dataset(data, tmp_path / "encoded", str(tmp_path / "enc.pt"), progress=False) == meta  # done


def test_the_encoder_in_the_parent_process_sees_what_each_worker_sees():
    """batched_policy_env(device=...), evaluate's CUDA path, run here on the CPU: the workers render,
    LatentVisionTransform then SensorimotorContext run on the batched env, and the latents and
    windows equal those of the encoders in the workers (today's path), across a reset."""
    from torchrl.envs import TransformedEnv

    from rpt_torchrl.keys import CONTEXT_LATENT_KEY, CONTEXT_VALID_KEY
    from rpt_torchrl.policy import SensorimotorContext, batched_policy_env
    from rpt_torchrl.vision import LatentVisionTransform, ViTEncoder

    torch.manual_seed(0)
    encoder = ViTEncoder(embed_dim=16, depth=1, num_heads=2, image_size=32, patch_size=16)
    make = functools.partial(batched_policy_env, "pick", num_envs=2, episodes=2, seed=0, parallel=False,
                             encoder=encoder, context_length=3, cameras=("hand",), image_size=32, max_steps=3)
    rollouts = {}
    for device in (None, torch.device("cpu")):
        env = make(device=device)
        if device is not None:
            assert isinstance(env, TransformedEnv)
            assert [type(t) for t in env.transform] == [LatentVisionTransform, SensorimotorContext]
        torch.manual_seed(1)  # the same random actions
        rollouts[device] = env.rollout(5, break_when_any_done=False)
        env.close()
    worker, parent = rollouts.values()
    assert worker["is_init"][:, 3].all()  # the episodes restarted within the rollout
    for key in (("next", *CONTEXT_LATENT_KEY), ("next", *CONTEXT_VALID_KEY), ("next", "observation", "state")):
        torch.testing.assert_close(parent[key], worker[key], msg=str(key))


def test_the_encoder_in_the_parent_process_reads_the_frame_schedule_of_the_workers():
    """The same with a FrameSchedule: the workers render only the scheduled steps, the parent's
    LatentVisionTransform encodes only those, and the latents equal the workers' own."""
    from rpt_torchrl.envs.frames import FrameSchedule
    from rpt_torchrl.keys import LATENT_KEY, RENDERED_KEY
    from rpt_torchrl.policy import batched_policy_env
    from rpt_torchrl.vision import ViTEncoder

    torch.manual_seed(0)
    encoder = ViTEncoder(embed_dim=16, depth=1, num_heads=2, image_size=32, patch_size=16)
    make = functools.partial(batched_policy_env, "pick", num_envs=2, episodes=2, seed=0, parallel=False,
                             encoder=encoder, context_length=3, cameras=("hand",), image_size=32, max_steps=5,
                             frame_schedule=FrameSchedule(interval=4, context=1))
    rollouts = []
    for device in (None, torch.device("cpu")):
        env = make(device=device)
        torch.manual_seed(1)
        rollouts.append(env.rollout(8, break_when_any_done=False))
        env.close()
    worker, parent = rollouts
    rendered = worker["next", *RENDERED_KEY].squeeze(-1)
    assert rendered.tolist() == [[False, False, False, True, False, False, False, False]] * 2  # reset after step 5
    torch.testing.assert_close(parent["next", *LATENT_KEY], worker["next", *LATENT_KEY])
    assert worker["next", *LATENT_KEY][rendered].abs().sum() > 0 and not worker["next", *LATENT_KEY][~rendered].any()


# -- checkpoints across devices -----------------------------------------------------------------

@pytest.mark.skipif(torch.cuda.is_available(), reason="a CUDA machine reads cuda:0 files anyway")
def test_files_written_on_a_gpu_load_on_the_cpu(synthetic_encoded, tmp_path, monkeypatch):
    import torch.serialization

    from rpt_torchrl.train.finetune import finetune, load_actor
    from rpt_torchrl.vision import ViTEncoder, load_encoder, save_encoder

    # Files written now say their tensors were on cuda:0, as a GPU run's do: loading one on this
    # CPU-only machine needs map_location.
    monkeypatch.setattr(torch.serialization, "location_tag", lambda storage: "cuda:0")
    args = dict(model_config=TINY, train_config=tiny_train(epochs=2), progress=False)
    pretrain(synthetic_encoded, tmp_path / "pre", stop_after=2, **args)
    finetune(synthetic_encoded, tmp_path / "ft", init="scratch", episodes=4, **args)
    save_encoder(tmp_path / "enc.pt", ViTEncoder(embed_dim=16, depth=1, num_heads=2, image_size=32, patch_size=16))
    monkeypatch.undo()  # this machine writes CPU files again
    with pytest.raises(RuntimeError, match="CUDA"):  # what a loader without map_location meets
        torch.load(tmp_path / "enc.pt", weights_only=True)
    assert load_pretrained(tmp_path / "pre").net.config.hidden_dim == 16
    assert load_actor(tmp_path / "ft")[0].chunk_size == 3
    assert load_encoder(str(tmp_path / "enc.pt"))[0].embed_dim == 16
    assert pretrain(synthetic_encoded, tmp_path / "pre", resume=True, **args)["finished"]  # and so does --resume


def test_every_torch_load_in_the_package_maps_to_the_cpu():
    import ast

    package = pathlib.Path(rpt_torchrl.__file__).parent
    calls = []
    for path in sorted(package.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "load"
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == "torch"):
                where = f"{path.relative_to(package).as_posix()}:{node.lineno}"
                calls.append(where)
                mapped = [k for k in node.keywords if k.arg == "map_location"]
                assert mapped and ast.literal_eval(mapped[0].value) == "cpu", f"{where}: no map_location='cpu'"
    assert len(calls) >= 2, calls  # the training checkpoint and the encoder file readers


# -- the GPU benchmark ----------------------------------------------------------------------------

@pytest.mark.skipif(torch.cuda.is_available(), reason="with a GPU the script measures (minutes)")
def test_the_gpu_benchmark_says_there_is_no_accelerator_and_exits_0():
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / "gpu.py")], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.strip().splitlines() == [
        "benchmarks/gpu.py: no accelerator here (torch.cuda.is_available() is False); nothing measured."]
