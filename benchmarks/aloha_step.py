"""Where an ALOHA evaluation step's time goes, per arm, and what the benchmark's evaluations cost.

    python benchmarks/aloha_step.py [--task aloha_transfer_cube] [--cameras top] [--image-size 64] [--steps 100]

One policy-driven step of one env, as ``experiments/aloha_benchmark.py`` evaluates (temporal
ensembling: every step rendered, encoded and queried), in one process at one torch thread (its
jobs' setting): physics (a state-only step that holds the joints where they are: random targets
make this model diverge, ``benchmarks/aloha_random_actions.py``), rendering (the pixel step's
rest), encoding (the benchmark's MAE ViT, depth 6, patch 8, keypoint latents, through
``LatentVisionTransform``) and each arm's query: RPT's actor (context 8, the 14-d state and
action), TorchRL's ACT, and TorchRL's diffusion policy sampling its 10 DDIM steps. Then the seconds
a 400-step episode and a 200-episode evaluation take for each arm, episodes run to the end (a
success ends one earlier): a lower bound, since ``rpt-torchrl evaluate`` adds its transforms, the
ensemble and its episode store. Random weights: speed does not depend on them.
"""

from __future__ import annotations

import argparse
import pathlib
import sys
import time

import torch
from tensordict import TensorDict
from tensordict.nn import InteractionType, set_interaction_type

from rpt_torchrl.envs import make_env
from rpt_torchrl.keys import image_key
from rpt_torchrl.machine import cpu_description
from rpt_torchrl.models import ActionChunkActor, RPTConfig
from rpt_torchrl.peers import build_peer, unit_statistics
from rpt_torchrl.vision import LatentVisionTransform
from rpt_torchrl.vision.mae import MAEConfig

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from common import timed  # noqa: E402

EPISODE_STEPS = 400
"""ACT's episode length on both tasks (8 s at 50 Hz), the benchmark's."""
CONTEXT = 8


def step_ms(env, steps: int) -> float:
    """Mean milliseconds of an env step that holds the joints (the action is the state read)."""
    td = env.reset()
    elapsed = 0.0
    for _ in range(steps):
        td["action"] = td["observation", "state"].clone()
        start = time.perf_counter()
        td = env.step(td)["next"]
        elapsed += time.perf_counter() - start
    return elapsed / steps * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="aloha_transfer_cube", choices=["aloha_transfer_cube", "aloha_insertion"])
    parser.add_argument("--cameras", nargs="+", default=["top"])
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--steps", type=int, default=100, help="env steps per timing")
    parser.add_argument("--repeats", type=int, default=30, help="calls per encoder / actor timing")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the benchmark's jobs run 1)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    cameras = tuple(args.cameras)
    print(f"# {cpu_description()}; torch {torch.__version__}, {torch.get_num_threads()} thread(s); {args.task}, "
          f"cameras {', '.join(cameras)} at {args.image_size} px")

    envs = {pixels: make_env(args.task, cameras=cameras, image_size=args.image_size, seed=1_000_000,
                             from_pixels=pixels) for pixels in (False, True)}
    physics, pixel_step = step_ms(envs[False], args.steps), step_ms(envs[True], args.steps)
    frame = envs[True].reset().select(*[image_key(c) for c in cameras])
    for env in envs.values():
        env.close()

    encoder = MAEConfig(image_size=args.image_size, patch_size=8, depth=6, pool="keypoints").build_encoder().eval()
    vision = LatentVisionTransform(encoder, in_keys=[image_key(c) for c in cameras])
    state_dim = action_dim = 14
    context = TensorDict({"context": {
        "latent": torch.zeros(1, CONTEXT, len(cameras), encoder.latent_dim), "state": torch.zeros(1, CONTEXT, state_dim),
        "action": torch.zeros(1, CONTEXT, action_dim), "valid": torch.ones(1, CONTEXT, dtype=torch.bool)}}, [1])
    stats = unit_statistics(latent_dim=encoder.latent_dim, state_dim=state_dim, action_dim=action_dim)
    actors = {"rpt / scratch": ActionChunkActor(RPTConfig(context_length=CONTEXT, latent_dim=encoder.latent_dim,
                                                          state_dim=state_dim, action_dim=action_dim, cameras=cameras))}
    for method in ("act", "diffusion"):
        actors[method], _ = build_peer(method, latent_dim=encoder.latent_dim, n_cams=len(cameras), state_dim=state_dim,
                                       action_dim=action_dim, chunk_size=16, statistics=stats)
    with torch.no_grad():
        encode = timed(lambda: vision(frame.clone()), args.repeats)
        queries = {}
        for name, actor in actors.items():
            actor.eval()
            # each arm as evaluation runs it: the diffusion policy samples (RANDOM), the others are deterministic
            mode = InteractionType.RANDOM if name == "diffusion" else InteractionType.DETERMINISTIC
            with set_interaction_type(mode):
                queries[name] = timed(lambda a=actor: a(context.clone()), args.repeats)

    shared = {"physics": physics, f"rendering ({len(cameras)} camera{'s' * (len(cameras) > 1)})": pixel_step - physics,
              "encoding": encode}
    print("\n| part | ms per env step |")
    print("|---|---|")
    for name, ms in shared.items():
        print(f"| {name} | {ms:.1f} |")
    for name, ms in queries.items():
        print(f"| query, {name} | {ms:.1f} |")
    base = sum(shared.values())
    print(f"\n| arm | ms per step (parts) | s per {EPISODE_STEPS}-step episode | core-minutes per 200 episodes |")
    print("|---|---|---|---|")
    for name, ms in queries.items():
        total = base + ms
        print(f"| {name} | {total:.1f} | {total * EPISODE_STEPS / 1e3:.1f} | {total * EPISODE_STEPS * 200 / 6e4:.0f} |")


if __name__ == "__main__":
    main()
