"""Shared runner of the issue-7 experiments: resumable CLI steps, parallel jobs, tables and plots.

Every experiment point is a *job*: a short chain of ``rpt-torchrl`` commands (pre-train a
variant, fine-tune, evaluate), each skipped when its output already exists, so a stopped
experiment resumes. Jobs run concurrently (``--parallel``, one torch thread each: on a shared
2-core machine that is several times faster than two threads per process). Results go to
``results/<experiment>/`` as ``table.md``, ``table.json`` and a PNG with 95% Wilson intervals,
with the commands and the machine that produced them.

Experiments build on a ``small`` pipeline run (``rpt-torchrl pipeline --preset small``): its
datasets, encoder and pre-training run are the shared starting point of every point.
"""

from __future__ import annotations

import argparse
import concurrent.futures
import dataclasses
import json
import math
import multiprocessing
import multiprocessing.connection
import multiprocessing.forkserver
import os
import pathlib
import shlex
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from typing import Any

from rpt_torchrl.atomic import save_figure_atomic, write_json_atomic, write_text_atomic
from rpt_torchrl.evaluate import EVAL_SEED
from rpt_torchrl.identity import check_identity
from rpt_torchrl.pipeline import TASK_SEEDS


@dataclasses.dataclass
class Step:
    """One command and the file that exists once it has finished."""

    argv: list[str]
    done: pathlib.Path
    min_episodes: int | None = None
    """For a dataset's ``meta.json`` or an evaluation's ``results.json``: finished once it holds this
    many episodes (a larger ``--eval-episodes`` evaluates a point again: only its new layouts run,
    ``evaluate`` keeps the finished ones)."""
    settings: dict[str, Any] = dataclasses.field(default_factory=dict)
    """Fields the JSON ``done`` file must hold where it records them: an output of the same path made
    with other settings (or a point saved so and restored, :func:`restore_point`) is refused, not reused."""

    def finished(self) -> bool:
        """Whether the output exists and is complete.

        Raises:
            SettingsMismatchError: the output records other :attr:`settings` than this step's.
        """
        if not self.done.exists():
            return False
        if self.done.name != "summary.json" and self.min_episodes is None and not self.settings:
            return True
        written = json.loads(self.done.read_text())
        check_identity(written, self.settings, where=self.done, fields=[k for k in self.settings if k in written],
                       fix=f"move {self.done.parent} away (and its saved point under results/, if it came from "
                           "there) to make it again with this command, or run the command it was made with")
        if self.done.name == "summary.json":
            return bool(written.get("finished"))
        if self.min_episodes is not None:
            return written.get("num_episodes", written.get("episodes", 0)) >= self.min_episodes
        return True

    @property
    def command(self) -> str:
        return shlex.join(self.argv)

    @property
    def recorded_command(self) -> str:
        """The command as a table records it: the one that makes the output from nothing (no
        ``--resume``, which a step gains when an interrupted run of it is on disk)."""
        return shlex.join([a for a in self.argv if a != "--resume"])


@dataclasses.dataclass
class Job:
    """A named chain of steps run in order (a later step needs the earlier ones)."""

    name: str
    steps: list[Step]


def experiment_parser(doc: str | None, *, name: str, task: str = "pick") -> argparse.ArgumentParser:
    """An experiment script's parser: its docstring as help, the shared options, ``--task`` (one of ``TASKS``)."""
    from rpt_torchrl.envs import TASKS

    parser = argparse.ArgumentParser(description=doc, formatter_class=argparse.RawDescriptionHelpFormatter)
    common_arguments(parser, name=name)
    parser.add_argument("--task", default=task, choices=list(TASKS), help="the fine-tuning and evaluation task")
    return parser


def run_script(main: Callable[[], Any]) -> int:
    """An experiment script's exit code: 0, or 1 after a one-line message when ``main`` raises ``ValueError``.

    Examples:
        >>> def main():
        ...     raise ValueError("--base runs/x has no finished pipeline run")
        >>> run_script(main)
        1
    """
    try:
        main()
    except ValueError as err:
        print(f"{pathlib.Path(sys.argv[0]).name}: error: {err}", file=sys.stderr)
        return 1
    return 0


