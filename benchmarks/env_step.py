"""Env steps per second with 0 and 3 cameras at 64/128/224 px, all four tasks side by side.

    python benchmarks/env_step.py [--steps 50]

Actions are the scripted expert's, so the arm moves and makes contacts as in collection;
the expert's own time (IK) is excluded by timing env.step alone.
"""

from __future__ import annotations

import argparse
import os
import platform
import time

import torch

from rpt_torchrl.envs import make_env
from rpt_torchrl.expert import ScriptedExpert


def measure(task: str, cameras: tuple[str, ...], size: int, steps: int) -> float:
    env = make_env(task, cameras=cameras or ("hand",), from_pixels=bool(cameras), image_size=size, seed=0)
    expert = ScriptedExpert(task)
    td = env.reset()
    busy = 0.0
    for _ in range(steps):
        expert(td)
        start = time.perf_counter()
        td = env.step(td)
        busy += time.perf_counter() - start
        td = env.step_mdp(td)
    env.close()
    return steps / busy


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=50)
    parser.add_argument("--tasks", default="pick,bin_pick,stack,destack")
    args = parser.parse_args()
    configs = [((), 0)] + [(("hand", "left", "right"), s) for s in (64, 128, 224)]
    print(f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
          f"MUJOCO_GL={os.environ.get('MUJOCO_GL')}, {args.steps} steps each")
    header = ["task"] + ["state only" if not c else f"3 cams {s}px" for c, s in configs]
    print("| " + " | ".join(header) + " |")
    print("|" + "---|" * len(header))
    for task in args.tasks.split(","):
        row = [f"{measure(task, cams, size or 64, args.steps):.0f}" for cams, size in configs]
        print(f"| {task} | " + " | ".join(row) + " |")
    print("(env steps/s; one env step = 0.1 s of robot time)")


if __name__ == "__main__":
    main()
