"""Issue 19: pre-training across robots — does Franka data help an ALOHA task, and does ALOHA data?

The target is ALOHA transfer cube, fine-tuned from ``--demos`` scripted demonstrations (10, 25,
50), each from one of four initialisations (``--inits``):

- ``scratch``: the network untrained;
- ``aloha``: pre-trained on the *other* ALOHA task (insertion) only;
- ``franka``: pre-trained on the four Franka tasks only (a robot with other state and action
  sizes and other cameras: fine-tuning loads the shared trunk and starts ALOHA's stems fresh);
- ``both``: pre-trained on the Franka tasks and ALOHA insertion together (a stem per robot, one trunk).

Every dataset is encoded by one in-domain MAE encoder trained on the frames of all of them, so
the robots share a latent space. Each point is evaluated on unseen seeded layouts (1 000 000 on),
the same for every arm: ``--eval-episodes`` (100) on each of ``--seeds`` (training seed 0) below the
largest demo count; at the largest, the headline, ``--headline-episodes`` (70) on each of
``--headline-seeds`` (0, 1, 2), so its 210 episodes span training's variance as well as
evaluation's (issue 18's rule for headline points). The table gives each init's success and its difference to ``both`` on the shared layouts;
finished points are kept in ``results/cross_robot/aloha_transfer_cube/points/``.

    python experiments/cross_robot.py --work runs/experiments/cross_robot --demos 10 25 50
"""

from __future__ import annotations

import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))

import compare  # noqa: E402
import grid  # noqa: E402

from rpt_torchrl.pipeline import TASK_SEEDS  # noqa: E402

TARGET = "aloha_transfer_cube"
FRANKA_TASKS = ("pick", "bin_pick", "stack", "destack")
INITS = ("both", "aloha", "franka", "scratch")


def pretraining(franka_tasks) -> dict[str, tuple[str, ...]]:
    """The datasets each pre-trained init learns from."""
    return {"aloha": ("aloha_insertion",), "franka": tuple(franka_tasks),
            "both": (*franka_tasks, "aloha_insertion")}


def point_plan(args: argparse.Namespace) -> list[tuple[str, int, int, int]]:
    """Every point as ``(init, demos, training seed, evaluation episodes)``: ``args.headline_seeds`` ×
    ``args.headline_episodes`` at the largest demo count, ``args.seeds`` × ``args.eval_episodes`` below it;
    seed by seed, so that an interrupted run has whole seeds of the grid."""
    headline = max(args.demos)
    plan = []
    for seed in sorted({*args.seeds, *args.headline_seeds}):
        for demos in args.demos:
            if seed in (args.headline_seeds if demos == headline else args.seeds):
                episodes = args.headline_episodes if demos == headline else args.eval_episodes
                plan += [(init, demos, seed, episodes) for init in args.inits]
    return plan


def collect_step(task: str, data: pathlib.Path, *, episodes: int, image_size: int) -> grid.Step:
    argv = ["rpt-torchrl", "collect", "--task", task, "--episodes", str(episodes), "--out", str(data),
            "--image-size", str(image_size), "--seed", str(TASK_SEEDS[task]), "--workers", "2", "--quiet"]
    return grid.Step(argv, data / "meta.json", min_episodes=episodes)


