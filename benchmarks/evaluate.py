"""Evaluation env path, before and after the speed-up, and where an evaluation step's time goes.

    python benchmarks/evaluate.py [--task pick] [--episodes 3] [--threads N] [--policy RUN [--eval-episodes 10]]

*Before* is the env as it was: every frame rendered through ``physics.render`` (a new
``engine.Camera`` and ``MjvScene`` per frame), the MJCF recompiled into a new physics and GL
context at every reset, the control ramp computed per physics substep from the MJCF's
timesteps. *After* is ``make_env``'s default (one camera per view, one physics reset across
episodes, the ramp once per control step): the same numbers (``tests/test_envs.py``,
``TestFastPathIsIdentical``). Both run the scripted expert's actions for whole episodes; the
expert's own time is excluded. steps/s counts resets in (the evaluation's own mix); the
paths take turns episode by episode.

Then the parts of one policy-driven env step on the *after* path: physics (a state-only
step), rendering (3 cameras, 64 px: the rest of a pixel step), encoding (the ``small``
preset's ViT, ``MAEConfig(image_size=64, patch_size=8, depth=6, pool="keypoints")``, through
``LatentVisionTransform``) and the actor (``ActionChunkActor``, context 8, queried every step),
for 2 envs whose frames are encoded in one call and whose actor runs at batch 2. Random
weights: speed does not depend on them.
"""

from __future__ import annotations

import argparse
import os
import pathlib
import sys
import tempfile
import time
import types

import torch
from tensordict import TensorDict

from rpt_torchrl.envs import make_env
from rpt_torchrl.expert import ScriptedExpert
from rpt_torchrl.keys import CAMERAS, image_key
from rpt_torchrl.machine import cpu_description

sys.path.insert(0, str(pathlib.Path(__file__).parent))
from common import timed  # noqa: E402

CAMERAS_3 = tuple(CAMERAS)
IMAGE_SIZE = 64


def _legacy_before_substep(self, physics, action, random_state):
    """``FrankaTask.before_substep`` as it was: the ramp per substep, n read from the MJCF."""
    self._substep += 1
    alpha = min(self._substep / self.physics_steps_per_control_step, 1.0)
    ctrl = self._step_start_target + alpha * (self._applied_target - self._step_start_target)
    physics.bind(self._robot.actuators).ctrl = ctrl


def build(task: str, cameras: tuple[str, ...], *, before: bool, seed: int = 0):
    """The env of one path; ``before`` puts back the old camera, reset and substep code."""
    kwargs = dict(cache_cameras=False, recompile_every_episode=True) if before else {}
    env = make_env(task, cameras=cameras or ("hand",), from_pixels=bool(cameras), image_size=IMAGE_SIZE,
                   seed=seed, **kwargs)
    if before:
        composer_task = env.base_env._env.task
        composer_task.before_substep = types.MethodType(_legacy_before_substep, composer_task)
    return env


def compare(task: str, cameras: tuple[str, ...], episodes: int) -> dict[bool, dict[str, float]]:
    """Per path (``before``: True/False): ms per env step, ms per reset and steps/s (resets in).

    The two paths take turns episode by episode, so that load from other processes on a shared
    machine falls on both alike.
    """
    envs = {before: build(task, cameras, before=before) for before in (True, False)}
    totals = {before: [0, 0.0, 0.0] for before in envs}  # steps, step seconds, reset seconds
    for env in envs.values():
        env.reset()  # the first reset builds the physics once on both paths: not an evaluation cost
    for _ in range(episodes):
        for before, env in envs.items():
            expert, total = ScriptedExpert(task), totals[before]
            start = time.perf_counter()
            td = env.reset()
            total[2] += time.perf_counter() - start
            while True:
                expert(td)
                start = time.perf_counter()
                td = env.step(td)
                total[1] += time.perf_counter() - start
                total[0] += 1
                if td["next", "done"].item():
                    break
                td = env.step_mdp(td)
    for env in envs.values():
        env.close()
    return {before: {"step_ms": t[1] / t[0] * 1e3, "reset_ms": t[2] / episodes * 1e3, "steps_per_s": t[0] / (t[1] + t[2])}
            for before, t in totals.items()}


