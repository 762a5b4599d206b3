"""Issue 18: a short, recorded hyper-parameter search for the peer arms, on held-out BC loss.

TorchRL's ACT and diffusion policy each get a short search: ACT its defaults, then one factor at
a time (learning rate, KL weight, width/depth); the diffusion policy its noise schedule, training
budget (a multiple of ``--epochs``) and weight average (``--ema``), sampled with 10 DDIM steps as the
grids evaluate it. Each is fine-tuned on the same demonstrations and seed as the RPT arm of the
``--base`` run and scored by the held-out BC loss every arm reports (standardized squared error of
the chunk it executes, on the held-out demonstrations). The lowest loss is the peer's chosen setting;
with ``--val-episodes N`` its first row and the chosen setting are also run on ``N`` validation layouts
(seeds 2 000 000.., disjoint from training and from the evaluation seeds 1 000 000..), so the
choice is checked in closed loop too. RPT itself runs at the paper's settings, untuned.

    python experiments/peer_search.py --base runs/small --task pick --demos 100 --val-episodes 30
"""

from __future__ import annotations

import json
import pathlib
import shlex
import sys
from typing import NamedTuple

sys.path.insert(0, str(pathlib.Path(__file__).parent))

import grid  # noqa: E402

VALIDATION_SEED = 2_000_000
"""Layouts the search's closed-loop check runs on: neither training (< 1e6) nor evaluation (1e6..)."""

class Setting(NamedTuple):
    """One row of a peer's search: its ``--config`` fields, ``--lr`` (``None``: TrainConfig's 4e-4, the
    value RPT uses), its training budget (``budget`` times ``--epochs``) and ``--ema``."""

    name: str
    config: tuple[str, ...] = ()
    lr: float | None = None
    budget: int = 1
    ema: float | None = None


DDIM = ("sampler=ddim", "inference_steps=10")
"""Every diffusion row samples as the grids evaluate it: 10 DDIM steps (leading spacing, clean estimate
clipped at 4), 10x fewer score-network calls than TorchRL's 100-step chain."""
COSINE = (*DDIM, "schedule=squaredcos")

SEARCH: dict[str, list[Setting]] = {
    # The first row of each method is its baseline: the closed-loop check runs it beside the chosen one.
    "act": [
        Setting("defaults"),
        Setting("lr 1e-4", lr=1e-4),
        Setting("lr 1e-3", lr=1e-3),
        Setting("kl_weight 1", ("kl_weight=1",)),
        Setting("wider, deeper", ("hidden_dim=256", "num_encoder_layers=4", "num_decoder_layers=4")),
    ],
    # Searched again once the DDIM steps were fixed (commit a85c12f): the rows before it were scored with a
    # chain that started at t = 99, where the squared-cosine schedule leaves no signal
    # (points_before_ddim_fix/). Width 512 (the old search's choice) throughout; budget and EMA are
    # Diffusion Policy's two training choices that the earlier grids did not both have.
    "diffusion": [
        Setting("ddim linear 1x", DDIM),
        Setting("ddim linear 4x", DDIM, budget=4),
        Setting("ddim cosine 1x", COSINE),
        Setting("ddim cosine 4x", COSINE, budget=4),
        Setting("ddim cosine 4x ema", COSINE, budget=4, ema=0.9999),
        Setting("ddim cosine 16x", COSINE, budget=16),
        Setting("ddim cosine 16x ema", COSINE, budget=16, ema=0.9999),
    ],
}


def slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_")


