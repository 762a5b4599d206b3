"""Every GPU stage of the ``full`` preset, side by side in one run, and what ``full`` would take.

On a CUDA device (random weights, synthetic inputs, nothing downloaded) it measures, each
through the code the pipeline runs (``Trainer.train_step``, ``LatentVisionTransform``,
``to_device``):

* MAE training images/s at ``PRESETS["full"].mae`` (vit_small, 128 px, patch 16, batch 256),
  bf16 autocast (the CUDA default) and fp32;
* encoding images/s (``encode_dataset``'s batch of 256 steps x 3 cameras, fp32, uint8 frames
  through pinned memory, latents back on the CPU);
* RPT pre-training tokens/s at ``full``'s model and batch (1024 windows of 16 steps), and its
  model FLOP/s (counted by ``torch.utils.flop_counter``) as a fraction of the bf16 peak: a bf16
  matmul of the trunk's MLP shape and a large square one, both measured in this run;
* fine-tuning steps/s of RPT's actor (``BCLoss``) and of TorchRL's ``ACTModel``
  (``ACTChunkNet``) on the same windows, batches drawn on the CPU as ``finetune`` draws them;
* the policy step (3 cameras encoded + actor) at batch 1 and at ``full``'s parallel envs, for
  RPT's ``ActionChunkActor`` and for ``ACTModel`` on the same inputs;

then prints an estimate of the ``full`` pipeline's stage times from these. Without a CUDA
device it prints one line saying so and exits 0. ``--smoke`` runs every measurement once at
toy sizes on the CPU (its numbers mean nothing): a check of the script itself.

    python benchmarks/gpu.py [--repeats 10] [--episode-steps 40] [--env-steps-per-s 26]
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import pathlib
import sys
from collections.abc import Callable

import torch

from rpt_torchrl.machine import cpu_description

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from common import timed  # noqa: E402


@dataclasses.dataclass(frozen=True)
class Sizes:
    """What is measured: ``full``'s sizes (or toy ones for ``--smoke``)."""

    mae: dict
    image_size: int
    model: dict
    batch_size: int
    workers: int
    peak_side: int = 8192
    pool_frames: int = 4096


def full_sizes() -> Sizes:
    from rpt_torchrl.pipeline import PRESETS

    p = PRESETS["full"]
    return Sizes(mae=dict(p.mae), image_size=p.image_size, model=dict(p.model), batch_size=p.batch_size,
                 workers=p.workers)


SMOKE = Sizes(mae=dict(arch="vit_tiny", image_size=32, patch_size=16, depth=1, batch_size=4, decoder_depth=1),
              image_size=32, model=dict(context_length=4, hidden_dim=16, num_heads=2, num_blocks=1, chunk_size=4),
              batch_size=8, workers=2, peak_side=64, pool_frames=16)


class Bench:
    """The device, a synchronizing timer and the FLOP counter."""

    def __init__(self, device: torch.device, repeats: int) -> None:
        self.device, self.repeats = device, repeats

    def sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize(self.device)

    def ms(self, fn: Callable[[], object]) -> float:
        """Milliseconds per call of ``fn``, the device's queue drained after each call."""
        return timed(lambda: (fn(), self.sync()), self.repeats)

    @staticmethod
    def flops(fn: Callable[[], object]) -> int:
        """Matmul and attention FLOPs of one call (forward and backward)."""
        from torch.utils.flop_counter import FlopCounterMode

        with FlopCounterMode(display=False) as counter:
            fn()
        return counter.get_total_flops()

    def matmul_flops_per_s(self, m: int, k: int, n: int) -> float:
        a = torch.randn(m, k, device=self.device, dtype=torch.bfloat16)
        b = torch.randn(k, n, device=self.device, dtype=torch.bfloat16)
        return 2 * m * k * n / (self.ms(lambda: a @ b) / 1e3)


def synthetic_encoded(episodes: int, steps: int, latent_dim: int, cameras: int = 3):
    """An in-memory encoded dataset (what ``load_encoded`` returns): ``episodes`` of ``steps``."""
    from tensordict import TensorDict

    from rpt_torchrl.keys import ACTION_KEY, EPISODE_KEY, LATENT_KEY, STATE_KEY

    n = episodes * steps
    g = torch.Generator().manual_seed(0)
    return TensorDict({LATENT_KEY: torch.randn(n, cameras, latent_dim, generator=g),
                       STATE_KEY: torch.randn(n, 8, generator=g), ACTION_KEY: torch.randn(n, 8, generator=g),
                       EPISODE_KEY: torch.arange(episodes).repeat_interleave(steps)}, [n])


