"""Issue 7 (c): linear probe vs partial (last 1–3 blocks) vs full fine-tuning of the pre-trained trunk.

Every mode starts from the ``--base`` pipeline's pre-training run and fine-tunes on the same
first N demonstrations (``head`` trains the action read-out only; ``K`` the last K blocks and the
read-out; ``all`` everything), then is evaluated on unseen layouts.

    python experiments/finetune_modes.py --base runs/small --task pick --demos 100 --modes head 1 2 3 all
"""

from __future__ import annotations

import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))

import grid  # noqa: E402


def main() -> None:
    parser = grid.experiment_parser(__doc__, name="finetune_modes")
    parser.add_argument("--demos", type=int, default=100)
    parser.add_argument("--modes", nargs="+", default=["head", "1", "2", "3", "all"],
                        help="head (linear probe), K (last K blocks), all (full fine-tuning)")
    args = parser.parse_args()
    paths = grid.resolve_defaults(args)
    work, results = pathlib.Path(args.work) / args.task, pathlib.Path(args.results) / args.task

    prep = grid.task_data_job(paths, args.task, episodes=args.demos + max(2, args.demos // 10))
    grid.run_jobs([prep], parallel=1, log_dir=work / "logs", dry_run=args.dry_run, report_only=args.report_only)
    jobs, keys = [], []
    for mode in args.modes:
        run = work / f"trainable_{mode}"
        grid.reuse_pipeline_run(run, paths, init="rpt", task=args.task, demos=args.demos, epochs=args.epochs,
                                eval_episodes=args.eval_episodes, trainable=mode,
                                **grid.policy_settings(args))
        jobs.append(grid.Job(f"trainable_{mode}", grid.finetune_steps(
            data=[paths["encoded"] / args.task], init=paths["pretrain"], run=run, task=args.task,
            episodes=args.demos, epochs=args.epochs, eval_episodes=args.eval_episodes, trainable=mode,
            **grid.policy_settings(args))))
        keys.append((mode, run))
    grid.run_jobs(jobs, parallel=args.parallel, log_dir=work / "logs", dry_run=args.dry_run,
                  report_only=args.report_only)
    if args.dry_run:
        return
    label = {"head": "linear probe", "all": "full"}
    points = [(job, grid.point(run, trainable=mode, mode=label.get(mode, f"last {mode} block(s)")))
              for job, (mode, run) in zip(jobs, keys)]
    rows = grid.write_results(results, title=f"Linear probe vs partial vs full fine-tuning on {args.task}, "
                              f"{args.demos} demos", points=points, columns=["mode", "trainable"], prep=[prep],
                              argv=sys.argv)
    grid.plot_rates(results / "success.png", {"RPT": ([r["mode"] for r in rows], rows)}, xlabel="fine-tuned part",
                    title=f"{args.task}, {args.demos} demos: what is fine-tuned", categorical=True)
    print((results / "table.md").read_text())


if __name__ == "__main__":
    sys.exit(grid.run_script(main))
