"""Issue 7 / 18 (a): success vs number of fine-tuning demonstrations, for every arm, over training seeds.

For each demo count N, each arm and each training seed: fine-tune on the first N demonstrations
of ``--task`` and evaluate on ``--eval-episodes`` unseen layouts, the same layouts for every arm
and seed. Arms: ``rpt`` (the ``--base`` pipeline's pre-training), ``scratch`` (the same trunk
untrained), and TorchRL's ``act`` and ``diffusion`` on the same frozen latents and state
(:mod:`rpt_torchrl.peers`, at their defaults, which ``experiments/peer_search.py`` chose; the
diffusion arm sampled as ``--diffusion-config`` says, at ``--diffusion-budget`` times the other arms'
steps, by default its search's 16, as the pipeline: :data:`rpt_torchrl.peers.STEP_BUDGETS`). Fewer
demonstrations get proportionally more epochs (:func:`grid.scaled_epochs`), so every point has
the same gradient steps. A task the base run did not collect (stack) is collected and encoded
with the base run's encoder first. The table pools each point's seeds (two-level bootstrap
intervals) and gives every arm's difference to RPT with a paired interval (``compare.py``).

    python experiments/sample_complexity.py --base runs/small --task pick --demos 10 25 50 100
    python experiments/sample_complexity.py --base runs/small --task pick --demos 25 50 100 \\
        --arms rpt scratch act diffusion --seeds 0 1 2 --eval-episodes 70 \\
        --diffusion-budget 16 --diffusion-config sampler=ddim inference_steps=10 schedule=squaredcos
"""

from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))

import compare  # noqa: E402
import grid  # noqa: E402

ARMS = ("rpt", "scratch", "act", "diffusion")


def run_name(arm: str, demos: int, seed: int) -> str:
    return f"{arm}_{demos}" if seed == 0 else f"{arm}_{demos}_seed{seed}"


def main() -> None:
    parser = grid.experiment_parser(__doc__, name="sample_complexity")
    parser.add_argument("--demos", type=int, nargs="+", default=[10, 25, 50, 100])
    parser.add_argument("--arms", "--inits", dest="arms", nargs="+", default=["rpt", "scratch"], choices=ARMS,
                        help="the arms to train (--inits: the earlier name)")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds per point")
    parser.add_argument("--diffusion-config", nargs="*", default=[], metavar="NAME=VALUE",
                        help="DiffusionConfig fields for the diffusion arm (its `finetune --config`), e.g. "
                             "sampler=ddpm schedule=linear for TorchRL's own 100-step chain, which costs ~10x the "
                             "default 10 DDIM steps at every query on CPU (results/diffusion_sampler/)")
    grid.diffusion_budget_argument(parser)
    parser.add_argument("--diffusion-ema", type=float, default=None, metavar="DECAY",
                        help="the diffusion arm keeps a moving average of its weights (its `finetune --ema`), as "
                             "Diffusion Policy does; its points are then named ..._ema (default: none)")
    args = parser.parse_args()
    paths = grid.resolve_defaults(args)
    work, results = pathlib.Path(args.work) / args.task, pathlib.Path(args.results) / args.task

    prep = grid.task_data_job(paths, args.task, episodes=max(args.demos) + max(2, max(args.demos) // 10))
    grid.run_jobs([prep], parallel=1, log_dir=work / "logs", dry_run=args.dry_run, report_only=args.report_only)
    data = [paths["encoded"] / args.task]
    arm_config = {"rpt": (), "scratch": grid.trunk_overrides(paths["pretrain"]), "act": (),
                  "diffusion": tuple(args.diffusion_config)}
    points = results / "points"  # finished points, committed: a later session does not train them again
    label = {arm: grid.arm_label(arm, args.diffusion_budget, args.diffusion_ema) for arm in args.arms}
    jobs, runs = [], {}
    # seed-major order: a stopped run has every point at its first seeds before any at the last
    for seed in args.seeds:
        for demos in args.demos:
            for arm in args.arms:
                run = work / run_name(label[arm], demos, seed)
                grid.restore_point(run, points)
                epochs = grid.scaled_epochs(args.epochs, demos, max(args.demos))
                epochs *= args.diffusion_budget if arm == "diffusion" else 1
                diffusion = arm == "diffusion"
                grid.reuse_pipeline_run(run, paths, init=arm, task=args.task, demos=demos, epochs=epochs,
                                        eval_episodes=args.eval_episodes, seed=seed, **grid.policy_settings(args),
                                        peer_config=arm_config[arm] if diffusion else (),
                                        ema=args.diffusion_ema if diffusion else None)
                jobs.append(grid.Job(run.name, grid.finetune_steps(
                    data=data, init=paths["pretrain"] if arm == "rpt" else "scratch", run=run, task=args.task,
                    episodes=demos, epochs=epochs, eval_episodes=args.eval_episodes, seed=seed,
                    method=arm if arm in ("act", "diffusion") else "rpt",
                    config=arm_config[arm], ema=args.diffusion_ema if diffusion else None,
                    **grid.policy_settings(args))))
                runs.setdefault((label[arm], demos), []).append(run)
    grid.run_point_jobs(jobs, {job.name: work / job.name for job in jobs}, points, args, log_dir=work / "logs")
    if args.dry_run:
        return
    flags = compare.point_flags(runs)
    from rpt_torchrl.machine import machine_description

    argv = grid.script_argv()
    arms = [label[arm] for arm in args.arms]
    table = compare.write_comparison(
        results, title=f"Sample complexity on {args.task}: {', '.join(arms)}", x_name="demos", flags=flags,
        arms=arms, xs=args.demos, reference=arms[0], argv=argv, machine=machine_description(),
        commands=[step.recorded_command for job in [prep, *jobs] for step in job.steps],
        notes=f"Training seeds {', '.join(map(str, args.seeds))}; fine-tuning epochs scaled to equal gradient steps "
              f"({args.epochs} at {max(args.demos)} demos); evaluation seeds 1000000.. (unseen layouts)."
              + (f" Diffusion arm: {' '.join(args.diffusion_config)}." if args.diffusion_config else "")
              + (f" {label['diffusion']}: the diffusion arm at {args.diffusion_budget}x those gradient steps."
                 if args.diffusion_budget > 1 and "diffusion" in label else "")
              + (f" The diffusion arm's weights are a moving average (--ema {args.diffusion_ema})."
                 if args.diffusion_ema and "diffusion" in label else ""),
        encoders=compare.point_encoders(runs), measured_on=compare.point_machines(runs))
    compare.plot_comparison(results / "success.png", table["rows"], x_name="demos", arms=arms,
                            xlabel="fine-tuning demonstrations", title=f"{args.task}: success vs demonstrations")
    print((results / "table.md").read_text())


if __name__ == "__main__":
    sys.exit(grid.run_script(main))