def trainer(loss_module, parameters, sample, config, device):
    from rpt_torchrl.train.distributed import DistInfo
    from rpt_torchrl.train.loop import Trainer, Update

    # one long epoch: the schedule never ends while we time
    return Trainer(kind="bench", loss_module=loss_module, sample=sample, steps_per_epoch=10**6, config=config,
                   updates=[Update(parameters)], progress=False, dist_info=DistInfo(device=device))


def measure_mae(b: Bench, s: Sizes, *, bf16: bool) -> dict[str, float]:
    from tensordict import TensorDict

    from rpt_torchrl.device import to_device
    from rpt_torchrl.vision.mae import MAE, MAEConfig, MAELoss, normalize_frames

    config = MAEConfig(**s.mae)
    model = MAE(config.build_encoder(), decoder_dim=config.decoder_dim, decoder_depth=config.decoder_depth,
                decoder_heads=config.decoder_heads, mask_ratio=config.mask_ratio,
                norm_pix_loss=config.norm_pix_loss).to(b.device)
    generator = torch.Generator().manual_seed(0)  # pretrain_mae's: CPU masks, as in a real run
    pool = torch.randint(0, 256, (s.pool_frames, s.image_size, s.image_size, 3), dtype=torch.uint8)

    def sample():  # a random gather of uint8 frames (the memmap read itself is not timed), then pretrain_mae's path
        frames = pool[torch.randint(len(pool), (config.batch_size,), generator=generator)]
        return TensorDict({"pixels": normalize_frames(to_device(frames, b.device))}, [config.batch_size])

    run = trainer(MAELoss(model, generator=generator), model.named_parameters(), sample,
                  config.train_config(bf16=bf16), b.device)
    ms = b.ms(run.train_step)
    flops = b.flops(run.train_step)
    return {"ms": ms, "images_per_s": config.batch_size / (ms / 1e3), "flops": flops, "batch": config.batch_size}


def measure_encoding(b: Bench, s: Sizes, steps: int = 256) -> dict[str, float]:
    from tensordict import TensorDict

    from rpt_torchrl.device import to_device
    from rpt_torchrl.keys import CAMERAS, LATENT_KEY, image_key
    from rpt_torchrl.vision import LatentVisionTransform
    from rpt_torchrl.vision.mae import MAEConfig

    encoder = MAEConfig(**s.mae).build_encoder().eval()
    transform = LatentVisionTransform(encoder, in_keys=[image_key(c) for c in CAMERAS]).to(b.device)
    size = s.image_size
    rows = TensorDict({image_key(c): torch.randint(0, 256, (steps, size, size, 3), dtype=torch.uint8)
                       for c in CAMERAS}, [steps])
    ms = b.ms(lambda: transform(to_device(rows, b.device)).get(LATENT_KEY).cpu())
    return {"ms": ms, "images_per_s": steps * len(CAMERAS) / (ms / 1e3), "latent_dim": encoder.latent_dim}


def measure_pretrain(b: Bench, s: Sizes, data, *, bf16: bool) -> dict[str, float]:
    from rpt_torchrl.data.encoded import input_statistics
    from rpt_torchrl.device import to_device
    from rpt_torchrl.keys import LATENT_KEY
    from rpt_torchrl.models import RPTConfig
    from rpt_torchrl.objectives import MaskedPredictionLoss
    from rpt_torchrl.train import TrainConfig
    from rpt_torchrl.train.pretrain import build_model
    from rpt_torchrl.train.windows import window_buffer

    cfg = RPTConfig(**s.model, latent_dim=data.get(LATENT_KEY).shape[-1])
    torch.manual_seed(0)
    model = build_model(cfg, input_statistics(data)).to(b.device)
    loss = MaskedPredictionLoss(model).to(b.device)
    buffer = window_buffer(data, context=cfg.context_length, windows_per_batch=s.batch_size)
    config = TrainConfig(epochs=1, batch_size=s.batch_size, warmup_epochs=0, bf16=bf16, logger="none")
    run = trainer(loss, model.net.named_parameters(), lambda: to_device(buffer.sample(), b.device), config, b.device)
    ms = b.ms(run.train_step)
    tokens = s.batch_size * cfg.context_length * cfg.num_modalities
    return {"ms": ms, "tokens": tokens, "tokens_per_s": tokens / (ms / 1e3), "flops": b.flops(run.train_step),
            "cfg": cfg}