OLD_ENV_PATH = {"cache_cameras": False, "recompile_every_episode": True}
"""``make_env`` options of the env as it was before the speed-up (a new camera per frame, a recompile per reset)."""


def end_to_end(policy: str, task: str, episodes: int, *, rounds: int, workers: int,
               temporal_ensemble: float | None) -> dict[str, dict]:
    """``rpt-torchrl evaluate`` itself on the old and the new env path, the same seeds, taking turns.

    Each of ``rounds`` rounds evaluates ``episodes`` layouts on every path (old first, then new),
    so load from other processes falls on all alike. The old path here keeps the new control
    ramp (one per control step), so its time is, if anything, too short: the speed-up is a
    lower bound. With open-loop chunks (no ``temporal_ensemble``) a third path, *new + frame
    schedule*, renders and encodes only the steps the queries read (``evaluate``'s default);
    *new* and *old* render every step. Returns per path: episodes, seconds, env steps, frames
    rendered and every episode's success.
    """
    from rpt_torchrl.evaluate import EVAL_SEED, evaluate

    paths = [("old", OLD_ENV_PATH, False), ("new", None, False)]
    if temporal_ensemble is None:  # an ensemble reads every step: there is nothing to skip
        paths.append(("new + frame schedule", None, True))
    totals = {name: {"episodes": 0, "seconds": 0.0, "steps": 0, "rendered": 0, "success": []} for name, *_ in paths}
    with tempfile.TemporaryDirectory() as scratch:
        for r in range(rounds):
            for name, options, skip in paths:
                result = evaluate(policy, task=task, episodes=episodes, seed=EVAL_SEED, workers=workers,
                                  temporal_ensemble=temporal_ensemble, out=pathlib.Path(scratch) / f"{name}{r}",
                                  env_options=options, progress=False, skip_unread_frames=skip)
                totals[name]["rendered"] += result["steps_rendered"]
                total = totals[name]
                total["episodes"] += result["episodes"]
                total["seconds"] += result["elapsed_s"]
                total["steps"] += result["steps"]
                total["success"] += [rec["success"] for rec in result["per_episode"]]
    return totals


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="pick")
    parser.add_argument("--episodes", type=int, default=3, help="whole episodes per path and camera set")
    parser.add_argument("--repeats", type=int, default=20, help="calls per encoder/actor timing")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--policy", default=None,
                        help="a fine-tuned run: also time `rpt-torchrl evaluate` on it, old vs new env path")
    parser.add_argument("--eval-episodes", type=int, default=10, help="layouts per path and round (--policy)")
    parser.add_argument("--rounds", type=int, default=2, help="rounds of both paths (--policy)")
    parser.add_argument("--workers", type=int, default=2, help="evaluation env workers (--policy)")
    parser.add_argument("--temporal-ensemble", type=float, default=0.01, metavar="DECAY",
                        help="evaluate as the small preset does (0: open-loop chunks) (--policy)")
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    # Load from other processes slows everything here, torch's threads most (they wait on each other).
    print(f"# {cpu_description()}, {os.cpu_count()} CPUs (load {os.getloadavg()[0]:.1f}); torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads; task {args.task}, {args.episodes} episodes per path, {IMAGE_SIZE} px")
    if os.getloadavg()[0] > 0.5 and torch.get_num_threads() > 1:
        print("# other processes are busy: torch's threads then wait on each other (the ViT can be 10x slower); "
              "--threads 1 measures steadily")

    if args.policy:
        totals = end_to_end(args.policy, args.task, args.eval_episodes, rounds=args.rounds, workers=args.workers,
                            temporal_ensemble=args.temporal_ensemble or None)
        print(f"\n`rpt-torchrl evaluate` end to end: {args.policy}, {args.workers} workers, "
              f"{args.rounds} rounds x {args.eval_episodes} layouts per path, the paths taking turns")
        print("| env path | episodes | seconds | episodes/s | env steps/s | steps rendered | successes | speed-up vs old |")
        print("|---|---|---|---|---|---|---|---|")
        old = totals["old"]
        for name, t in totals.items():
            same = "the same episodes succeed" if t["success"] == old["success"] else "SUCCESSES DIFFER"
            speedup = (t["episodes"] / t["seconds"]) / (old["episodes"] / old["seconds"])
            print(f"| {name} | {t['episodes']} | {t['seconds']:.1f} | {t['episodes'] / t['seconds']:.3f} | "
                  f"{t['steps'] / t['seconds']:.1f} | {t['rendered'] / t['steps']:.0%} | {sum(t['success'])} "
                  f"({same}) | x{speedup:.2f} |")

    print("\n| env path | cameras | step ms | reset ms | steps/s (resets in) |")
    print("|---|---|---|---|---|")
    results = {}
    for cameras in ((), CAMERAS_3):
        paths = compare(args.task, cameras, args.episodes)
        for before in (True, False):
            r = results[cameras, before] = paths[before]
            print(f"| {'before' if before else 'after'} | {len(cameras) or 'none'} | {r['step_ms']:.1f} | "
                  f"{r['reset_ms']:.0f} | {r['steps_per_s']:.1f} |")
        speedup = results[cameras, False]["steps_per_s"] / results[cameras, True]["steps_per_s"]
        print(f"| speed-up | {len(cameras) or 'none'} | | | x{speedup:.2f} |")

    from rpt_torchrl.models import ActionChunkActor, RPTConfig
    from rpt_torchrl.vision import LatentVisionTransform
    from rpt_torchrl.vision.mae import MAEConfig

    encoder = MAEConfig(image_size=IMAGE_SIZE, patch_size=8, depth=6, pool="keypoints").build_encoder().eval()
    vision = LatentVisionTransform(encoder, in_keys=[image_key(c) for c in CAMERAS_3])
    # Real frames, not noise: what the env renders.
    env = build(args.task, CAMERAS_3, before=False)
    frame = env.reset().select(*[image_key(c) for c in CAMERAS_3])
    env.close()
    one_env, two_envs = frame, torch.stack([frame, frame.clone()])
    encode_1 = timed(lambda: vision(one_env.clone()), args.repeats)
    encode_2 = timed(lambda: vision(two_envs.clone()), args.repeats)

    latent_dim, t = encoder.latent_dim, 8
    actor = ActionChunkActor(RPTConfig(context_length=t, latent_dim=latent_dim)).eval()
    context = TensorDict({"context": {
        "latent": torch.zeros(2, t, len(CAMERAS_3), latent_dim), "state": torch.zeros(2, t, 8),
        "action": torch.zeros(2, t, 8), "valid": torch.ones(2, t, dtype=torch.bool)}}, [2])
    with torch.no_grad():
        actor_2 = timed(lambda: actor(context.clone()), args.repeats)

    physics_ms = results[(), False]["step_ms"]
    render_ms = results[CAMERAS_3, False]["step_ms"] - physics_ms
    parts = {"physics": physics_ms, "rendering (3 cams)": render_ms,
             "encoding (1 call, 2 envs)": encode_2 / 2, "actor (batch 2)": actor_2 / 2}
    total = sum(parts.values())
    print(f"\nOne env step of 2 envs driven by a policy, after (encoder latent {latent_dim}, "
          f"actor context {t}, queried every step)")
    print("| part | ms per env step | share |")
    print("|---|---|---|")
    for name, ms in parts.items():
        print(f"| {name} | {ms:.1f} | {ms / total:.0%} |")
    print(f"| total | {total:.1f} | {1e3 / total:.1f} env steps/s |")

    print("\nEncoding the frames of 2 envs (3 cameras each)")
    print("| how | ms | ms per env |")
    print("|---|---|---|")
    print(f"| 1 env, 3 images | {encode_1:.1f} | {encode_1:.1f} |")
    print(f"| 2 envs, 2 calls of 3 images | {2 * encode_1:.1f} | {encode_1:.1f} |")
    print(f"| 2 envs, 1 call of 6 images | {encode_2:.1f} | {encode_2 / 2:.1f} |")
    print(f"(batching saves {1 - encode_2 / (2 * encode_1):.0%} of the encoding time; actor call at batch 2: "
          f"{actor_2:.1f} ms)")


if __name__ == "__main__":
    main()
