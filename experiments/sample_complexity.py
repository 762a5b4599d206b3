"""Issue 7 (a): success vs number of fine-tuning demonstrations, RPT pre-training vs scratch.

For each demo count N and each init (the ``--base`` pipeline's pre-training run, or scratch
with the same trunk and the same frozen vision), fine-tune on the first N demonstrations of
``--task`` and evaluate on ``--eval-episodes`` unseen layouts. Fewer demonstrations get
proportionally more epochs (:func:`grid.scaled_epochs`), so every point has the same gradient
steps. A task the base run did not collect (stack) is collected and encoded with the base
run's encoder first.

    python experiments/sample_complexity.py --base runs/small --task pick --demos 10 25 50 100
    python experiments/sample_complexity.py --base runs/small --task stack --demos 25 50 100
"""

from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))

import grid  # noqa: E402


def main() -> None:
    parser = grid.experiment_parser(__doc__, name="sample_complexity")
    parser.add_argument("--demos", type=int, nargs="+", default=[10, 25, 50, 100])
    parser.add_argument("--inits", nargs="+", default=["rpt", "scratch"], choices=["rpt", "scratch"])
    args = parser.parse_args()
    paths = grid.resolve_defaults(args)
    work, results = pathlib.Path(args.work) / args.task, pathlib.Path(args.results) / args.task

    prep = grid.task_data_job(paths, args.task, episodes=max(args.demos) + max(2, max(args.demos) // 10))
    grid.run_jobs([prep], parallel=1, log_dir=work / "logs", dry_run=args.dry_run, report_only=args.report_only)
    data = [paths["encoded"] / args.task]
    scratch_config = grid.trunk_overrides(paths["pretrain"])
    jobs, keys = [], []
    for demos in args.demos:
        for init in args.inits:
            run = work / f"{init}_{demos}"
            epochs = grid.scaled_epochs(args.epochs, demos, max(args.demos))
            grid.reuse_pipeline_run(run, paths, init=init, task=args.task, demos=demos, epochs=epochs,
                                    eval_episodes=args.eval_episodes, **grid.policy_settings(args))
            jobs.append(grid.Job(f"{init}_{demos}", grid.finetune_steps(
                data=data, init=paths["pretrain"] if init == "rpt" else "scratch", run=run, task=args.task,
                episodes=demos, epochs=epochs, eval_episodes=args.eval_episodes,
                **grid.policy_settings(args),
                config=scratch_config if init == "scratch" else ())))
            keys.append((init, demos, run))
    grid.run_jobs(jobs, parallel=args.parallel, log_dir=work / "logs", dry_run=args.dry_run,
                  report_only=args.report_only)
    if args.dry_run:
        return
    points = [(job, grid.point(run, init=init, demos=demos)) for job, (init, demos, run) in zip(jobs, keys)]
    rows = grid.write_results(results, title=f"Sample complexity on {args.task}: RPT vs scratch", points=points,
                              columns=["init", "demos"], prep=[prep], argv=sys.argv)
    series = {init: ([r["demos"] for r in rows if r["init"] == init], [r for r in rows if r["init"] == init])
              for init in args.inits}
    grid.plot_rates(results / "success.png", series, xlabel="fine-tuning demonstrations",
                    title=f"{args.task}: success vs demonstrations")
    print((results / "table.md").read_text())


if __name__ == "__main__":
    sys.exit(grid.run_script(main))
