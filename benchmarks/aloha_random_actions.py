"""How often uniformly random joint targets make the ALOHA physics diverge (dm_control's ``PhysicsError``).

    python benchmarks/aloha_random_actions.py [--task aloha_transfer_cube] [--rollouts 60 20] [--steps 3 50]

Each rollout starts from a reset of a state-only env and draws its actions from the action spec
(``env.rollout`` without a policy), torch seeded ``1000 * steps + i`` for rollout ``i``. Prints the
rollouts that raised, per length: the README's "ALOHA" section quotes them.
"""

from __future__ import annotations

import argparse

import torch
from dm_control.rl.control import PhysicsError

from rpt_torchrl.envs import make_env
from rpt_torchrl.machine import cpu_description


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--task", default="aloha_transfer_cube")
    parser.add_argument("--rollouts", type=int, nargs="+", default=[60, 20], help="rollouts per length")
    parser.add_argument("--steps", type=int, nargs="+", default=[3, 50], help="rollout lengths")
    args = parser.parse_args()
    if len(args.rollouts) != len(args.steps):
        parser.error(f"--rollouts and --steps need as many values each; got {args.rollouts} and {args.steps}")
    env = make_env(args.task, from_pixels=False, seed=0)
    print(f"{args.task}, random actions from the action spec; {cpu_description()}")
    for rollouts, steps in zip(args.rollouts, args.steps):
        diverged = 0
        for i in range(rollouts):
            torch.manual_seed(1000 * steps + i)
            try:
                env.rollout(steps)
            except PhysicsError:
                diverged += 1
        print(f"{steps:4d}-step rollouts: {diverged} of {rollouts} raised PhysicsError")


if __name__ == "__main__":
    main()
