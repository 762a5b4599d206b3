"""ACT's scripted ALOHA expert: success over seeded episodes per task, on replay as collection keeps it.

    python benchmarks/aloha_expert.py [--episodes 100] [--tasks aloha_transfer_cube,aloha_insertion] [--out DIR]

Episode ``i`` is seeded ``i`` (gym-aloha's layout for ``seed=i``) in a state-only env. Each episode
is ACT's two passes: the waypoint script in the mocap variant, then its joint trajectory replayed
in the joint-space task; "replay" is the success ``rpt-torchrl collect`` keeps episodes by (reward
4 at some step of the 400), "mocap" the first pass's. With ``--out`` the table is also written
to ``DIR/table.md`` and ``DIR/table.json``, with the command and the CPU.
"""

from __future__ import annotations

import argparse
import pathlib
import shlex
import sys
import time

from rpt_torchrl.atomic import write_json_atomic, write_text_atomic
from rpt_torchrl.envs import make_env
from rpt_torchrl.expert.aloha import AlohaExpert
from rpt_torchrl.machine import cpu_description
from rpt_torchrl.stats import wilson_interval


def measure(task: str, episodes: int) -> dict:
    env = make_env(task, from_pixels=False)
    expert = AlohaExpert(task)
    replay = mocap = 0
    failures = []
    start = time.perf_counter()
    for i in range(episodes):
        env.set_seed(i)
        td = env.rollout(env.max_steps, expert, break_when_any_done=False)
        won = bool(td["next", "success"].any())
        replay += won
        mocap += expert.mocap_success[0]
        if not won:
            failures.append(i)
    low, high = wilson_interval(replay, episodes)
    return {"task": task, "episodes": episodes, "replay_successes": replay, "mocap_successes": mocap,
            "replay_rate": replay / episodes, "replay_95ci": [low, high], "failed_seeds": failures,
            "seconds_per_episode": (time.perf_counter() - start) / episodes}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--tasks", default="aloha_transfer_cube,aloha_insertion")
    parser.add_argument("--out", default=None, help="folder for table.md / table.json")
    args = parser.parse_args()
    command = "python " + " ".join(shlex.quote(a) for a in sys.argv)  # as invoked (the folder it ran from: --out)
    rows = []
    lines = [f"# ACT's scripted expert on ALOHA, {args.episodes} seeded episodes per task (seeds 0..{args.episodes - 1})",
             "", "| task | replay success (kept) | 95% CI | mocap pass success | s/episode |", "|---|---|---|---|---|"]
    print("\n".join(lines), flush=True)
    for task in args.tasks.split(","):
        row = measure(task, args.episodes)
        rows.append(row)
        low, high = row["replay_95ci"]
        line = (f"| {task} | {row['replay_successes']}/{args.episodes} = {row['replay_rate']:.0%} | "
                f"{low:.1%}–{high:.1%} | {row['mocap_successes']}/{args.episodes} | {row['seconds_per_episode']:.2f} |")
        lines.append(line)
        print(line, flush=True)
    footer = ["", f"Command: `{command}`", f"Machine: {cpu_description()} (state only, no rendering)."]
    print("\n".join(footer))
    if args.out:
        out = pathlib.Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        write_text_atomic(out / "table.md", "\n".join(lines + footer) + "\n")
        write_json_atomic(out / "table.json", {"command": command, "machine": cpu_description(), "rows": rows})


if __name__ == "__main__":
    main()