def common_arguments(parser: argparse.ArgumentParser, *, name: str) -> None:
    """The options every experiment script shares."""
    parser.add_argument("--base", default="runs/small",
                        help="a `rpt-torchrl pipeline --preset small` output: data/, encoded/, pretrain/")
    parser.add_argument("--work", default=f"runs/experiments/{name}", help="where this experiment's runs go")
    parser.add_argument("--results", default=f"results/{name}", help="where its table and plot go")
    parser.add_argument("--epochs", type=int, default=None,
                        help="fine-tuning epochs at the largest demo count (default: the base run's)")
    parser.add_argument("--eval-episodes", type=int, default=50)
    parser.add_argument("--temporal-ensemble", type=float, default=None, metavar="DECAY",
                        help="evaluate with temporal ensembling (default: as the base run; 0: open-loop chunks)")
    parser.add_argument("--mask-past", nargs="*", default=None, metavar="MODALITY",
                        help="modalities the actors see at the current step only (default: as the base run)")
    parser.add_argument("--parallel", type=int, default=2, help="jobs at once (one torch thread each)")
    parser.add_argument("--dry-run", action="store_true", help="print the commands, run nothing")
    parser.add_argument("--report-only", action="store_true",
                        help="write the table from the points finished so far, run nothing")


def diffusion_budget_argument(parser: argparse.ArgumentParser) -> None:
    """``--diffusion-budget K``: the diffusion arm trains ``K`` times the other arms' gradient steps;
    by default its budget search's choice (:data:`rpt_torchrl.peers.STEP_BUDGETS`, as the pipeline)."""
    from rpt_torchrl.peers import STEP_BUDGETS

    def budget(text: str) -> int:
        if not text.isdigit() or int(text) < 1:
            raise argparse.ArgumentTypeError(f"must be a whole number of times the other arms' steps, at least 1; "
                                             f"got {text!r}")
        return int(text)

    parser.add_argument("--diffusion-budget", type=budget, default=STEP_BUDGETS["diffusion"], metavar="K",
                        help="the diffusion arm trains K times the other arms' gradient steps; its points are then "
                             "named diffusion_Kx, a different arm (default: %(default)s, its budget search's choice: "
                             "results/peer_search/pick/rescored/)")


def arm_label(arm: str, diffusion_budget: int, diffusion_ema: float | None = None) -> str:
    """The arm's name in run directories and tables: ``diffusion_<K>x`` when it trains ``K`` times longer,
    ``_ema`` when it keeps a moving average of its weights (each a different arm, with its own points).

    Examples:
        >>> arm_label("diffusion", 16), arm_label("diffusion", 1), arm_label("act", 16)
        ('diffusion_16x', 'diffusion', 'act')
        >>> arm_label("diffusion", 4, 0.9999), arm_label("diffusion", 1, 0.9999), arm_label("rpt", 4, 0.9999)
        ('diffusion_4x_ema', 'diffusion_ema', 'rpt')
    """
    if arm != "diffusion":
        return arm
    return arm + (f"_{diffusion_budget}x" if diffusion_budget > 1 else "") + ("_ema" if diffusion_ema else "")