def prep_stages(args: argparse.Namespace, work: pathlib.Path) -> list[list[grid.Job]]:
    """Every dataset collected (one at a time: collection runs two env workers), one MAE encoder over all
    their frames, then every dataset encoded side by side, then the three pre-trainings side by side."""
    episodes = {**{t: args.franka_episodes for t in args.franka_tasks}, "aloha_insertion": args.aloha_episodes,
                TARGET: max(args.demos) + max(2, max(args.demos) // 10)}
    data = {t: work / "data" / t for t in episodes}
    encoder = work / "vision" / "encoder.pt"
    collect = [grid.Job(f"data_{t}", [collect_step(t, data[t], episodes=n, image_size=args.image_size)])
               for t, n in episodes.items()]
    mae = ["rpt-torchrl", "pretrain-vision", "--data", *map(str, data.values()), "--out", str(encoder),
           "--image-size", str(args.image_size), "--patch-size", "8", "--depth", "6", "--steps", str(args.mae_steps),
           "--batch-size", "64", "--pool", "keypoints", "--threads", "2", "--quiet"]
    vision = grid.Job("vision", [grid.Step(mae, encoder)])
    encode = [grid.Job(f"encode_{t}", [grid.Step(
        ["rpt-torchrl", "encode", "--data", str(data[t]), "--encoder", str(encoder), "--out", str(work / "encoded" / t),
         "--quiet"], work / "encoded" / t / "meta.json", min_episodes=n)]) for t, n in episodes.items()]
    pretrain = [grid.Job(f"pretrain_{init}", [grid.pretrain_step(
        data=[work / "encoded" / t for t in tasks], run=work / f"pretrain_{init}", epochs=args.pretrain_epochs,
        config=[f"context_length={args.context_length}"])])
        for init, tasks in pretraining(args.franka_tasks).items() if init in args.inits]
    return [[job] for job in collect] + [[vision], encode, pretrain]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    grid.common_arguments(parser, name="cross_robot")
    parser.add_argument("--demos", type=int, nargs="+", default=[10, 25, 50])
    parser.add_argument("--inits", nargs="+", default=list(INITS), choices=INITS)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds below the largest count")
    parser.add_argument("--headline-seeds", type=int, nargs="+", default=[0, 1, 2],
                        help="training seeds at the largest count")
    parser.add_argument("--headline-episodes", type=int, default=70,
                        help="evaluation episodes per training seed at the largest count")
    parser.add_argument("--franka-episodes", type=int, default=60, help="episodes of each Franka task")
    parser.add_argument("--franka-tasks", nargs="+", default=list(FRANKA_TASKS), choices=FRANKA_TASKS,
                        help="the Franka tasks of the franka and both pre-trainings")
    parser.add_argument("--aloha-episodes", type=int, default=50, help="episodes of ALOHA insertion")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--mae-steps", type=int, default=600)
    parser.add_argument("--pretrain-epochs", type=int, default=8)
    parser.add_argument("--context-length", type=int, default=8)
    parser.set_defaults(eval_episodes=100, epochs=16, temporal_ensemble=0.01, mask_past=[])
    args = parser.parse_args()
    work, results = pathlib.Path(args.work), pathlib.Path(args.results) / TARGET
    prep = prep_stages(args, work)
    grid.run_stages(prep, args, log_dir=work / "logs")
    points = results / "points"
    pretrained = [i for i in args.inits if i != "scratch"]
    trunk = work / f"pretrain_{pretrained[0]}" if pretrained else None
    # scratch has the pre-trained inits' architecture (known once one of them exists)
    scratch_config = (grid.trunk_overrides(trunk) if trunk is not None and (trunk / "checkpoint.pt").exists()
                      else [f"context_length={args.context_length}"])
    jobs, runs, job_runs = [], {}, {}
    headline = max(args.demos)
    for init, demos, seed, episodes in point_plan(args):
        run = work / TARGET / (f"{init}_{demos}" if seed == 0 else f"{init}_{demos}_seed{seed}")
        grid.restore_point(run, points)
        config = scratch_config if init == "scratch" else []
        jobs.append(grid.Job(run.name, grid.finetune_steps(
            data=[work / "encoded" / TARGET], init="scratch" if init == "scratch" else work / f"pretrain_{init}",
            run=run, task=TARGET, episodes=demos, epochs=grid.scaled_epochs(args.epochs, demos, headline),
            eval_episodes=episodes, seed=seed, config=config, temporal_ensemble=args.temporal_ensemble)))
        runs.setdefault((init, demos), []).append(run)
        job_runs[run.name] = run
    grid.run_point_jobs(jobs, job_runs, points, args, log_dir=work / "logs")
    if args.dry_run:
        return
    flags = compare.point_flags(runs)
    from rpt_torchrl.machine import machine_description

    argv = grid.script_argv()
    table = compare.write_comparison(
        results, title="ALOHA transfer cube from pre-training across robots", x_name="demos", flags=flags,
        arms=args.inits, xs=args.demos, reference=args.inits[0], argv=argv, machine=machine_description(),
        commands=[step.recorded_command for job in [*(j for stage in prep for j in stage), *jobs] for step in job.steps],
        notes=f"Pre-training data: aloha = ALOHA insertion ({args.aloha_episodes} episodes); franka = "
              f"{', '.join(args.franka_tasks)} ({args.franka_episodes} each); both = all of them. One MAE encoder over every "
              f"dataset's frames; fine-tuning epochs scaled to equal gradient steps ({args.epochs} at "
              f"{headline} demos); training seeds {', '.join(map(str, args.headline_seeds))} at {headline} demos "
              f"({args.headline_episodes} episodes each), {', '.join(map(str, args.seeds))} below ({args.eval_episodes} each).",
        encoders=compare.point_encoders(runs), measured_on=compare.point_machines(runs))
    compare.plot_comparison(results / "success.png", table["rows"], x_name="demos", arms=args.inits,
                            xlabel="fine-tuning demonstrations", title="ALOHA transfer cube: pre-training across robots")
    print((results / "table.md").read_text())


if __name__ == "__main__":
    sys.exit(grid.run_script(main))