def measure_finetune(b: Bench, s: Sizes, data, method: str) -> dict[str, float]:
    from rpt_torchrl.data.encoded import input_statistics
    from rpt_torchrl.device import to_device, use_bf16
    from rpt_torchrl.keys import LATENT_KEY
    from rpt_torchrl.models import ActionChunkActor, RPTConfig
    from rpt_torchrl.peers import build_peer
    from rpt_torchrl.train import TrainConfig
    from rpt_torchrl.train.finetune import bc_loss
    from rpt_torchrl.train.windows import context_windows

    cfg = RPTConfig(**s.model, latent_dim=data.get(LATENT_KEY).shape[-1])
    stats = input_statistics(data)
    torch.manual_seed(0)
    if method == "rpt":  # moved as finetune moves them: the actor, then the loss on its parameters
        actor = ActionChunkActor(cfg)
        actor.net.set_statistics(stats)
        loss, context = bc_loss(actor.to(b.device)), cfg.context_length
    else:
        actor, loss = build_peer(method, latent_dim=cfg.latent_dim, n_cams=len(cfg.cameras),
                                 chunk_size=cfg.chunk_size, statistics=stats)
        actor.to(b.device)
        context = 1
    loss.to(b.device)
    n = data.shape[0]

    def sample():  # finetune's: windows gathered on the CPU, then moved
        rows = torch.randint(n, (s.batch_size,))
        return to_device(context_windows(data, rows, context=context, chunk=actor.chunk_size), b.device)

    bf16 = use_bf16(b.device)  # what finetune --device cuda runs
    config = TrainConfig(epochs=1, batch_size=s.batch_size, warmup_epochs=0, bf16=bf16, logger="none")
    run = trainer(loss, [(k, p) for k, p in actor.named_parameters() if p.requires_grad], sample, config, b.device)
    return {"ms": b.ms(run.train_step), "sample_ms": timed(sample, b.repeats), "precision": "bf16" if bf16 else "fp32"}


def measure_policy_step(b: Bench, s: Sizes, batch: int, latent_dim: int) -> dict[str, float]:
    """One env step's policy work for ``batch`` envs: frames to the device and encoded, the
    context shifted, the actor queried and the chunk brought back (fp32, as ``evaluate`` runs)."""
    from tensordict import TensorDict

    from rpt_torchrl.device import to_device
    from rpt_torchrl.keys import CAMERAS, image_key
    from rpt_torchrl.models import ActionChunkActor, RPTConfig
    from rpt_torchrl.peers import ACTChunkActor, ACTChunkNet
    from rpt_torchrl.vision import LatentVisionTransform
    from rpt_torchrl.vision.mae import MAEConfig

    torch.manual_seed(0)
    encoder = MAEConfig(**s.mae).build_encoder().eval()
    vision = LatentVisionTransform(encoder, in_keys=[image_key(c) for c in CAMERAS]).to(b.device)
    cfg = RPTConfig(**s.model, latent_dim=latent_dim)
    actors = {"rpt": ActionChunkActor(cfg).eval().to(b.device),
              "act": ACTChunkActor(ACTChunkNet(latent_dim=latent_dim, n_cams=len(CAMERAS),
                                               chunk_size=cfg.chunk_size)).eval().to(b.device)}
    size, t = s.image_size, cfg.context_length
    frames = TensorDict({image_key(c): torch.randint(0, 256, (batch, size, size, 3), dtype=torch.uint8)
                         for c in CAMERAS}, [batch])
    window = TensorDict({"context": {"latent": torch.zeros(batch, t, len(CAMERAS), latent_dim),
                                     "state": torch.zeros(batch, t, 8), "action": torch.zeros(batch, t, 8),
                                     "valid": torch.ones(batch, t, dtype=torch.bool)}}, [batch]).to(b.device)

    def encode():
        return vision(to_device(frames, b.device)).get(("observation", "latent"))

    out = {"encode_ms": b.ms(encode)}
    for name, actor in actors.items():
        def step(actor=actor):
            latent = encode()
            td = window.clone()  # SensorimotorContext's shift: drop the oldest step, append the new one
            td.set(("context", "latent"), torch.cat([td.get(("context", "latent"))[:, 1:], latent[:, None]], 1))
            return actor(td).get(("vla_action", "chunk")).cpu()

        with torch.no_grad():
            out[f"{name}_ms"] = b.ms(step)
    return out


