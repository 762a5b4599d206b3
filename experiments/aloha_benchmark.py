"""Issue 19: RPT and the peer arms on the ALOHA simulation ACT was published on, under ACT's protocol.

For each task (``aloha_transfer_cube``, ``aloha_insertion``): ``--demos`` scripted demonstrations
(ACT's expert, 400-step episodes at 50 Hz, collection seeds ``TASK_SEEDS``), one in-domain MAE
encoder over both tasks' frames (``--cameras``, ``--image-size``), the frames encoded, RPT
pre-trained on the task's own demonstrations (in-task pre-training), then every arm fine-tuned
on them and evaluated on ``--eval-episodes`` unseen seeded layouts (1 000 000 on; seed ``s`` is
gym-aloha's ``seed=s`` layout), each training seed on the same layouts:

- ``rpt``: fine-tuned from that pre-training; ``scratch``: the same network untrained;
- ``act``, ``diffusion``: TorchRL's ACT and diffusion policy on the same frozen latents and state,
  the diffusion policy at ``--diffusion-budget`` times the other arms' steps (its search's 16 by
  default, :data:`rpt_torchrl.peers.STEP_BUDGETS`; its points are then ``diffusion_16x``).

The table pools each arm's seeds (two-level bootstrap; Wilson for one seed), gives every arm's
difference to RPT on the shared layouts, and sets the published figures beside ours
(``PUBLISHED``). Every stage is resumable and every finished point is kept in
``results/aloha_benchmark/<task>/points/``, so the benchmark can be spread over several sessions.
Both tasks' points share one queue (``--parallel`` at a time) and the tables are written once it is
done; ``--report-only`` writes them from the points finished so far.

    python experiments/aloha_benchmark.py --work runs/experiments/aloha --demos 50 --seeds 0 1 2 --eval-episodes 70
"""

from __future__ import annotations

import argparse
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))

import compare  # noqa: E402
import grid  # noqa: E402

from rpt_torchrl.models import RPTConfig  # noqa: E402
from rpt_torchrl.pipeline import TASK_SEEDS  # noqa: E402

TASKS = ("aloha_transfer_cube", "aloha_insertion")
ARMS = ("rpt", "scratch", "act", "diffusion")
PUBLISHED: dict[str, list[str]] = {
    "aloha_transfer_cube": [
        "ACT paper (Zhao et al., RSS 2023, arXiv 2304.13705), Table I, ACT from 50 scripted demonstrations: 86% "
        "transfer (97% touched, 90% lifted); from 50 human demonstrations: 50%; 3 seeds x 50 evaluations; "
        "top camera at 480x640, chunks of 100 actions, 400-step episodes, a ResNet-18 trained end to end. "
        "The ACT repository's README says \"around 90%\" for the scripted example.",
        "LeRobot model card lerobot/act_aloha_sim_transfer_cube_human: 87.6% over 500 episodes (human "
        "demonstrations; a later revision of the card gives 83.0%, the original ACT checkpoint 68.0%)",
    ],
    "aloha_insertion": [
        "ACT paper, Table I, ACT from 50 scripted demonstrations: 32% insertion (93% grasp, 90% contact); from 50 "
        "human demonstrations: 20%; 3 seeds x 50 evaluations. The ACT repository's README says \"around 50%\" "
        "for the scripted example; its issue #24 reports 22-26%.",
    ],
}
"""What others report on the same simulation, with its source (``results/README.md`` states what differs)."""