def finetune_steps(*, data: Sequence[str | os.PathLike], init: str | os.PathLike, run: pathlib.Path, task: str,
                   episodes: int, epochs: int, eval_episodes: int, trainable: str = "all",
                   config: Sequence[str] = (), workers: int = 1, temporal_ensemble: float | None = None,
                   mask_past: Sequence[str] = (), method: str = "rpt", seed: int = 0,
                   lr: float | None = None, ema: float | None = None) -> list[Step]:
    """Fine-tune (resuming a stopped run) then evaluate on ``eval_episodes`` unseen layouts (none if 0).

    ``method`` ``"act"`` / ``"diffusion"``: a peer (``init`` and ``trainable`` do not apply;
    ``config`` sets its ``ACTConfig`` / ``DiffusionConfig`` fields).
    """
    checkpoint = run / "finetune" / "checkpoint.pt"
    arm = ["--init", str(init), "--trainable", trainable] if method == "rpt" else ["--method", method]
    fine = ["rpt-torchrl", "finetune", "--data", *map(str, data), *arm, "--episodes", str(episodes),
            "--epochs", str(epochs), "--seed", str(seed), "--out", str(run / "finetune"), "--threads", "1", "--quiet"]
    if lr is not None:
        fine += ["--lr", str(lr)]
    if ema is not None:
        fine += ["--ema", str(ema)]
    if config:
        fine += ["--config", *config]
    if mask_past:
        fine += ["--mask-past", *mask_past]
    if checkpoint.exists():
        fine.append("--resume")
    evaluate = ["rpt-torchrl", "evaluate", "--policy", str(run / "finetune"), "--task", task, "--episodes",
                str(eval_episodes), "--seed", str(EVAL_SEED), "--workers", str(workers), "--threads", "1",
                "--out", str(run / "eval"), "--quiet"]
    if temporal_ensemble:
        evaluate += ["--temporal-ensemble", str(temporal_ensemble)]
    # a point linked to the pipeline's own evaluation is never re-evaluated into the pipeline run
    linked = (run / "eval").is_symlink()
    steps = [Step(fine, run / "finetune" / "summary.json", settings={"epochs": epochs})]
    if eval_episodes:
        made_by = {"task": task, "train_demos": episodes, "method": method,
                   **({"temporal_ensemble": float(temporal_ensemble)} if temporal_ensemble else {})}
        steps.append(Step(evaluate, run / "eval" / "results.json", min_episodes=None if linked else eval_episodes,
                          settings=made_by))
    return steps


def pretrain_step(*, data: Sequence[str | os.PathLike], run: pathlib.Path, epochs: int,
                  config: Sequence[str] = ()) -> Step:
    argv = ["rpt-torchrl", "pretrain", "--data", *map(str, data), "--out", str(run), "--epochs", str(epochs),
            "--threads", "1", "--quiet"]
    if config:
        argv += ["--config", *config]
    if (run / "checkpoint.pt").exists():
        argv.append("--resume")
    return Step(argv, run / "summary.json")


def scaled_epochs(epochs: int, demos: int, reference: int) -> int:
    """Epochs that give ``demos`` demonstrations the gradient steps ``reference`` gets in ``epochs``.

    With few demonstrations a fixed epoch count is a handful of gradient steps: equal steps keeps
    the comparison about data, not optimisation length.
    """
    return max(epochs, math.ceil(epochs * reference / demos))


# What every `rpt-torchrl` process imports first (~6-10 s of CPU on 2 cores, a third of it torch._dynamo,
# which tensordict loads): a forkserver imports it once and each step forks from it instead. So every
# step of a grid runs the package as it was when the grid started: a change merged while it runs reaches
# only a restarted grid, and one grid's points share one version of the code.
CLI_PRELOAD = ("torch", "tensordict", "torchrl", "rpt_torchrl.cli", "rpt_torchrl.train")
STEP_ENV = {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}  # one thread per step: jobs run side by side
_cli_server: multiprocessing.context.ForkServerContext | None = None
_cli_server_lock = threading.Lock()
# Process.start() polls every other child, and a forkserver child's exit code can be read only once
# (CPython gh-130895): a start racing another thread's join() can turn a finished step's code into 255
_step_lock = threading.Lock()


def _cli_forkserver() -> multiprocessing.context.ForkServerContext:
    """The forkserver of ``rpt-torchrl`` steps, started on first use with :data:`STEP_ENV` in its
    environment: torch fixes its thread count when it is imported, so the server's is every step's."""
    global _cli_server
    with _cli_server_lock:
        if _cli_server is None:
            context = multiprocessing.get_context("forkserver")
            # not the default ["__main__"], the experiment script (a step still imports it, guarded by
            # `if __name__ == "__main__"`, as multiprocessing does for every child)
            context.set_forkserver_preload(list(CLI_PRELOAD))
            saved = {name: os.environ.get(name) for name in STEP_ENV}
            os.environ.update(STEP_ENV)
            try:
                multiprocessing.forkserver.ensure_running()
            finally:
                for name, value in saved.items():
                    if value is None:
                        del os.environ[name]
                    else:
                        os.environ[name] = value
            _cli_server = context
        return _cli_server