def hours(seconds: float) -> str:
    return f"{seconds / 3600:.2f} h" if seconds >= 3600 else f"{seconds / 60:.1f} min"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=10, help="timed calls per measurement (after 3 warm-up calls)")
    parser.add_argument("--episode-steps", type=int, default=40,
                        help="steps per demonstration (the quick and small datasets average 40)")
    parser.add_argument("--eval-steps", type=int, default=100,
                        help="steps per evaluation episode (the task's limit: an upper bound)")
    parser.add_argument("--env-steps-per-s", type=float, default=26.0,
                        help="one CPU worker's env steps/s with 3 cameras at 128 px (benchmarks/RESULTS.md)")
    parser.add_argument("--smoke", action="store_true", help="toy sizes on the CPU: checks the script, not speed")
    args = parser.parse_args()
    if not args.smoke and not torch.cuda.is_available():
        print("benchmarks/gpu.py: no accelerator here (torch.cuda.is_available() is False); nothing measured.")
        return 0

    from rpt_torchrl.device import resolve_device
    from rpt_torchrl.pipeline import PRESETS

    device = resolve_device("cpu" if args.smoke else "cuda")
    s = SMOKE if args.smoke else full_sizes()
    b = Bench(device, 1 if args.smoke else args.repeats)
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "CPU (smoke run)"
    print(f"# {name}; host {cpu_description()}; torch {torch.__version__}; repeats {b.repeats}")

    mae = {p: measure_mae(b, s, bf16=p == "bf16") for p in ("bf16", "fp32")}
    encoding = measure_encoding(b, s)
    data = synthetic_encoded(64 if args.smoke else 400, max(args.episode_steps, s.model["context_length"] + 1),
                             encoding["latent_dim"])
    pretrain = {p: measure_pretrain(b, s, data, bf16=p == "bf16") for p in ("bf16", "fp32")}
    cfg = pretrain["bf16"]["cfg"]
    d, mlp = cfg.hidden_dim, int(cfg.hidden_dim * cfg.mlp_ratio)
    peak_same = b.matmul_flops_per_s(pretrain["bf16"]["tokens"], d, mlp)
    peak_square = b.matmul_flops_per_s(s.peak_side, s.peak_side, s.peak_side)
    finetune = {m: measure_finetune(b, s, data, m) for m in ("rpt", "act")}
    policy = {n: measure_policy_step(b, s, n, encoding["latent_dim"]) for n in (1, s.workers)}

    print("\n| stage | precision | ms/step | throughput | model TFLOP/s | of bf16 peak (same shape / square) |")
    print("| --- | --- | --- | --- | --- | --- |")
    for p, r in mae.items():
        print(f"| MAE {s.mae.get('arch')} {s.image_size} px / {s.mae.get('patch_size')}, batch {r['batch']} | {p} | "
              f"{r['ms']:.1f} | {r['images_per_s']:,.0f} images/s | {r['flops'] / r['ms'] / 1e9:.1f} | "
              f"— / {r['flops'] / (r['ms'] / 1e3) / peak_square:.0%} |")
    print(f"| encode 256 steps x 3 cameras | fp32 | {encoding['ms']:.1f} | {encoding['images_per_s']:,.0f} images/s "
          "| | |")
    for p, r in pretrain.items():
        rate = r["flops"] / (r["ms"] / 1e3)
        print(f"| RPT pre-training, {s.batch_size} windows x {cfg.context_length} steps | {p} | {r['ms']:.1f} | "
              f"{r['tokens_per_s']:,.0f} tokens/s | {rate / 1e12:.2f} | {rate / peak_same:.0%} / "
              f"{rate / peak_square:.0%} |")
    for m, r in finetune.items():
        print(f"| fine-tuning {m}, batch {s.batch_size} (CPU windows {r['sample_ms']:.1f} ms) | {r['precision']} | "
              f"{r['ms']:.1f} | "
              f"{1e3 / r['ms']:.1f} steps/s | | |")
    print(f"\nbf16 matmul peak: {peak_same / 1e12:.1f} TFLOP/s at the trunk's MLP shape "
          f"({pretrain['bf16']['tokens']} x {d} x {mlp}), {peak_square / 1e12:.1f} TFLOP/s at {s.peak_side}^3")
    print("\n| policy step (fp32) | envs | encode 3 cameras ms | + RPT actor ms | + TorchRL ACTModel ms |")
    print("| --- | --- | --- | --- | --- |")
    for n, r in policy.items():
        print(f"| {s.mae.get('arch')} {s.image_size} px + actor, context {cfg.context_length} | {n} | "
              f"{r['encode_ms']:.1f} | {r['rpt_ms']:.1f} | {r['act_ms']:.1f} |")

    # The full pipeline from these figures (PRESETS["full"]; the smoke run reuses full's lengths).
    p = PRESETS["full"]
    mae_steps = p.mae["steps"]
    pretrain_episodes = p.episodes * 2  # pick and bin_pick (pick's dataset also gives the demonstrations)
    steps_each = args.episode_steps
    frames = pretrain_episodes * steps_each * 3
    windows = round(pretrain_episodes * 0.9) * max(0, steps_each - cfg.context_length + 1)
    pre_steps = p.pretrain_epochs * math.ceil(windows / p.batch_size)
    ft_steps = p.finetune_epochs * math.ceil(p.demos * steps_each / p.batch_size)
    env_s = 1 / args.env_steps_per_s
    eval_batches = math.ceil(p.eval_episodes / p.workers) * args.eval_steps
    big = policy[s.workers]
    evaluate_s = eval_batches * (env_s + big["encode_ms"] / 1e3
                                 + (big["rpt_ms"] - big["encode_ms"]) / 1e3 / cfg.chunk_size)
    estimate = {
        "collect pick + bin_pick (CPU)": (pretrain_episodes * steps_each / (p.workers * args.env_steps_per_s),
                                          f"{pretrain_episodes} episodes x {steps_each} steps, {p.workers} workers at "
                                          f"{args.env_steps_per_s:g} env steps/s each"),
        "vision (MAE)": (mae_steps * mae["bf16"]["ms"] / 1e3, f"{mae_steps:,} bf16 steps"),
        "encode pick + bin_pick": (frames / encoding["images_per_s"], f"{frames:,} images"),
        "pretrain": (pre_steps * pretrain["bf16"]["ms"] / 1e3,
                     f"{pre_steps:,} bf16 steps ({p.pretrain_epochs} epochs of {windows:,} windows)"),
        "finetune rpt, and again scratch": (ft_steps * finetune["rpt"]["ms"] / 1e3, f"{ft_steps:,} bf16 steps"),
        "evaluate rpt, and again scratch": (evaluate_s, f"{p.eval_episodes} episodes of at most "
                                                        f"{args.eval_steps} steps on {p.workers} envs, the actor "
                                                        f"every {cfg.chunk_size}"),
        "finetune act (--arms ... act)": (ft_steps * finetune["act"]["ms"] / 1e3, f"{ft_steps:,} bf16 steps"),
    }
    print("\n| full pipeline stage | estimate | from |")
    print("| --- | --- | --- |")
    for stage, (seconds, basis) in estimate.items():
        print(f"| {stage} | {hours(seconds)} | {basis} |")
    default_arms = sum(v[0] for k, v in estimate.items() if "act" not in k.split()) \
        + estimate["finetune rpt, and again scratch"][0] + estimate["evaluate rpt, and again scratch"][0]
    print(f"\nfull with the default arms (rpt, scratch): about {hours(default_arms)} of stage time, "
          f"{hours(estimate['collect pick + bin_pick (CPU)'][0])} of it collection on the CPU")
    return 0


if __name__ == "__main__":
    sys.exit(main())
