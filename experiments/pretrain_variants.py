"""Issue 7 (d) and (e): pre-training variants — masking strategy, mask ratio range, context length.

Each variant pre-trains its own trunk on the ``--base`` pipeline's pre-training data (same
epochs as the base run), then fine-tunes on the first N demonstrations of ``--task`` and is
evaluated on unseen layouts. The base run's own variant is reused, not trained again. Fewer
demos than the base run's get proportionally more epochs (:func:`grid.scaled_epochs`). A task
or demo count other than the base run's keeps the variants' pre-training and puts its points in
``<variant>/<task>_<demos>/`` and its table in ``results/pretrain_variants/<study>_<task>_<demos>/``;
``--points-from`` a sample_complexity work directory on that task links its ``rpt_<demos>`` point
as the base variant's.

    python experiments/pretrain_variants.py --base runs/small --study masking
    python experiments/pretrain_variants.py --base runs/small --study masking --task stack --demos 50 \
        --points-from runs/experiments/sample_complexity/stack
    python experiments/pretrain_variants.py --base runs/small --study context_length
    python experiments/pretrain_variants.py --base runs/small --study custom --variants "masking=causal" ...
"""

from __future__ import annotations

import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))

import grid  # noqa: E402

STUDIES = {
    "masking": ["masking=token", "masking=timestep", "masking=modality", "masking=causal",
                "mask_ratio_range=0.1,0.9", "mask_ratio_range=0.4,0.9"],
    "context_length": ["context_length=1", "context_length=4", "context_length=8", "context_length=16"],
}
"""Each variant is RPTConfig changes (space-separated NAME=VALUE) relative to the base run."""


def main() -> None:
    parser = grid.experiment_parser(__doc__, name="pretrain_variants")
    parser.add_argument("--study", default="masking", choices=[*STUDIES, "custom"])
    parser.add_argument("--variants", nargs="+", default=None, help="override the study's variants")
    parser.add_argument("--demos", type=int, default=100)
    parser.add_argument("--pretrain-epochs", type=int, default=None, help="default: the base run's")
    parser.add_argument("--points-from", default=None, metavar="DIR",
                        help="a sample_complexity work directory on --task whose rpt_<demos> point is the base "
                             "variant's (linked when it is the same run)")
    args = parser.parse_args()
    paths = grid.resolve_defaults(args)
    variants = args.variants or STUDIES.get(args.study)
    if not variants:
        parser.error("--study custom needs --variants")
    base_run = grid.base_report(paths)
    base_task = base_run.get("task", args.task)
    base_demos = base_run.get("preset_settings", {}).get("demos", args.demos)
    # the base run's own task and demo count keep the original layout: <variant>/finetune, results/<study>/
    point_dir = "" if (args.task, args.demos) == (base_task, base_demos) else f"{args.task}_{args.demos}"
    work = pathlib.Path(args.work) / args.study
    results = pathlib.Path(args.results) / (f"{args.study}_{point_dir}" if point_dir else args.study)
    epochs = grid.scaled_epochs(args.epochs, args.demos, base_demos)
    base_summary = json.loads((paths["pretrain"] / "summary.json").read_text())
    pre_epochs = args.pretrain_epochs or base_summary["epochs"]
    base_config = {pair.split("=")[0]: pair.split("=")[1] for pair in grid.trunk_overrides(paths["pretrain"])}
    base_config.update(grid.masking_settings(paths["pretrain"]))
    pretrain_data = grid.pretrain_data(paths["pretrain"])

    prep = grid.task_data_job(paths, args.task, episodes=args.demos + max(2, args.demos // 10))
    grid.run_jobs([prep], parallel=1, log_dir=work / "logs", dry_run=args.dry_run, report_only=args.report_only)
    jobs, keys = [], []
    for variant in variants:
        changes = dict(pair.split("=", 1) for pair in variant.split())
        name = "_".join(f"{k}-{v}" for k, v in changes.items()).replace(",", "-")
        pretrain_run = work / name
        run = pretrain_run / point_dir if point_dir else pretrain_run
        is_base = all(base_config.get(k) == v for k, v in changes.items()) and pre_epochs == base_summary["epochs"]
        steps = []
        if is_base:
            init = paths["pretrain"]
            grid.reuse_pipeline_run(run, paths, init="rpt", task=args.task, demos=args.demos, epochs=epochs,
                                    eval_episodes=args.eval_episodes, **grid.policy_settings(args))
            if args.points_from:
                grid.reuse_point(run, pathlib.Path(args.points_from) / f"rpt_{args.demos}",
                                 data=[paths["encoded"] / args.task], init=init, task=args.task, demos=args.demos,
                                 epochs=epochs, eval_episodes=args.eval_episodes, **grid.policy_settings(args))
        else:
            init = pretrain_run / "pretrain"
            config = [f"{k}={v}" for k, v in {**{k: base_config[k] for k in base_config}, **changes}.items()]
            steps.append(grid.pretrain_step(data=pretrain_data, run=init, epochs=pre_epochs, config=config))
        steps += grid.finetune_steps(data=[paths["encoded"] / args.task], init=init, run=run, task=args.task,
                                     episodes=args.demos, epochs=epochs, eval_episodes=args.eval_episodes,
                                     **grid.policy_settings(args))
        jobs.append(grid.Job(name, steps))
        keys.append((variant, run, init, is_base))
    grid.run_jobs(jobs, parallel=args.parallel, log_dir=work / "logs", dry_run=args.dry_run,
                  report_only=args.report_only)
    if args.dry_run:
        return
    points = []
    for job, (variant, run, init, is_base) in zip(jobs, keys):
        row = grid.point(run, variant=variant + (" (base run)" if is_base else ""))
        if row is not None:
            pre = json.loads((init / "summary.json").read_text())["validation"] or {}
            row["pretrain_val_loss"] = round(pre.get("masked_loss", float("nan")), 4)
        points.append((job, row))
    rows = grid.write_results(results, title=f"Pre-training variants ({args.study}): fine-tuned on {args.task}, "
                              f"{args.demos} demos", points=points, columns=["variant", "pretrain_val_loss"],
                              prep=[prep], argv=sys.argv,
                              notes="pretrain_val_loss: each variant's own held-out masked loss (its own masks, "
                                    "so not comparable across masking strategies).")
    grid.plot_rates(results / "success.png", {"RPT": ([r["variant"].split(" ")[0] for r in rows], rows)},
                    xlabel="pre-training variant", title=f"{args.task}, {args.demos} demos: {args.study}",
                    categorical=True)
    print((results / "table.md").read_text())


if __name__ == "__main__":
    sys.exit(grid.run_script(main))