def prep_stages(args: argparse.Namespace, work: pathlib.Path) -> list[list[grid.Job]]:
    """Both tasks collected (one at a time: collection runs two env workers) and the shared MAE encoder
    trained over both, whichever ``args.tasks`` are measured, so that a run of one task reads the same
    encoder as a run of both (and restored points stay comparable); then each measured task encoded and
    pre-trained in-task, the tasks side by side."""
    encoder = work / "vision" / "encoder.pt"
    collect = []
    for task in TASKS:
        data = work / "data" / task
        argv = ["rpt-torchrl", "collect", "--task", task, "--episodes", str(args.demos), "--out", str(data),
                "--image-size", str(args.image_size), "--cameras", ",".join(args.cameras), "--seed",
                str(TASK_SEEDS[task]), "--workers", "2", "--quiet"]
        collect.append(grid.Job(f"data_{task}", [grid.Step(argv, data / "meta.json", min_episodes=args.demos)]))
    mae = ["rpt-torchrl", "pretrain-vision", "--data", *[str(work / "data" / t) for t in TASKS], "--out",
           str(encoder), "--image-size", str(args.image_size), "--patch-size", "8", "--depth", "6", "--steps",
           str(args.mae_steps), "--batch-size", "64", "--pool", "keypoints", "--threads", "2", "--quiet"]
    vision = grid.Job("vision", [grid.Step(mae, encoder)])
    trunks = []
    for task in args.tasks:
        encoded = work / "encoded" / task
        encode = ["rpt-torchrl", "encode", "--data", str(work / "data" / task), "--encoder", str(encoder), "--out",
                  str(encoded), "--quiet"]
        pretrain = grid.pretrain_step(data=[encoded], run=work / task / "pretrain", epochs=args.pretrain_epochs,
                                      config=[f"context_length={args.context_length}"])
        trunks.append(grid.Job(f"trunk_{task}", [grid.Step(encode, encoded / "meta.json", min_episodes=args.demos),
                                                 pretrain]))
    return [[job] for job in collect] + [[vision], trunks]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    grid.common_arguments(parser, name="aloha_benchmark")
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--arms", nargs="+", default=list(ARMS), choices=ARMS)
    parser.add_argument("--demos", type=int, default=50, help="scripted demonstrations per task (ACT's 50)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds per arm")
    parser.add_argument("--cameras", nargs="+", default=["top"], help="rendered cameras (ACT's sim: top)")
    parser.add_argument("--image-size", type=int, default=64)
    parser.add_argument("--mae-steps", type=int, default=600, help="MAE steps of the shared encoder")
    parser.add_argument("--pretrain-epochs", type=int, default=8)
    parser.add_argument("--context-length", type=int, default=8)
    grid.diffusion_budget_argument(parser)
    parser.set_defaults(eval_episodes=200, epochs=16, temporal_ensemble=0.01, mask_past=[])
    args = parser.parse_args()
    work, results = pathlib.Path(args.work), pathlib.Path(args.results)
    prep = prep_stages(args, work)
    grid.run_stages(prep, args, log_dir=work / "logs")
    from rpt_torchrl.machine import machine_description

    # every task's points in one queue, so that no core idles while a task's last point runs alone
    jobs, job_runs, stores, task_points = [], {}, {}, {}
    for task in args.tasks:
        task_work, task_results = work / task, results / task
        points = task_results / "points"
        scratch_config = ([] if args.dry_run and not (task_work / "pretrain" / "checkpoint.pt").exists()
                          else grid.trunk_overrides(task_work / "pretrain"))
        runs, task_jobs = {}, []
        label = {arm: grid.arm_label(arm, args.diffusion_budget) for arm in args.arms}
        for seed in args.seeds:
            for arm in args.arms:
                run = task_work / (label[arm] if seed == 0 else f"{label[arm]}_seed{seed}")
                grid.restore_point(run, points)
                task_jobs.append(grid.Job(f"{task}_{run.name}", grid.finetune_steps(
                    data=[work / "encoded" / task], init=task_work / "pretrain" if arm == "rpt" else "scratch",
                    run=run, task=task, episodes=args.demos, eval_episodes=args.eval_episodes,
                    epochs=args.epochs * (args.diffusion_budget if arm == "diffusion" else 1),
                    seed=seed, method=arm if arm in ("act", "diffusion") else "rpt",
                    config=scratch_config if arm == "scratch" else (), temporal_ensemble=args.temporal_ensemble)))
                runs.setdefault((label[arm], args.demos), []).append(run)
                job_runs[task_jobs[-1].name], stores[task_jobs[-1].name] = run, points
        jobs += task_jobs
        task_points[task] = (task_jobs, runs)
    grid.run_point_jobs(jobs, job_runs, stores, args, log_dir=work / "logs")
    for task, (task_jobs, runs) in task_points.items():
        if args.dry_run:
            continue
        task_results = results / task
        flags = compare.point_flags(runs)
        argv = grid.script_argv()
        published = "\n".join(f"- {line}" for line in PUBLISHED[task])
        compare.write_comparison(
            task_results, title=f"ALOHA {task.removeprefix('aloha_')}: {', '.join(label.values())} from {args.demos} "
                                f"scripted demonstrations", x_name="demos", flags=flags,
            arms=[label[arm] for arm in args.arms], xs=[args.demos], reference=label[args.arms[0]], argv=argv,
            machine=machine_description(),
            commands=[step.recorded_command for job in [*(j for stage in prep for j in stage), *task_jobs]
                      for step in job.steps],
            notes=f"Published on the same simulation:\n\n{published}\n\nOurs: cameras {', '.join(args.cameras)} at "
                  f"{args.image_size} px, a frozen in-domain MAE encoder (keypoint latents), chunks of "
                  f"{RPTConfig().chunk_size} actions with temporal ensembling ({args.temporal_ensemble}), 400-step "
                  f"episodes, training seeds {', '.join(map(str, args.seeds))}; only demonstrations that succeed on "
                  f"replay are kept (ACT's script keeps every one). `act` is TorchRL's ACTModel on those latents and "
                  f"chunks, not the published ACT (a ResNet-18 trained end to end on 480x640, chunks of 100)."
                  + (f" {label['diffusion']}: the diffusion policy at {args.diffusion_budget}x the other arms' "
                     f"{args.epochs} epochs." if label.get("diffusion", "diffusion") != "diffusion" else ""),
            encoders=compare.point_encoders(runs), measured_on=compare.point_machines(runs))


if __name__ == "__main__":
    sys.exit(grid.run_script(main))