def _cli_step(argv: Sequence[str], log_path: str, env: dict[str, str]) -> None:
    """A forked step: ``rpt-torchrl argv[1:]`` as its console script would run it, output to ``log_path``."""
    import atexit

    multiprocessing.set_start_method(None, force=True)  # as unset as in a fresh process, not "forkserver"
    os.environ.clear()
    os.environ.update(env)
    with open(log_path, "ab") as log:
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
    sys.argv = list(argv)
    from rpt_torchrl.cli import main

    try:
        code = main(list(argv[1:]))
    finally:
        # a forked process leaves through os._exit: the exit handlers an interpreter runs at its end run here
        atexit._run_exitfuncs()
    sys.exit(code)


def call_step(argv: Sequence[str], log_path: pathlib.Path, env: dict[str, str]) -> int:
    """Runs one step's command with its output appended to ``log_path``; returns its exit code.

    ``rpt-torchrl`` commands fork from a server that has imported the CLI's heavy modules once
    (:data:`CLI_PRELOAD`); anything else runs as a subprocess.
    """
    if argv[0] != "rpt-torchrl":
        with open(log_path, "a") as log:
            return subprocess.call(list(argv), stdout=log, stderr=subprocess.STDOUT, env=env)
    process = _cli_forkserver().Process(target=_cli_step, args=(list(argv), str(log_path), env))
    with _step_lock:
        process.start()
    multiprocessing.connection.wait([process.sentinel])
    with _step_lock:
        process.join()
    return process.exitcode


def run_jobs(jobs: Sequence[Job], *, parallel: int, log_dir: pathlib.Path, dry_run: bool = False,
             report_only: bool = False, on_done: Callable[[Job], None] | None = None) -> None:
    """Runs the jobs, ``parallel`` at a time, each step's output to ``log_dir/<job>.log``.

    ``on_done(job)`` is called as soon as a job's last step has finished (e.g. :func:`save_point`).

    Raises:
        RuntimeError: naming every job whose command failed (the others still run to the end).
    """
    if report_only:
        return
    log_dir.mkdir(parents=True, exist_ok=True)
    env = {**os.environ, **STEP_ENV}
    printing = threading.Lock()

    def say(job: Job, text: str) -> None:
        # one write under a lock: print() from parallel jobs' threads can interleave two lines into one
        with printing:
            sys.stdout.write(f"[{time.strftime('%H:%M:%S')}] {job.name}: {text}\n")
            sys.stdout.flush()

    def run(job: Job) -> str | None:
        for step in job.steps:
            if step.finished():
                continue
            say(job, step.command)
            if dry_run:
                continue
            with open(log_dir / f"{job.name}.log", "a") as log:
                log.write(f"\n$ {step.command}\n")
            code = call_step(step.argv, log_dir / f"{job.name}.log", env)
            if code != 0:
                return f"{job.name}: `{step.command}` exited {code} (see {log_dir / job.name}.log)"
        say(job, "done")
        if on_done is not None and not dry_run:
            on_done(job)
        return None

    with concurrent.futures.ThreadPoolExecutor(max_workers=max(1, parallel)) as pool:
        failures = [f for f in pool.map(run, jobs) if f]
    if failures:
        raise RuntimeError("some experiment jobs failed:\n" + "\n".join(failures))


def run_stages(stages: Sequence[Sequence[Job]], args: argparse.Namespace, *, log_dir: pathlib.Path) -> None:
    """Runs ``stages`` in order, each stage's jobs side by side (the script's ``--parallel``): a stage's
    jobs need only the stages before it, so a core that one of them leaves idle goes to the next."""
    for stage in stages:
        run_jobs(stage, parallel=args.parallel, log_dir=log_dir, dry_run=args.dry_run, report_only=args.report_only)


