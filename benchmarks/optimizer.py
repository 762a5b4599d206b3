"""AdamW's per-tensor loop against its fused kernel: the optimizer step alone, and a whole fine-tuning step.

Every training loop builds its optimizer with :func:`rpt_torchrl.train.make_optimizer`, which
takes the fused kernel where the parameters' device has one (``fused=None``); runs before
2026-12-24 took torch's default, the per-tensor loop on a CPU (``fused=False``). For each network
the project trains, at the sizes the ``small`` preset and the peer grids train (3 cameras of
384-dim latents, context 8 for RPT, chunks of 16), this prints the parameters, the optimizer step
with each kernel, and, for the fine-tuned arms, a whole training step as the loop runs it (a batch
of 64 windows cut by ``context_windows``, the loss, backward, gradient clipping, the step), the
kernels taking turns round by round so that both see the same load. The last column is the
largest difference of a weight between the two after ``--steps`` steps from the same start on the
same batches: the same update, rounded differently.

    python benchmarks/optimizer.py [--threads 1] [--steps 30] [--rounds 3]
"""

from __future__ import annotations

import argparse
import copy
import pathlib
import sys
import time

import torch
from tensordict import TensorDict

from rpt_torchrl.machine import cpu_description
from rpt_torchrl.models import MaskedSensorimotorModel, RPTConfig
from rpt_torchrl.models.normalization import flat_statistics
from rpt_torchrl.peers import build_peer
from rpt_torchrl.train.finetune import bc_loss, build_actor
from rpt_torchrl.train.optim import make_optimizer
from rpt_torchrl.train.windows import context_windows
from rpt_torchrl.vision.mae import MAEConfig

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from common import timed  # noqa: E402

LATENT_DIM, CAMERAS, CONTEXT, CHUNK, BATCH = 384, 3, 8, 16, 64
KERNELS = {"per-tensor": False, "fused": None}


def trajectories(episodes: int = 20, length: int = 80) -> TensorDict:
    """Encoded-dataset rows of the small preset's shapes (random values: speed does not depend on them)."""
    n = episodes * length
    return TensorDict({"observation": {"state": torch.randn(n, 8), "latent": torch.randn(n, CAMERAS, LATENT_DIM)},
                       "action": torch.randn(n, 8), "episode": torch.arange(episodes).repeat_interleave(length)}, [n])


def fine_tuned_arms(data: TensorDict) -> dict[str, tuple[torch.nn.Module, torch.nn.Module, int]]:
    """``{arm: (actor, loss, context)}`` as ``finetune`` builds them from scratch."""
    stats = {"latent": flat_statistics(data["observation", "latent"]),
             "state": flat_statistics(data["observation", "state"]), "action": flat_statistics(data["action"])}
    rpt, _ = build_actor("scratch", latent_dim=LATENT_DIM, statistics=stats, trainable="all",
                         model_config=RPTConfig(context_length=CONTEXT), chunk_size=CHUNK, encoder=None)
    arms = {"rpt": (rpt, bc_loss(rpt), CONTEXT)}
    for method in ("act", "diffusion"):
        actor, loss = build_peer(method, latent_dim=LATENT_DIM, n_cams=CAMERAS, chunk_size=CHUNK, statistics=stats)
        arms[method] = (actor, loss, 1)
    return arms


def optimizer_step_ms(module: torch.nn.Module, fused: bool | None, repeats: int) -> float:
    """Milliseconds of one AdamW step over ``module``'s parameters, with gradients in place."""
    module = copy.deepcopy(module)
    for p in module.parameters():
        p.grad = torch.randn_like(p)
    optimizer = make_optimizer(module.named_parameters(), lr=4e-4, weight_decay=0.01, fused=fused)
    return timed(optimizer.step, repeats)


def training_steps(arm: str, data: TensorDict, fused: bool | None, steps: int,
                   seed: int = 0) -> tuple[float, torch.nn.Module]:
    """Seconds per fine-tuning step of a freshly built ``arm`` (the loop's: sample, loss, backward, clip
    at 1.0, step) and the trained actor. Every call starts from the same weights, batches and noise."""
    torch.manual_seed(seed)
    actor, loss, context = fine_tuned_arms(data)[arm]
    params = [(n, p) for n, p in actor.named_parameters() if p.requires_grad]
    optimizer = make_optimizer(params, lr=4e-4, weight_decay=0.01, fused=fused)
    generator = torch.Generator().manual_seed(seed)
    start = time.perf_counter()
    for _ in range(steps):
        batch = context_windows(data, torch.randint(len(data), (BATCH,), generator=generator), context=context,
                                chunk=CHUNK)
        total = sum(v for k, v in loss(batch).items() if k.startswith("loss_"))
        optimizer.zero_grad(set_to_none=True)
        total.backward()
        torch.nn.utils.clip_grad_norm_([p for _, p in params], 1.0)
        optimizer.step()
    return (time.perf_counter() - start) / steps, actor


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the grids' jobs run one each)")
    parser.add_argument("--steps", type=int, default=30, help="training steps a round and kernel")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--repeats", type=int, default=50, help="optimizer steps timed alone")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    data = trajectories()
    torch.manual_seed(0)
    arms = fine_tuned_arms(data)
    pretrained = {"rpt pre-training": MaskedSensorimotorModel(RPTConfig(latent_dim=LATENT_DIM, context_length=CONTEXT)),
                  "MAE (small preset)": MAEConfig(image_size=64, patch_size=8, depth=6, pool="keypoints").build_model()}
    print(f"{cpu_description()}; torch {torch.__version__}, {torch.get_num_threads()} thread(s); batch {BATCH}, "
          f"{CAMERAS} x {LATENT_DIM}-dim latents, chunk {CHUNK}")
    print("| network | parameters | tensors | AdamW step per-tensor ms | fused ms | x | training step per-tensor ms "
          "| fused ms | x | optimizer share (per-tensor) | max weight gap |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, module in [*((f"{arm} fine-tuning", actor) for arm, (actor, _, _) in arms.items()), *pretrained.items()]:
        trained = [p for p in module.parameters() if p.requires_grad]
        alone = {k: optimizer_step_ms(module, fused, args.repeats) for k, fused in KERNELS.items()}
        row = [name, f"{sum(p.numel() for p in trained):,}", str(len(trained)), f"{alone['per-tensor']:.2f}",
               f"{alone['fused']:.2f}", f"{alone['per-tensor'] / alone['fused']:.1f}"]
        arm = name.removesuffix(" fine-tuning")
        if arm in arms:
            step = {k: [] for k in KERNELS}
            nets = {}
            for _ in range(args.rounds):
                for kernel, fused in KERNELS.items():
                    seconds, nets[kernel] = training_steps(arm, data, fused, args.steps)
                    step[kernel].append(seconds * 1e3)
            per, fused_ms = min(step["per-tensor"]), min(step["fused"])
            def largest_gap(a: torch.nn.Module, b: torch.nn.Module) -> float:
                return max((x - y).abs().max().item() for x, y in zip(a.parameters(), b.parameters()))

            if largest_gap(nets["per-tensor"], arms[arm][0]) == 0:  # the same start as training_steps' seed
                raise RuntimeError(f"{arm}: the optimizer did not update the weights; the timing is not of training.")
            gap = largest_gap(nets["per-tensor"], nets["fused"])
            row += [f"{per:.1f}", f"{fused_ms:.1f}", f"{per / fused_ms:.2f}", f"{alone['per-tensor'] / per:.0%}",
                    f"{gap:.1e}"]
        else:
            row += ["–"] * 5
        print("| " + " | ".join(row) + " |")


if __name__ == "__main__":
    main()
