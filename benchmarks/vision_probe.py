"""Are MAE latents informative? Ridge probe to object positions, trained encoder vs random init.

Features: the frozen latents of all cameras, concatenated; target: ("privileged",
"object_pos") flattened; train/test split by episode; closed-form ridge (rpt_torchrl.vision.probe).
The baseline is a randomly initialised encoder of the very same architecture (seeded).

    python benchmarks/vision_probe.py --encoder runs/vision/encoder.pt --data runs/data/pick runs/data/bin_pick
"""

from __future__ import annotations

import argparse
import time

import torch

from rpt_torchrl.vision import ViTEncoder, load_encoder
from rpt_torchrl.vision.probe import probe_dataset


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--encoder", required=True, help="ENCODER.pt or mvp:CHECKPOINT.pth")
    parser.add_argument("--data", nargs="+", required=True, help="dataset directories")
    parser.add_argument("--targets", nargs="+",
                        default=["object_pos", "object_pos:sorted", "object_pos:mean", "tcp_pos"],
                        help="privileged targets (NAME, NAME:sorted, NAME:mean; see probe.privileged_target)")
    parser.add_argument("--max-steps", type=int, default=3000, help="steps per dataset (even subsample)")
    parser.add_argument("--seed", type=int, default=0, help="random encoder's init and the episode split")
    parser.add_argument("--threads", type=int, default=None)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)

    trained, identity = load_encoder(args.encoder)
    torch.manual_seed(args.seed)
    random = ViTEncoder.from_arch(trained.arch, pool=trained.pool).eval()
    source = identity.get("source", {})
    print(f"encoder {identity['name']} sha256 {identity['sha256'][:12]}: {trained.extra_repr()}, "
          f"{source.get('steps_done', '?')} MAE steps")
    print(f"{'dataset':<24} {'target':<18} {'steps':>6} {'feat':>5} {'R2 trained':>11} {'R2 random':>10} "
          f"{'alpha t/r':>12} {'s':>5}")
    for path in args.data:
        start = time.perf_counter()
        res = probe_dataset(path, {"trained": trained, "random": random}, targets=args.targets,
                            max_steps=args.max_steps, mean=identity["mean"], std=identity["std"], seed=args.seed)
        seconds = time.perf_counter() - start
        for target, by_encoder in res.items():
            t, r = by_encoder["trained"], by_encoder["random"]
            print(f"{str(path):<24} {target:<18} {t['num_steps']:>6} {t['num_features']:>5} {t['r2']:>11.3f} "
                  f"{r['r2']:>10.3f} {t['alpha']:>5g}/{r['alpha']:<6g} {seconds:>5.0f}")

if __name__ == "__main__":
    main()
