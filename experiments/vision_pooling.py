"""Which latent of the frozen encoder: mean of the patch tokens (the paper) vs keypoints vs CLS.

The ``--base`` pipeline run's encoder, datasets and fine-tuning recipe, with only the pooling of
the frozen tokens changed (``rpt-torchrl encode --pool``): the target task's dataset is encoded
again with each ``--pools`` entry, a scratch actor (the base run's trunk) is fine-tuned on the
same demos and evaluated on unseen layouts. ``--inits rpt`` also pre-trains, as the base run
did, on its pre-training datasets encoded the same way. The base run's own pooling reuses its
points.

    python experiments/vision_pooling.py --base runs/small --task pick --pools mean keypoints --inits scratch rpt
"""

from __future__ import annotations

import json
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))

import grid  # noqa: E402

from rpt_torchrl.vision.vit import POOLS  # noqa: E402


def encode_step(paths: dict[str, pathlib.Path], name: str, pool: str, out: pathlib.Path) -> grid.Step:
    argv = ["rpt-torchrl", "encode", "--data", str(paths["data"] / name), "--encoder", str(paths["encoder"]),
            "--pool", pool, "--out", str(out), "--quiet"]
    return grid.Step(argv, out / "meta.json")


def main() -> None:
    parser = grid.experiment_parser(__doc__, name="vision_pooling")
    parser.add_argument("--pools", nargs="+", default=["mean", "keypoints"], choices=list(POOLS))
    parser.add_argument("--inits", nargs="+", default=["scratch"], choices=["rpt", "scratch"],
                        help="rpt: pre-train on the base run's pre-training data encoded with the same pooling")
    args = parser.parse_args()
    paths = grid.resolve_defaults(args)
    work, results = pathlib.Path(args.work) / args.task, pathlib.Path(args.results) / args.task
    base_meta = json.loads((paths["encoded"] / args.task / "meta.json").read_text())
    base_pool = base_meta["encoder"]["pool"]
    report = json.loads((paths["base"] / "report.json").read_text())
    demos = report["preset_settings"]["demos"]
    pretrain_names = [pathlib.Path(d).name for d in grid.pretrain_data(paths["pretrain"])]
    base_pretrain = json.loads((paths["pretrain"] / "summary.json").read_text())
    pretrain_config = grid.pretrain_overrides(paths["pretrain"])

    prep, first, later, keys = [], [], [], []
    for pool in args.pools:
        encoded = paths["encoded"] if pool == base_pool else work / pool / "encoded"
        pretrain = paths["pretrain"] if pool == base_pool else work / pool / "pretrain"
        if pool != base_pool:
            names = sorted({args.task, *(pretrain_names if "rpt" in args.inits else [])})
            steps = [encode_step(paths, name, pool, encoded / name) for name in names]
            if "rpt" in args.inits:
                steps.append(grid.pretrain_step(data=[encoded / n for n in pretrain_names], run=pretrain,
                                                epochs=base_pretrain["epochs"], config=pretrain_config))
            prep.append(grid.Job(f"encode_{pool}", steps))
        for init in args.inits:
            run = work / pool / init
            if pool == base_pool:
                grid.reuse_pipeline_run(run, paths, init=init, task=args.task, demos=demos, epochs=args.epochs,
                                        eval_episodes=args.eval_episodes, **grid.policy_settings(args))
            job = grid.Job(f"{pool}_{init}", grid.finetune_steps(
                data=[encoded / args.task], init=pretrain if init == "rpt" else "scratch", run=run, task=args.task,
                episodes=demos, epochs=args.epochs, eval_episodes=args.eval_episodes,
                config=grid.trunk_overrides(paths["pretrain"]) if init == "scratch" else (),
                **grid.policy_settings(args)))
            # a point needs its pooling's encoding (and pre-training): those run first
            (first if pool == base_pool else later).append(job)
            keys.append((job, pool, init, run))
    for phase in ([*prep, *first], later):
        grid.run_jobs(phase, parallel=args.parallel, log_dir=work / "logs", dry_run=args.dry_run,
                      report_only=args.report_only)
    if args.dry_run:
        return
    points = [(job, grid.point(run, pool=pool, init=init, demos=demos)) for job, pool, init, run in keys]
    rows = grid.write_results(results, title=f"Frozen-latent pooling on {args.task}, {demos} demos", points=points,
                              columns=["pool", "init", "demos"], prep=prep, argv=sys.argv,
                              notes=f"One encoder ({paths['encoder']}), the base run's trunk, epochs and execution; "
                                    f"only the pooling of the frozen tokens differs (the base run's: {base_pool}).")
    series = {init: ([r["pool"] for r in rows if r["init"] == init], [r for r in rows if r["init"] == init])
              for init in args.inits}
    grid.plot_rates(results / "success.png", series, xlabel="pooling of the frozen tokens",
                    title=f"{args.task}, {demos} demos: which latent", categorical=True)
    print((results / "table.md").read_text())


if __name__ == "__main__":
    sys.exit(grid.run_script(main))
