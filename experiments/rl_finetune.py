"""Issue 21: does RL fine-tuning improve the small run's behaviour-cloned actors, and does pre-training help it?

For each arm (``rpt``: fine-tuned from the base run's pre-training; ``scratch``: the same network
untrained), on ``--task``:

1. behaviour cloning on the first ``--demos`` demonstrations, the sample-complexity grid's command
   (its run is linked as ``<arm>/finetune``, not trained again, when ``--bc-from`` holds it);
2. evaluation of the BC actor on ``--eval-episodes`` unseen layouts (*before*), temporal ensembling;
3. ``--algorithm ppo``: ``rpt-torchrl rl-finetune`` for ``--steps`` env steps (PPO on a bounded
   residual, success reward); ``--algorithm self-imitation``: ``rpt-torchrl collect --policy`` keeps
   ``--rollouts`` successful episodes of the BC actor on new layouts (seeds from 2 000 000), they are
   encoded with the base run's encoder, and the arm is behaviour-cloned again, from the same
   initialisation, on them plus the same demonstrations, with the BC actor's gradient steps
   (success-filtered self-imitation);
4. evaluation of the result on the same layouts (*after*).

The table gives before and after per arm, after − before on the shared layouts (paired bootstrap,
Newcombe beside it), RPT − scratch after RL, and what RL cost: env steps, wall time, steps per
second. The per-iteration success of the training episodes goes to ``progress.png``.

    python experiments/rl_finetune.py --base runs/small --task pick --demos 100 --steps 15000 \\
        --bc-from runs/experiments/sample_complexity/pick
    python experiments/rl_finetune.py --base runs/small --task pick --demos 100 --algorithm self-imitation \\
        --rollouts 100 --work runs/experiments/self_imitation --results results/rl_finetune/self_imitation
"""

from __future__ import annotations

import json
import math
import pathlib
import shlex
import sys

sys.path.insert(0, str(pathlib.Path(__file__).parent))

import compare  # noqa: E402
import grid  # noqa: E402

ARMS = ("rpt", "scratch")
ALGORITHMS = ("ppo", "self-imitation")
ROUND_SEED_STRIDE = 10_000
"""Round r of self-imitation practises on layouts from ``RL_SEED + (r - 1) * ROUND_SEED_STRIDE``: new ones each round."""


def round_suffix(round_index: int) -> str:
    """``""`` for round 1 (the directory names of a one-round run), ``"_<r>"`` after."""
    return "" if round_index == 1 else f"_{round_index}"


def point_files(algorithm: str, rounds: int = 1) -> dict[str, str]:
    """What a finished arm keeps in the repository (``results/rl_finetune/<task>/points/<arm>/``)."""
    if algorithm == "ppo":
        return {"before.json": "before/results.json", "after.json": "after/results.json",
                "bc_summary.json": "finetune/summary.json", "rl_summary.json": "rl/summary.json",
                "progress.json": "rl/progress.json"}
    files = {"before.json": "before/results.json", "bc_summary.json": "finetune/summary.json"}
    for r in range(1, rounds + 1):
        x = round_suffix(r)
        files |= {f"after{x}.json": f"after{x}/results.json", f"rollouts{x}.json": f"rollouts{x}/meta.json",
                  f"imitation{x}_summary.json": f"imitation{x}/finetune/summary.json"}
    return files


def evaluate_step(policy: pathlib.Path, out: pathlib.Path, *, task: str, episodes: int, workers: int,
                  temporal_ensemble: float | None) -> grid.Step:
    argv = ["rpt-torchrl", "evaluate", "--policy", str(policy), "--task", task, "--episodes", str(episodes),
            "--seed", str(grid.EVAL_SEED), "--workers", str(workers), "--threads", "1", "--out", str(out), "--quiet"]
    if temporal_ensemble:
        argv += ["--temporal-ensemble", str(temporal_ensemble)]
    return grid.Step(argv, out / "results.json", min_episodes=episodes)


def rl_step(run: pathlib.Path, *, task: str, steps: int, workers: int, extra: list[str]) -> grid.Step:
    argv = ["rpt-torchrl", "rl-finetune", "--policy", str(run / "finetune"), "--task", task, "--out", str(run / "rl"),
            "--steps", str(steps), "--workers", str(workers), "--threads", "1", *extra]
    if (run / "rl" / "checkpoint.pt").exists():
        argv.append("--resume")
    return grid.Step(argv, run / "rl" / "summary.json")