def run_point_jobs(jobs: Sequence[Job], runs: dict[str, pathlib.Path], points: pathlib.Path | dict[str, pathlib.Path],
                   args: argparse.Namespace, *, log_dir: pathlib.Path, files: dict[str, str] | None = None) -> None:
    """:func:`run_jobs` with the script's ``--parallel``, ``--dry-run`` and ``--report-only``, saving each
    finished job's run (``runs[job.name]``) into ``points`` at once (:func:`save_point`); ``points`` is one
    store, or each job's store by name (one queue over several tasks' points)."""
    def store(job: Job) -> pathlib.Path:
        return points[job.name] if isinstance(points, dict) else points

    run_jobs(jobs, parallel=args.parallel, log_dir=log_dir, dry_run=args.dry_run, report_only=args.report_only,
             on_done=lambda job: save_point(runs[job.name], store(job), files=files or POINT_FILES))


def script_argv() -> list[str]:
    """The command that ran this experiment script, as its tables record it (``--report-only`` left out:
    the recorded command is the one that runs the points)."""
    return ["python", *[a for a in sys.argv if a != "--report-only"]]


POINT_FILES = {"summary.json": "finetune/summary.json", "results.json": "eval/results.json"}
"""What a finished point keeps in the repository (``results/<experiment>/…/points/<run>/``): the
fine-tuning summary and the evaluation's results, per-episode records included."""


def save_point(run: pathlib.Path, store: pathlib.Path, *, files: dict[str, str] = POINT_FILES) -> None:
    """Copies ``run``'s finished summary and results into ``store/<run name>/`` (atomically), so that
    the point survives the loss of the work directory (machines are not kept between sessions).
    ``files`` maps each kept file's name in the store to its path in ``run`` (default :data:`POINT_FILES`)."""
    for name, relative in files.items():
        source = run / relative
        if source.exists():
            write_text_atomic(store / run.name / name, source.read_text())


def restore_point(run: pathlib.Path, store: pathlib.Path, *, files: dict[str, str] = POINT_FILES) -> bool:
    """Puts a point saved by :func:`save_point` (with the same ``files``) back into ``run`` where ``run``
    lacks it; its steps are then finished and nothing is trained again. Returns whether anything was restored."""
    saved = store / run.name
    restored = False
    for name, relative in files.items():
        source, target = saved / name, run / relative
        if source.exists() and not target.exists():
            target.parent.mkdir(parents=True, exist_ok=True)
            write_text_atomic(target, source.read_text())
            restored = True
    return restored


def point(run: pathlib.Path, *, eval_dir: str = "eval", finetune_dir: str = "finetune",
          **fields: Any) -> dict[str, Any] | None:
    """One table row: ``fields`` plus the evaluation and fine-tuning figures of ``run``
    (``run/eval_dir``, ``run/finetune_dir``; a pipeline run's are ``eval_scratch``, ``finetune_scratch``).

    ``None`` while the point is not evaluated yet (the table lists it as not measured).
    """
    if not (run / eval_dir / "results.json").exists():
        return None
    result = json.loads((run / eval_dir / "results.json").read_text())
    summary = json.loads((run / finetune_dir / "summary.json").read_text())
    return {**fields, "successes": result["successes"], "episodes": result["episodes"],
            "success_rate": result["success_rate"], "ci95": result["ci95"], "eval_seeds": result["seeds"],
            "val_bc_loss": (summary.get("validation") or {}).get("bc_loss"),
            "train_episodes": result["train_demos"], "finetune_steps": summary["step"],
            "finetune_s": summary["elapsed_s"], "eval_s": result["elapsed_s"]}


