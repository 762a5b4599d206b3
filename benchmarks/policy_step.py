"""Milliseconds per policy step on this CPU, split into its parts.

One step of an RPT policy in the env: encode the 3 camera frames (``LatentVisionTransform``),
shift the context window (``SensorimotorContext``), and run the chunk actor (default RPT trunk,
context 16) — the actor is queried every step here (``replan_interval=1`` / temporal
ensembling; with the paper's open-loop 16-step chunks its share is divided by 16). Rendering
and physics are not included (see ``benchmarks/env_step.py``). Random weights: speed does not
depend on them.

    python benchmarks/policy_step.py [--repeats 30] [--threads N]
"""

from __future__ import annotations

import argparse
import pathlib
import sys

import torch
from tensordict import TensorDict

from rpt_torchrl.keys import CAMERAS, LATENT_KEY, image_key
from rpt_torchrl.models import ActionChunkActor, RPTConfig
from rpt_torchrl.vision import LatentVisionTransform, ViTEncoder

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from common import timed  # noqa: E402

CASES = [("vit_tiny", 64, 8), ("vit_small", 224, 16)]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--repeats", type=int, default=30)
    parser.add_argument("--threads", type=int, default=0)
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    print(f"torch threads {torch.get_num_threads()}; actor: RPT default (hidden 192, 4 blocks), context 16, chunk 16")
    print(f"{'encoder':<10}{'px':>5}{'patch':>6}{'encode ms':>11}{'context ms':>12}{'actor ms':>10}{'total ms':>10}"
          f"{'encode':>8}{'context':>9}{'actor':>7}")
    for name, size, patch in CASES:
        torch.manual_seed(0)
        encoder = ViTEncoder.from_name(name, image_size=size, patch_size=patch).eval()
        vision = LatentVisionTransform(encoder, in_keys=[image_key(c) for c in CAMERAS])
        frames = TensorDict({image_key(c): torch.randint(0, 256, (size, size, 3), dtype=torch.uint8) for c in CAMERAS}, [])
        encode_ms = timed(lambda: vision(frames.clone()), args.repeats)

        latent_dim = encoder.embed_dim
        ctx = {k: torch.zeros(16, *shape) for k, shape in (("latent", (3, latent_dim)), ("state", (8,)), ("action", (8,)))}
        step = TensorDict({"context": {**ctx, "valid": torch.ones(16, dtype=torch.bool)}, "action": torch.zeros(8)}, [])
        new = TensorDict({LATENT_KEY: torch.zeros(3, latent_dim), ("observation", "state"): torch.zeros(8)}, [])

        def shift():  # what SensorimotorContext._step does per env step
            out = {}
            for key, obs in (("latent", new[LATENT_KEY]), ("state", new["observation", "state"])):
                out[key] = torch.cat([step["context", key][1:], obs[None]], 0)
            out["action"] = torch.cat([step["context", "action"][1:-1], step["action"][None], torch.zeros(1, 8)], 0)
            out["valid"] = torch.cat([step["context", "valid"][1:], torch.ones(1, dtype=torch.bool)])
            return out

        context_ms = timed(shift, args.repeats)
        actor = ActionChunkActor(RPTConfig(latent_dim=latent_dim)).eval()
        batch = step.unsqueeze(0)
        with torch.no_grad():
            actor_ms = timed(lambda: actor(batch.clone()), args.repeats)
        total = encode_ms + context_ms + actor_ms
        print(f"{name:<10}{size:>5}{patch:>6}{encode_ms:>11.1f}{context_ms:>12.2f}{actor_ms:>10.1f}{total:>10.1f}"
              f"{encode_ms / total:>8.0%}{context_ms / total:>9.0%}{actor_ms / total:>7.0%}")


if __name__ == "__main__":
    main()