def self_imitation_steps(run: pathlib.Path, paths: dict[str, pathlib.Path], *, task: str, rollouts: int,
                         decay: float, keep_failures: bool = False, round_index: int = 1,
                         **finetune: object) -> list[grid.Step]:
    """Round ``round_index`` of self-imitation: collect ``rollouts`` successful episodes of the last
    round's actor (round 1: ``run/finetune``, the BC actor) on new RL training layouts, encode them with
    the base run's encoder, and behaviour-clone again from the same initialisation on every round's
    rollouts so far and the demonstrations (``finetune``: :func:`grid.finetune_steps`'s options,
    ``episodes`` the demonstrations)."""
    from rpt_torchrl.agents.rl_finetune import RL_SEED

    x = round_suffix(round_index)
    actor = run / "finetune" if round_index == 1 else run / f"imitation{round_suffix(round_index - 1)}" / "finetune"
    collect = ["rpt-torchrl", "collect", "--task", task, "--policy", str(actor), "--episodes", str(rollouts),
               "--seed", str(RL_SEED + (round_index - 1) * ROUND_SEED_STRIDE), "--decay", str(decay),
               "--out", str(run / f"rollouts{x}"), "--quiet"]
    if keep_failures:
        collect.append("--keep-failures")
    encode = ["rpt-torchrl", "encode", "--data", str(run / f"rollouts{x}"), "--encoder", str(paths["encoder"]),
              "--out", str(run / f"rollouts{x}_encoded"), "--quiet"]
    demos, epochs = finetune.pop("episodes"), finetune.pop("epochs")
    own = [run / f"rollouts{round_suffix(r)}_encoded" for r in range(1, round_index + 1)]
    # the rollouts first: finetune's "first N episodes" are then all of them and the first demonstrations;
    # the BC actor's gradient steps (fewer epochs over more episodes), so a gain is the data's, not more training
    again = grid.finetune_steps(data=[*own, paths["encoded"] / task], run=run / f"imitation{x}", task=task,
                                episodes=len(own) * rollouts + demos, eval_episodes=0,
                                epochs=math.ceil(epochs * demos / (demos + len(own) * rollouts)), **finetune)
    return [grid.Step(collect, run / f"rollouts{x}" / "meta.json", min_episodes=rollouts),
            grid.Step(encode, run / f"rollouts{x}_encoded" / "meta.json", min_episodes=rollouts), *again]


def stages(args) -> list[str]:
    """The evaluated stages of an arm, in order: ``before``, then ``after`` of each round."""
    rounds = 1 if args.algorithm == "ppo" else args.rounds
    return ["before", *(f"after{round_suffix(r)}" for r in range(1, rounds + 1))]


