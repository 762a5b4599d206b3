"""Encoder throughput on this machine: images/s per architecture, and ms per policy step.

Randomly initialised encoders (speed does not depend on the weights), inputs of 3 cameras:
one policy step (3 images) and a batch of steps (3 x N images), fp32 and bf16 autocast; then
the milliseconds of one 3-camera policy step through ``LatentVisionTransform`` (uint8 64 px
frames -> stack -> [0, 1] -> resize -> normalize -> ViT -> [3, D]).

    python benchmarks/encode.py [--threads N] [--quick]
"""

from __future__ import annotations

import argparse
import contextlib
import time

import torch
from tensordict import TensorDict

from rpt_torchrl.keys import CAMERAS, image_key
from rpt_torchrl.vision import LatentVisionTransform, ViTArch, ViTEncoder

# (label, arch name, image size, patch, depth override, steps in the batched case)
CASES = [
    ("vit_tiny", "vit_tiny", 64, 8, None, 64),
    ("vit_tiny d6 (pretrain-vision default)", "vit_tiny", 64, 8, 6, 64),
    ("vit_tiny", "vit_tiny", 128, 16, None, 64),
    ("vit_tiny", "vit_tiny", 128, 8, None, 16),
    ("vit_small", "vit_small", 224, 16, None, 8),
    ("vit_base", "vit_base", 224, 16, None, 4),
]


def build(name: str, size: int, patch: int, depth: int | None) -> ViTEncoder:
    torch.manual_seed(0)
    enc = ViTEncoder.from_name(name, image_size=size, patch_size=patch)
    if depth is not None:
        enc = ViTEncoder.from_arch(ViTArch(**(enc.arch.to_dict() | {"depth": depth})))
    return enc.eval()


def timed(fn, *, min_seconds: float, max_reps: int = 50) -> float:
    """Median seconds of ``fn()`` after one warm-up call."""
    fn()
    times = []
    start = time.perf_counter()
    while len(times) < max_reps and (time.perf_counter() - start < min_seconds or len(times) < 3):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    times.sort()
    return times[len(times) // 2]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    parser.add_argument("--quick", action="store_true", help="shorter timings, fp32 only")
    parser.add_argument("--min-seconds", type=float, default=2.0, help="time spent per measurement")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    dtypes = ["fp32"] if args.quick else ["fp32", "bf16"]
    min_s = 0.5 if args.quick else args.min_seconds
    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, 3 cameras")
    print(f"{'encoder':<38} {'px':>4} {'patch':>5} {'tokens':>6} {'params':>7} {'dtype':>5} "
          f"{'step img/s':>10} {'ms/step':>8} {'batch':>6} {'batch img/s':>11}")
    for label, name, size, patch, depth, steps in CASES:
        enc = build(name, size, patch, depth)
        params = sum(p.numel() for p in enc.parameters()) / 1e6
        one = torch.randn(3, 3, size, size)
        many = torch.randn(3 * steps, 3, size, size)
        for dtype in dtypes:
            ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if dtype == "bf16" else contextlib.nullcontext

            def run(x):
                with torch.inference_mode(), ctx():
                    enc(x)

            t_one = timed(lambda: run(one), min_seconds=min_s)
            t_many = timed(lambda: run(many), min_seconds=min_s, max_reps=5)
            print(f"{label:<38} {size:>4} {patch:>5} {enc.arch.num_patches:>6} {params:>6.1f}M {dtype:>5} "
                  f"{3 / t_one:>10.1f} {t_one * 1e3:>8.1f} {'3x' + str(steps):>6} {3 * steps / t_many:>11.1f}",
                  flush=True)

    print("\nLatentVisionTransform, one policy step: 3 cameras of uint8 64x64 frames -> [3, D] (fp32)")
    print(f"{'encoder':<38} {'px':>4} {'patch':>5} {'ms/step':>8}")
    for label, name, size, patch, depth, _ in CASES:
        if size == 128 and patch == 8:
            continue
        t = LatentVisionTransform(build(name, size, patch, depth))
        td = TensorDict({"observation": {"image": {
            cam: torch.randint(0, 256, (64, 64, 3), dtype=torch.uint8) for cam in CAMERAS}}}, [])
        keys = [image_key(c) for c in CAMERAS]
        seconds = timed(lambda: t(td.select(*keys).clone()), min_seconds=min_s)
        print(f"{label:<38} {size:>4} {patch:>5} {seconds * 1e3:>8.1f}", flush=True)


if __name__ == "__main__":
    main()