def write_results(results: pathlib.Path, *, title: str, points: Sequence[tuple[Job, dict[str, Any] | None]],
                  columns: Sequence[str], argv: Sequence[str], prep: Sequence[Job] = (),
                  notes: str = "") -> list[dict[str, Any]]:
    """``table.md`` (the rows, the command, the machine, every step's command) and ``table.json``.

    ``points`` pairs each point's job with its row; a ``None`` row (not evaluated yet) is
    listed as not measured. Returns the measured rows.
    """
    argv = [a for a in argv if a != "--report-only"]  # the command that runs the points
    jobs = [*prep, *(job for job, _ in points)]
    missing = [job.name for job, row in points if row is None]
    rows = [row for _, row in points if row is not None]
    from rpt_torchrl.machine import machine_description

    results.mkdir(parents=True, exist_ok=True)
    header = [*columns, "success", "rate", "95% CI", "val BC loss", "fine-tune steps"]
    lines = [f"# {title}", "", f"`python {shlex.join(argv)}`", "", f"Machine: {machine_description()}.", "",
             "| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    for row in rows:
        low, high = row["ci95"]
        loss = f"{row['val_bc_loss']:.4f}" if row["val_bc_loss"] is not None else "–"
        lines.append("| " + " | ".join(str(row[c]) for c in columns) +
                     f" | {row['successes']}/{row['episodes']} | {row['success_rate']:.1%} | {low:.1%}–{high:.1%}"
                     f" | {loss} | {row['finetune_steps']} |")
    notes = "\n\n".join(n for n in (notes, f"Evaluation seeds {EVAL_SEED}.. (unseen layouts; `rpt-torchrl evaluate` "
                                           "refuses any overlap with the demonstrations' seeds).") if n)
    write_table_files(results, lines, {"title": title, "command": shlex.join(argv), "machine": machine_description(),
                                       "rows": rows, "not_measured": missing},
                      notes=notes, missing=missing, commands=[step.recorded_command for job in jobs for step in job.steps])
    return rows


def write_table_files(results: pathlib.Path, lines: list[str], table: dict[str, Any], *, notes: str = "",
                      missing: Sequence[str] = (), commands: Sequence[str] = ()) -> None:
    """``table.md`` (``lines``, the notes, what is not measured yet, every command) and ``table.json``, atomically."""
    lines = list(lines)
    if notes:
        lines += ["", notes]
    if missing:
        lines += ["", f"Not measured yet (rerun the command to run them): {', '.join(missing)}."]
    if commands:
        lines += ["", "<details><summary>every command</summary>", "", "```bash", *commands, "```", "</details>"]
    lines.append("")
    results.mkdir(parents=True, exist_ok=True)
    write_text_atomic(results / "table.md", "\n".join(lines))
    write_json_atomic(results / "table.json", table)


def plot_rates(path: pathlib.Path, series: dict[str, tuple[list[Any], list[dict[str, Any]]]], *, xlabel: str,
               title: str, categorical: bool = False) -> None:
    """Success rate vs ``x`` per series, with 95% Wilson intervals as error bars."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    series = {k: v for k, v in series.items() if v[1]}
    if not series:
        return
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    names = list(series)
    for k, (label, (xs, rows)) in enumerate(series.items()):
        rates = [r["success_rate"] for r in rows]
        # clamped: an interval's end can miss the rate by a rounding error (1e-17 above 0%)
        low = [max(0.0, r["success_rate"] - r["ci95"][0]) for r in rows]
        high = [max(0.0, r["ci95"][1] - r["success_rate"]) for r in rows]
        positions = [i + 0.12 * (k - (len(names) - 1) / 2) for i in range(len(xs))] if categorical else xs
        ax.errorbar(positions, rates, yerr=[low, high], marker="o", capsize=3, label=label,
                    linestyle="none" if categorical else "-")
        if categorical:
            ax.set_xticks(range(len(xs)), [str(x) for x in xs])
    save_rate_figure(fig, ax, path, xlabel=xlabel, title=title, legend=len(names) > 1)


def save_rate_figure(fig, ax, path: pathlib.Path, *, xlabel: str, title: str, legend: bool) -> None:
    """Labels a success-rate plot (y from 0 to 1), writes it atomically and closes it."""
    import matplotlib.pyplot as plt

    ax.set_xlabel(xlabel)
    ax.set_ylabel("success rate (95% CI)")
    ax.set_ylim(0, 1)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    if legend:
        ax.legend(fontsize=8)
    fig.tight_layout()
    try:
        save_figure_atomic(fig, path, dpi=120)
    finally:
        plt.close(fig)


def resolve_defaults(args: argparse.Namespace) -> dict[str, pathlib.Path]:
    """The base run's paths; ``--epochs``, ``--temporal-ensemble``, ``--mask-past`` default to the base run's."""
    paths = base_paths(args.base)
    settings = base_report(paths).get("preset_settings", {})
    if args.epochs is None:
        args.epochs = settings.get("finetune_epochs", 12)
    if args.temporal_ensemble is None:
        args.temporal_ensemble = settings.get("temporal_ensemble")
    if args.mask_past is None:
        args.mask_past = list(settings.get("mask_past", ()))
    return paths


def base_report(paths: dict[str, pathlib.Path]) -> dict[str, Any]:
    """The base pipeline run's ``report.json`` (task, ``preset_settings``); ``{}`` when it has none."""
    report = paths["base"] / "report.json"
    return json.loads(report.read_text()) if report.exists() else {}


def policy_settings(args: argparse.Namespace) -> dict[str, Any]:
    """How every point's actor is fine-tuned and executed, beyond its own variable."""
    return {"temporal_ensemble": args.temporal_ensemble, "mask_past": tuple(args.mask_past)}


def base_paths(base: str | os.PathLike) -> dict[str, pathlib.Path]:
    """The pipeline run's pieces.

    Raises:
        ValueError: ``base`` is no finished pipeline run; the message says how to make one.
    """
    base = pathlib.Path(base)
    paths = {"base": base, "encoder": base / "vision" / "encoder.pt", "pretrain": base / "pretrain",
             "encoded": base / "encoded", "data": base / "data"}
    if not (paths["pretrain"] / "summary.json").exists() or not (paths["encoded"] / "pick" / "meta.json").exists():
        raise ValueError(f"--base {base} has no finished pipeline run: run `rpt-torchrl pipeline --preset small "
                         f"--out {base}` first (or pass --base to one).")
    return paths


def task_data_job(paths: dict[str, pathlib.Path], task: str, *, episodes: int, keep_failures: bool = False,
                  name: str | None = None, noise_scale: float = 1.0) -> Job:
    """Collect ``task`` like the pipeline did (same seeds, image size) and encode it with its encoder."""
    name = name or task
    data, encoded = paths["data"] / name, paths["encoded"] / name
    image_size = json.loads((paths["data"] / "pick" / "meta.json").read_text())["image_size"]
    collect = ["rpt-torchrl", "collect", "--task", task, "--episodes", str(episodes), "--out", str(data),
               "--image-size", str(image_size), "--seed", str(TASK_SEEDS[task]), "--workers", "2", "--quiet"]
    if keep_failures:
        collect.append("--keep-failures")
    if noise_scale != 1.0:
        collect += ["--noise-scale", str(noise_scale)]
    encode = ["rpt-torchrl", "encode", "--data", str(data), "--encoder", str(paths["encoder"]), "--out",
              str(encoded), "--quiet"]
    return Job(f"data_{name}", [Step(collect, data / "meta.json", min_episodes=episodes),
                                Step(encode, encoded / "meta.json", min_episodes=episodes)])


def trunk_overrides(pretrain: pathlib.Path) -> list[str]:
    """``--config`` pairs that give a scratch run the pre-trained run's architecture."""
    config = _model_config(pretrain)["model_config"]
    names = ("hidden_dim", "num_blocks", "num_heads", "mlp_ratio", "context_length", "chunk_size", "dropout")
    return [f"{n}={config[n]}" for n in names]


def reuse_pipeline_run(run: pathlib.Path, paths: dict[str, pathlib.Path], *, init: str, task: str, demos: int,
                       epochs: int, eval_episodes: int, trainable: str = "all",
                       temporal_ensemble: float | None = None, mask_past: Sequence[str] = (), seed: int = 0,
                       peer_config: Sequence[str] = (), ema: float | None = None) -> bool:
    """Links the pipeline's own fine-tuning + evaluation as this point when they are the same run.

    Same arm (``init``: ``rpt``, ``scratch`` or a peer the pipeline ran, at its defaults: no
    ``peer_config``), no moving average (``ema``; the pipeline keeps none), training seed, task,
    demonstrations, epochs, full fine-tuning and evaluation (episodes, execution): the pipeline
    already measured this point, so it is not trained twice.
    """
    r = base_report(paths)
    if run.exists() or not r or trainable != "all" or r.get("train_seed", 0) != seed:
        return False
    if tuple(peer_config) or ema is not None:
        return False
    if not (paths["base"] / f"eval_{init}" / "results.json").exists():
        return False
    settings = r["preset_settings"]
    # a peer's arm trained its step budget's multiple of the preset's epochs (reports before budgets: 1x)
    trained_epochs = settings["finetune_epochs"] * (r.get("step_budgets") or {}).get(init, 1)
    if (r["task"], settings["demos"], trained_epochs, settings["eval_episodes"],
            settings.get("temporal_ensemble") or None, tuple(settings.get("mask_past", ()))) != \
            (task, demos, epochs, eval_episodes, temporal_ensemble or None, tuple(mask_past)):
        return False
    _link_point(run, finetune=paths["base"] / f"finetune_{init}", evaluation=paths["base"] / f"eval_{init}")
    return True


def reuse_point(run: pathlib.Path, source: pathlib.Path, *, data: Sequence[str | os.PathLike],
                init: str | os.PathLike, task: str, demos: int, epochs: int, eval_episodes: int,
                trainable: str = "all", temporal_ensemble: float | None = None,
                mask_past: Sequence[str] = ()) -> bool:
    """Links another experiment's finished point (``source``) as ``run`` when it is the same run.

    Same fine-tuning data, init, task, demonstrations, epochs, trainable part and masked past
    modalities, and an evaluation on at least ``eval_episodes`` of the same layouts with the same
    execution: e.g. cross_task's scratch and base rows are sample_complexity's points at the same
    demo count, so they are trained once.
    """
    from rpt_torchrl.train.checkpoint import load_checkpoint

    result_file, summary_file = source / "eval" / "results.json", source / "finetune" / "summary.json"
    if run.exists() or not result_file.exists() or not summary_file.exists():
        return False
    result, summary = json.loads(result_file.read_text()), json.loads(summary_file.read_text())
    payload = load_checkpoint(source / "finetune" / "checkpoint.pt", kind="finetune")
    inits = (str(init), result["init"])  # "scratch", or a pre-training run's path
    same_init = inits[0] == inits[1] if "scratch" in inits else \
        pathlib.Path(inits[0]).resolve() == pathlib.Path(inits[1]).resolve()
    same_data = [pathlib.Path(p).resolve() for p in payload["data"]["paths"]] == [
        pathlib.Path(p).resolve() for p in data]
    if not (same_init and same_data and summary.get("finished") and summary["epochs"] == epochs
            and (result["task"], result["train_demos"], result["trainable"], result["seed"])
            == (task, demos, trainable, EVAL_SEED)
            and result["episodes"] >= eval_episodes
            and (result.get("temporal_ensemble") or None) == (temporal_ensemble or None)
            and tuple(payload.get("mask_past", ())) == tuple(mask_past)):
        return False
    _link_point(run, finetune=source / "finetune", evaluation=source / "eval")
    return True


def _link_point(run: pathlib.Path, *, finetune: pathlib.Path, evaluation: pathlib.Path) -> None:
    run.mkdir(parents=True)
    (run / "finetune").symlink_to(finetune.resolve(), target_is_directory=True)
    (run / "eval").symlink_to(evaluation.resolve(), target_is_directory=True)


def _model_config(pretrain: pathlib.Path) -> dict[str, Any]:
    from rpt_torchrl.train.checkpoint import load_checkpoint

    return load_checkpoint(pretrain / "checkpoint.pt", kind="pretrain")


def masking_settings(pretrain: pathlib.Path) -> dict[str, str]:
    """The base run's masking as ``--config`` values (``mask_ratio_range`` as ``low,high``)."""
    config = _model_config(pretrain)["model_config"]
    return {"masking": config["masking"], "mask_ratio_range": ",".join(str(v) for v in config["mask_ratio_range"])}


def pretrain_overrides(pretrain: pathlib.Path) -> list[str]:
    """``--config`` pairs that pre-train a new run as the base run was: its trunk and its masking."""
    return [*trunk_overrides(pretrain), *(f"{k}={v}" for k, v in masking_settings(pretrain).items())]


def pretrain_data(pretrain: pathlib.Path) -> list[str]:
    """The encoded datasets the base run pre-trained on."""
    return list(_model_config(pretrain)["data"]["paths"])
