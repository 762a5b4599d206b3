"""Scripted-expert success over seeded episodes per task, without and with diversity noise.

    python benchmarks/expert.py [--episodes 100] [--tasks pick,bin_pick,stack,destack]

Episode ``i`` uses seed ``i`` (layout, colours, arm start) in a state-only env; the table
gives the success rate at the end of the episode and seconds per episode.
"""

from __future__ import annotations

import argparse
import time

from rpt_torchrl.envs import make_env
from rpt_torchrl.expert import DEFAULT_NOISE, ExpertNoise, ScriptedExpert


def success_rate(task: str, episodes: int, noise: ExpertNoise) -> tuple[float, float]:
    env = make_env(task, from_pixels=False)
    expert = ScriptedExpert(task, noise=noise, seed=0)
    wins = 0
    start = time.perf_counter()
    for i in range(episodes):
        env.set_seed(i)
        td = env.rollout(env.max_steps, expert)
        wins += bool(td["next", "success"][-1])
    return wins / episodes, (time.perf_counter() - start) / episodes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--tasks", default="pick,bin_pick,stack,destack")
    args = parser.parse_args()
    print(f"# expert success over {args.episodes} seeded episodes (seeds 0..{args.episodes - 1})")
    print("| task | no noise | s/episode | default noise (5 mm, 5 deg, ±20% timing) | s/episode |")
    print("|---|---|---|---|---|")
    for task in args.tasks.split(","):
        clean, t_clean = success_rate(task, args.episodes, ExpertNoise())
        noisy, t_noisy = success_rate(task, args.episodes, DEFAULT_NOISE)
        print(f"| {task} | {clean:.0%} | {t_clean:.2f} | {noisy:.0%} | {t_noisy:.2f} |", flush=True)


if __name__ == "__main__":
    main()