def main() -> None:
    parser = grid.experiment_parser(__doc__, name="peer_search")
    parser.add_argument("--demos", type=int, default=100, help="fine-tuning demonstrations (the first N)")
    parser.add_argument("--methods", nargs="+", default=list(SEARCH), choices=list(SEARCH))
    parser.add_argument("--val-episodes", type=int, default=0,
                        help="closed-loop check of the default and the chosen setting on this many validation layouts")
    args = parser.parse_args()
    paths = grid.resolve_defaults(args)
    work, results = pathlib.Path(args.work) / args.task, pathlib.Path(args.results) / args.task
    data = [paths["encoded"] / args.task]
    points = results / "points"  # finished settings, committed: a later session does not train them again
    jobs, keys = [], []
    for method in args.methods:
        for setting in SEARCH[method]:
            run = work / method / slug(setting.name)
            grid.restore_point(run, points / method)
            jobs.append(grid.Job(f"{method}_{slug(setting.name)}", grid.finetune_steps(
                data=data, init="scratch", run=run, task=args.task, episodes=args.demos,
                epochs=args.epochs * setting.budget, eval_episodes=0, config=setting.config, method=method,
                lr=setting.lr, ema=setting.ema, **grid.policy_settings(args))))
            keys.append((method, setting, run))
    runs = {job.name: run for job, (*_, run) in zip(jobs, keys)}
    grid.run_jobs(jobs, parallel=args.parallel, log_dir=work / "logs", dry_run=args.dry_run,
                  report_only=args.report_only,
                  on_done=lambda job: grid.save_point(runs[job.name], points / runs[job.name].parent.name))
    if args.dry_run:
        return

    rows = []
    for (method, setting, run), job in zip(keys, jobs):
        summary_path = run / "finetune" / "summary.json"
        if not summary_path.exists():
            continue
        summary = json.loads(summary_path.read_text())
        val = summary.get("validation") or {}
        rows.append({"method": method, "name": setting.name, "config": list(setting.config),
                     "lr": setting.lr or 4e-4, "ema": setting.ema, "budget": setting.budget, "run": str(run),
                     "val_bc_loss": val.get("bc_loss"), "objective": val.get("objective"),
                     "steps": summary["step"], "seconds": summary["elapsed_s"],
                     "command": job.steps[0].recorded_command})
    chosen = {}
    for method in args.methods:
        scored = [r for r in rows if r["method"] == method and r["val_bc_loss"] is not None]
        if scored:
            chosen[method] = min(scored, key=lambda r: r["val_bc_loss"])["name"]

    checks = []
    if args.val_episodes:
        check_jobs = []
        for method, best in chosen.items():
            for name in dict.fromkeys([SEARCH[method][0].name, best]):
                run = work / method / slug(name)
                check_jobs.append(grid.Job(f"{method}_{slug(name)}_validation", [grid.Step(
                    ["rpt-torchrl", "evaluate", "--policy", str(run / "finetune"), "--task", args.task,
                     "--episodes", str(args.val_episodes), "--seed", str(VALIDATION_SEED), "--workers", "1",
                     "--threads", "1", "--out", str(run / "validation"), "--quiet",
                     *(["--temporal-ensemble", str(args.temporal_ensemble)] if args.temporal_ensemble else [])],
                    run / "validation" / "results.json", min_episodes=args.val_episodes)]))
                checks.append((method, name, run))
        grid.run_jobs(check_jobs, parallel=args.parallel, log_dir=work / "logs", report_only=args.report_only)
    success = {}
    for method, name, run in checks:
        path = run / "validation" / "results.json"
        if path.exists():
            success[method, name] = json.loads(path.read_text())
    write_table(results, rows, chosen, success, args)
    print((results / "table.md").read_text())


def write_table(results: pathlib.Path, rows: list[dict], chosen: dict[str, str], success: dict, args) -> None:
    from rpt_torchrl.atomic import write_json_atomic, write_text_atomic
    from rpt_torchrl.machine import machine_description

    argv = grid.script_argv()
    lines = [f"# Peer hyper-parameter search on {args.task} ({args.demos} demos, {args.epochs} epochs, seed 0)", "",
             f"`{shlex.join(argv)}`", "", f"Machine: {machine_description()}.", "",
             "Scored by the held-out BC loss every arm reports (lower is better); **bold**: the chosen setting.",
             "", "| method | setting | --config | lr | --ema | val BC loss | own objective | steps | seconds |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        mark = "**" if chosen.get(r["method"]) == r["name"] else ""
        loss = f"{mark}{r['val_bc_loss']:.4f}{mark}" if r["val_bc_loss"] is not None else "–"
        objective = f"{r['objective']:.4f}" if r["objective"] is not None else "–"
        lines.append(f"| {r['method']} | {mark}{r['name']}{mark} | {' '.join(r['config']) or '–'} | {r['lr']:g} | "
                     f"{r.get('ema') or '–'} | {loss} | {objective} | {r['steps']} | {r['seconds']:.0f} |")
    if success:
        lines += ["", f"Closed-loop check on {args.val_episodes} validation layouts (seeds {VALIDATION_SEED}..):", "",
                  "| method | setting | success | rate | 95% CI |", "| --- | --- | --- | --- | --- |"]
        for (method, name), res in success.items():
            low, high = res["ci95"]
            lines.append(f"| {method} | {name} | {res['successes']}/{res['episodes']} | {res['success_rate']:.1%} "
                         f"| {low:.1%}–{high:.1%} |")
    lines += ["", "<details><summary>every command</summary>", "", "```bash", *(r["command"] for r in rows),
              "```", "</details>", ""]
    results.mkdir(parents=True, exist_ok=True)
    write_text_atomic(results / "table.md", "\n".join(lines))
    write_json_atomic(results / "table.json", {
        "command": shlex.join(argv), "machine": machine_description(), "rows": rows, "chosen": chosen,
        "validation": {f"{m}/{n}": {k: r[k] for k in ("successes", "episodes", "success_rate", "ci95", "seeds")}
                       for (m, n), r in success.items()}})


if __name__ == "__main__":
    sys.exit(grid.run_script(main))