def main() -> None:
    parser = grid.experiment_parser(__doc__, name="rl_finetune")
    parser.add_argument("--demos", type=int, default=100, help="behaviour-cloning demonstrations")
    parser.add_argument("--arms", nargs="+", default=list(ARMS), choices=ARMS)
    parser.add_argument("--steps", type=int, default=15_000, help="RL env steps per arm")
    parser.add_argument("--workers", type=int, default=2, help="env processes of each RL run and evaluation")
    parser.add_argument("--bc-from", default=None,
                        help="a sample-complexity work directory whose <arm>_<demos>/finetune runs are this "
                             "experiment's BC actors (the same command: linked, not trained again)")
    parser.add_argument("--rl-args", default="", help="more rl-finetune flags, one string: '--critic-warmup 2'")
    parser.add_argument("--algorithm", default="ppo", choices=ALGORITHMS,
                        help="ppo: rl-finetune's residual PPO; self-imitation: behaviour cloning again on the "
                             "actor's own successful episodes")
    parser.add_argument("--rollouts", type=int, default=100,
                        help="self-imitation: successful episodes of the BC actor to add to its demonstrations")
    parser.add_argument("--rounds", type=int, default=1,
                        help="self-imitation: rounds, each collecting --rollouts successes of the last round's actor "
                             "and cloning again on all of them and the demos; each round is evaluated")
    parser.add_argument("--rollout-failures", action="store_true",
                        help="self-imitation: keep failed rollouts too (plain BC on its own episodes; a wiring check "
                             "for actors that never succeed)")
    parser.set_defaults(eval_episodes=200)  # the 200 episodes before and after
    args = parser.parse_args()
    if args.rounds < 1:
        parser.error(f"--rounds must be at least 1; got {args.rounds}")
    if args.rounds > 1 and args.algorithm != "self-imitation":
        parser.error("--rounds applies to --algorithm self-imitation; drop it or pass --algorithm self-imitation")
    files = point_files(args.algorithm, args.rounds)
    paths = grid.resolve_defaults(args)
    work, results = pathlib.Path(args.work) / args.task, pathlib.Path(args.results) / args.task
    points = results / "points"
    data = [paths["encoded"] / args.task]
    jobs = []
    for arm in args.arms:
        run = work / arm
        source = pathlib.Path(args.bc_from) / f"{arm}_{args.demos}" / "finetune" if args.bc_from else None
        if source is not None and (source / "checkpoint.pt").exists() and not (run / "finetune").exists():
            run.mkdir(parents=True, exist_ok=True)  # linked before restoring: a restored summary would block it
            (run / "finetune").symlink_to(source.resolve(), target_is_directory=True)
        grid.restore_point(run, points, files=files)
        arm_settings = dict(init=paths["pretrain"] if arm == "rpt" else "scratch", task=args.task,
                            epochs=args.epochs, config=grid.trunk_overrides(paths["pretrain"]) if arm == "scratch"
                            else (), **grid.policy_settings(args))
        bc = grid.finetune_steps(run=run, episodes=args.demos, eval_episodes=0, data=data, **arm_settings)
        settings = dict(task=args.task, episodes=args.eval_episodes, workers=args.workers,
                        temporal_ensemble=args.temporal_ensemble)
        if args.algorithm == "ppo":
            improve = [rl_step(run, task=args.task, steps=args.steps, workers=args.workers,
                               extra=shlex.split(args.rl_args)),
                       evaluate_step(run / "rl", run / "after", **{**settings, "temporal_ensemble": None})]
        else:
            improve = []
            for r in range(1, args.rounds + 1):
                x = round_suffix(r)
                improve += [*self_imitation_steps(run, paths, rollouts=args.rollouts, episodes=args.demos,
                                                  decay=args.temporal_ensemble or 0.01, round_index=r,
                                                  keep_failures=args.rollout_failures, **arm_settings),
                            evaluate_step(run / f"imitation{x}" / "finetune", run / f"after{x}", **settings)]
        jobs.append(grid.Job(arm, [*bc, evaluate_step(run / "finetune", run / "before", **settings), *improve]))
    grid.run_point_jobs(jobs, {job.name: work / job.name for job in jobs}, points, args, log_dir=work / "logs",
                        files=files)
    if args.dry_run:
        return
    write_table(results, work, args, jobs)
    print((results / "table.md").read_text())


