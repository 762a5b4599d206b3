"""Issue 7 (b): cross-task transfer, and pre-training data with failures, fine-tuned on stack.

Fine-tunes on the first N stack demonstrations from four starting points, each evaluated on
unseen stack layouts:

- ``scratch``: no pre-training (same trunk, same frozen vision);
- ``pick+bin_pick``: the ``--base`` pipeline's pre-training run (other tasks only);
- ``stack``: pre-trained on the stack episodes themselves (in-task);
- ``pick+bin_pick (with failures)``: like the base run, but bin_pick collected with
  ``--noise-scale`` times the expert's pose noise and its failed episodes kept.

Every start fine-tunes for the gradient steps the base run's demo count gets in ``--epochs``
(:func:`grid.scaled_epochs`), as sample_complexity does: ``--points-from`` that experiment's
work directory on the same task links its ``scratch_N`` / ``rpt_N`` points as the scratch and
base rows when they are the same runs (:func:`grid.reuse_point`) instead of training them again.

    python experiments/cross_task.py --base runs/small --demos 50 \
        --points-from runs/experiments/sample_complexity/stack
"""

from __future__ import annotations

import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))

import grid  # noqa: E402


def main() -> None:
    parser = grid.experiment_parser(__doc__, name="cross_task", task="stack")
    parser.add_argument("--demos", type=int, default=50)
    parser.add_argument("--inits", nargs="+", default=["scratch", "base", "in_task", "with_failures"],
                        choices=["scratch", "base", "in_task", "with_failures"])
    parser.add_argument("--noise-scale", type=float, default=4.0, help="expert pose noise of the failures variant")
    parser.add_argument("--pretrain-epochs", type=int, default=None, help="default: the base run's")
    parser.add_argument("--points-from", default=None, metavar="DIR",
                        help="a sample_complexity work directory on this task whose identical scratch/base points "
                             "are linked instead of trained again")
    args = parser.parse_args()
    paths = grid.resolve_defaults(args)
    work, results = pathlib.Path(args.work) / args.task, pathlib.Path(args.results) / args.task
    base_summary = json.loads((paths["pretrain"] / "summary.json").read_text())
    pre_epochs = args.pretrain_epochs or base_summary["epochs"]
    trunk = grid.trunk_overrides(paths["pretrain"])
    base_data = grid.pretrain_data(paths["pretrain"])
    base_demos = grid.base_report(paths).get("preset_settings", {}).get("demos", args.demos)
    epochs = grid.scaled_epochs(args.epochs, args.demos, base_demos)
    bin_pick_episodes = json.loads((paths["encoded"] / "bin_pick" / "meta.json").read_text())["num_episodes"]

    prep = [grid.task_data_job(paths, args.task, episodes=args.demos + max(2, args.demos // 10))]
    if "with_failures" in args.inits:
        prep.append(grid.task_data_job(paths, "bin_pick", episodes=bin_pick_episodes, keep_failures=True,
                                       name="bin_pick_with_failures", noise_scale=args.noise_scale))
    grid.run_jobs(prep, parallel=len(prep), log_dir=work / "logs", dry_run=args.dry_run, report_only=args.report_only)

    failures_data = [p for p in base_data if not p.rstrip("/").endswith("bin_pick")]
    failures_data.append(str(paths["encoded"] / "bin_pick_with_failures"))
    sources = {"scratch": ("scratch", None), "base": ("pick+bin_pick", None),
               "in_task": (args.task, [str(paths["encoded"] / args.task)]),
               "with_failures": ("pick+bin_pick (with failures)", failures_data)}
    jobs, keys = [], []
    for init in args.inits:
        label, data = sources[init]
        run = work / init
        steps = []
        if init in ("scratch", "base"):
            start = "scratch" if init == "scratch" else paths["pretrain"]
            if args.points_from:  # sample_complexity names its points <init>_<demos>, init rpt or scratch
                source = pathlib.Path(args.points_from) / f"{'rpt' if init == 'base' else 'scratch'}_{args.demos}"
                grid.reuse_point(run, source, data=[paths["encoded"] / args.task], init=start, task=args.task,
                                 demos=args.demos, epochs=epochs, eval_episodes=args.eval_episodes,
                                 **grid.policy_settings(args))
        else:
            start = run / "pretrain"
            steps.append(grid.pretrain_step(data=data, run=start, epochs=pre_epochs,
                                            config=grid.pretrain_overrides(paths["pretrain"])))
        steps += grid.finetune_steps(data=[paths["encoded"] / args.task], init=start, run=run, task=args.task,
                                     episodes=args.demos, epochs=epochs, eval_episodes=args.eval_episodes,
                                     **grid.policy_settings(args),
                                     config=trunk if init == "scratch" else ())
        jobs.append(grid.Job(init, steps))
        keys.append((label, run))
    grid.run_jobs(jobs, parallel=args.parallel, log_dir=work / "logs", dry_run=args.dry_run,
                  report_only=args.report_only)
    if args.dry_run:
        return
    points = [(job, grid.point(run, pretraining=label)) for job, (label, run) in zip(jobs, keys)]
    rows = grid.write_results(results, title=f"Cross-task transfer and failures: fine-tuned on {args.task}, "
                              f"{args.demos} demos", points=points, columns=["pretraining"], prep=prep, argv=sys.argv)
    grid.plot_rates(results / "success.png", {"": ([r["pretraining"] for r in rows], rows)},
                    xlabel="pre-training data", title=f"{args.task}, {args.demos} demos", categorical=True)
    print((results / "table.md").read_text())


if __name__ == "__main__":
    sys.exit(grid.run_script(main))
