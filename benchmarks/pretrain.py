"""Pre-training throughput of the default RPT model: tokens/s and model FLOP/s, fp32 vs bf16.

Compares the training step (forward, backward, AdamW) with the CPU's measured matmul peak
(a large square matmul, in the same run and precision) and prints one table.

    python benchmarks/pretrain.py [--batch 64] [--context 16] [--steps 10] [--compile]
"""

from __future__ import annotations

import argparse
import time

import torch
from tensordict import TensorDict

from rpt_torchrl.models import MaskedSensorimotorModel, RPTConfig
from rpt_torchrl.objectives import MaskedPredictionLoss
from rpt_torchrl.train.optim import make_optimizer


def matmul_peak(dtype: torch.dtype, n: int = 1024, seconds: float = 2.0) -> float:
    """FLOP/s of square matmuls in ``dtype``, repeated for about ``seconds``."""
    a, b = torch.randn(n, n, dtype=dtype), torch.randn(n, n, dtype=dtype)
    a @ b
    start, count = time.perf_counter(), 0
    while time.perf_counter() - start < seconds:
        a @ b
        count += 1
    return 2 * n**3 * count / (time.perf_counter() - start)


def model_flops_per_step(cfg: RPTConfig, batch: int, steps: int) -> float:
    """Matmul FLOPs of one training step (backward = 2x forward): encoders, trunk, heads, attention."""
    d, hidden, m = cfg.hidden_dim, int(cfg.hidden_dim * cfg.mlp_ratio), cfg.num_modalities
    io = len(cfg.cameras) * cfg.latent_dim + cfg.state_dim + cfg.action_dim
    macs_per_step = m * cfg.num_blocks * (4 * d * d + 2 * d * hidden) + 2 * io * d  # trunk + encoders + heads
    attention = cfg.num_blocks * 2 * (steps * m) ** 2 * d  # QK^T and AV, per window
    return 3 * 2 * (batch * steps * macs_per_step + batch * attention)


def bench(cfg: RPTConfig, batch: int, steps: int, n: int, bf16: bool, compile_model: bool) -> float:
    torch.manual_seed(0)
    model = MaskedSensorimotorModel(cfg)
    if compile_model:
        model.net = torch.compile(model.net)
    loss = MaskedPredictionLoss(model)
    opt = make_optimizer(loss.named_parameters(), lr=4e-4, weight_decay=0.01)  # the loop's (fused on a CPU)
    td = TensorDict({
        "observation": {"latent": torch.randn(batch, steps, len(cfg.cameras), cfg.latent_dim),
                        "state": torch.randn(batch, steps, 8)},
        "action": torch.randn(batch, steps, 8)}, [batch, steps])

    def step():
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            out = loss(td.clone())
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()

    step()  # warm-up
    start = time.perf_counter()
    for _ in range(n):
        step()
    return (time.perf_counter() - start) / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--batch", type=int, default=64, help="windows per step")
    parser.add_argument("--context", type=int, default=16)
    parser.add_argument("--latent-dim", type=int, default=192, help="vit_tiny latents; 384 for ViT-S")
    parser.add_argument("--steps", type=int, default=5)
    parser.add_argument("--compile", action="store_true", help="also time torch.compile")
    args = parser.parse_args()
    cfg = RPTConfig(latent_dim=args.latent_dim, context_length=args.context)
    flops = model_flops_per_step(cfg, args.batch, args.context)
    tokens = args.batch * args.context * cfg.num_modalities
    print(f"RPT default (hidden {cfg.hidden_dim}, {cfg.num_blocks} blocks), context {args.context}, batch "
          f"{args.batch} windows = {tokens} tokens/step, {flops / 1e9:.2f} GFLOP/step, torch threads "
          f"{torch.get_num_threads()}")
    print(f"{'precision':<16}{'ms/step':>10}{'tokens/s':>12}{'GFLOP/s':>10}{'peak GFLOP/s':>14}{'of peak':>9}")
    variants = [("fp32", False, False), ("bf16 autocast", True, False)]
    if args.compile:
        variants += [("fp32 compiled", False, True), ("bf16 compiled", True, True)]
    peaks = {False: matmul_peak(torch.float32), True: matmul_peak(torch.bfloat16)}
    for name, bf16, comp in variants:
        seconds = bench(cfg, args.batch, args.context, args.steps, bf16, comp)
        rate = flops / seconds
        print(f"{name:<16}{seconds * 1e3:>10.1f}{tokens / seconds:>12.0f}{rate / 1e9:>10.1f}"
              f"{peaks[bf16] / 1e9:>14.1f}{rate / peaks[bf16]:>9.0%}")


if __name__ == "__main__":
    main()