def write_table(results: pathlib.Path, work: pathlib.Path, args, jobs) -> None:
    from rpt_torchrl.machine import machine_description

    flags, rows, diffs, costs = {}, [], [], []
    method = "RL" if args.algorithm == "ppo" else "self-imitation"
    evaluated = stages(args)
    for arm in args.arms:
        for stage in evaluated:
            found = compare.outcomes([work / arm / stage / "results.json"], first_layout=grid.EVAL_SEED)
            if found is not None:
                flags[arm, stage] = found
                rows.append({"arm": arm, "stage": stage, **compare.summarize(found)})
        for stage in evaluated[1:]:
            if (arm, "before") in flags and (arm, stage) in flags:
                diffs.append({"arms": f"{arm}: {stage} {method} - before",
                              **compare.difference(flags[arm, stage], flags[arm, "before"])})
        if args.algorithm == "ppo":
            costs += [c for c in [ppo_cost(arm, work / arm)] if c]
        else:
            costs += [c for r in range(1, len(evaluated))
                      for c in [rollout_cost(arm, work / arm, round_index=r)] if c]
    for stage in (evaluated[-1], "before"):
        if ("rpt", stage) in flags and ("scratch", stage) in flags:
            diffs.append({"arms": f"{stage} {method}: rpt - scratch",
                          **compare.difference(flags["rpt", stage], flags["scratch", stage])})
    argv = grid.script_argv()
    what = (f"{args.steps} env steps of residual PPO" if args.algorithm == "ppo" else
            f"self-imitation on {args.rollouts} of its own successful episodes"
            + (f" per round, {args.rounds} rounds" if args.rounds > 1 else ""))
    lines = [f"# RL fine-tuning on {args.task}: behaviour cloning ({args.demos} demos) before and after {what}", "",
             f"`{shlex.join(argv)}`", "", f"Machine: {machine_description()}.", "",
             "| arm | stage | success | rate | 95% CI (Wilson) |", "| --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(f"| {r['arm']} | {r['stage']} | {r['successes']}/{r['episodes']} | {r['rate']:.1%} | "
                     f"{r['ci95'][0]:.1%}–{r['ci95'][1]:.1%} |")
    if diffs:
        lines += ["", "Differences in points, on the same layouts (paired bootstrap; Newcombe's interval, which "
                  "ignores the pairing, beside it). *Established*: the interval excludes 0.", "",
                  "| difference | points | 95% CI | Newcombe 95% CI | established |", "| --- | --- | --- | --- | --- |"]
        for d in diffs:
            (low, high), (n_low, n_high) = d["ci95"], d["newcombe_ci95"]
            lines.append(f"| {d['arms']} | {100 * d['difference']:+.1f} | {100 * low:+.1f} to {100 * high:+.1f} | "
                         f"{100 * n_low:+.1f} to {100 * n_high:+.1f} | {'**yes**' if d['established'] else 'no'} |")
    if costs and args.algorithm == "ppo":
        lines += ["", "| arm | RL iterations | env steps | wall time | steps/s | training episodes' success per "
                  "iteration (%) | mean correction per iteration (demo std) |", "| --- | --- | --- | --- | --- | --- | --- |"]
        for c in costs:
            trace = " ".join("–" if s is None else f"{100 * s:.0f}" for s in c["train_success"])
            drift = " ".join("–" if d is None else f"{d:.3f}" for d in c["correction"])  # older runs lack it
            lines.append(f"| {c['arm']} | {c['iterations']} | {c['env_steps']} | {c['wall_s'] / 60:.1f} min | "
                         f"{c['steps_per_s']} | {trace} | {drift} |")
    elif costs:
        lines += ["", "| arm | round | rollout episodes | kept (successes) | rollout success | env steps | "
                  "collection wall time | steps/s |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
        for c in costs:
            lines.append(f"| {c['arm']} | {c['round']} | {c['attempts']} | {c['kept']} | {c['success_rate']:.1%} | "
                         f"{c['env_steps']} | {c['wall_s'] / 60:.1f} min | {c['steps_per_s']} |")
    missing = [f"{arm} {stage}" for arm in args.arms for stage in evaluated if (arm, stage) not in flags]
    table = {"command": shlex.join(argv), "machine": machine_description(), "rows": rows, "differences": diffs,
             "costs": costs, "not_measured": missing}
    grid.write_table_files(results, lines, table, missing=missing,
                           notes=f"Evaluation seeds {grid.EVAL_SEED}..{grid.EVAL_SEED + args.eval_episodes - 1} for "
                                 f"both stages (unseen; {method} practised on layouts from seed 2 000 000, which "
                                 "evaluate refuses). Training seed 0.",
                           commands=[step.recorded_command for job in jobs for step in job.steps])


def ppo_cost(arm: str, run: pathlib.Path) -> dict | None:
    """What an arm's RL run cost, per iteration, from its ``progress.json``."""
    progress = run / "rl" / "progress.json"
    if not progress.exists():
        return None
    history = json.loads(progress.read_text())
    wall = sum(h["collect_s"] + h.get("update_s", 0.0) for h in history)
    return {"arm": arm, "iterations": len(history), "env_steps": history[-1]["frames"] if history else 0,
            "wall_s": round(wall, 1), "collect_s": round(sum(h["collect_s"] for h in history), 1),
            "steps_per_s": round(history[-1]["frames"] / max(wall, 1e-9), 1) if history else 0,
            "train_success": [h["success_rate"] for h in history],
            "correction": [h.get("correction") for h in history]}


def rollout_cost(arm: str, run: pathlib.Path, *, round_index: int = 1) -> dict | None:
    """What one round of an arm's self-imitation rollouts cost, from their dataset's ``meta.json``."""
    meta_file = run / f"rollouts{round_suffix(round_index)}" / "meta.json"
    if not meta_file.exists():
        return None
    meta = json.loads(meta_file.read_text())
    steps, wall = sum(a["length"] for a in meta["attempts"]), meta.get("collect_seconds", 0.0)
    return {"arm": arm, "round": round_index, "attempts": meta["num_attempts"], "kept": meta["num_episodes"],
            "success_rate": meta["success_rate"], "env_steps": steps, "wall_s": round(wall, 1),
            "steps_per_s": round(steps / wall, 1) if wall else None}


if __name__ == "__main__":
    sys.exit(grid.run_script(main))
