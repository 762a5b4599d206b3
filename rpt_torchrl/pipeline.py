"""``rpt-torchrl pipeline``: the whole method, stage by stage, resumable, with a report.

collect (pre-training tasks + the target task's demonstrations) → in-domain MAE encoder (or an
MVP checkpoint) → encode → masked pre-training → fine-tune RPT and the scratch baseline on the
same demonstrations → evaluate both on unseen layouts → ``report.md`` / ``report.json`` + plots.
Every stage is skipped when its output exists with the same settings, so an interrupted run
continues where it stopped; other settings in the same ``--out`` are refused.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import pathlib
import time
from collections.abc import Callable
from typing import Any

from rpt_torchrl.data.format import write_json_atomic

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Preset:
    """The sizes of one pipeline run.

    Attributes:
        name: ``tiny`` (a wiring check in minutes, too small to learn), ``small`` (this CPU in
            under 45 minutes on 2 cores, learns), ``full`` (the GPU / long-run configuration).
        episodes: episodes collected per pre-training task (the target task's dataset also
            provides the demonstrations).
        demos: fine-tuning demonstrations of the target task (the first ``demos`` episodes).
        image_size: camera resolution (and encoder input).
        mae: :class:`~rpt_torchrl.vision.MAEConfig` fields.
        model: :class:`~rpt_torchrl.models.RPTConfig` fields.
        pretrain_epochs, finetune_epochs, batch_size: training lengths.
        eval_episodes: evaluation episodes per policy.
        workers: collection and evaluation processes.
        temporal_ensemble: evaluate with ACT's temporal ensembling (query every step, this
            decay ``m``) instead of executing each 16-action chunk open loop; ``None``: open loop.
        mask_past: modalities both fine-tuned actors (RPT and scratch) see only at the current
            step (:class:`~rpt_torchrl.models.ActionChunkActor`); ``()``: the whole history.
    """

    name: str
    episodes: int
    demos: int
    image_size: int
    mae: dict
    model: dict
    pretrain_epochs: int
    finetune_epochs: int
    batch_size: int
    eval_episodes: int
    workers: int = 2
    temporal_ensemble: float | None = None
    mask_past: tuple[str, ...] = ()


PRESETS = {
    "tiny": Preset("tiny", episodes=6, demos=5, image_size=32,
                   mae=dict(image_size=32, patch_size=8, depth=2, steps=60, batch_size=32, decoder_depth=1,
                            pool="keypoints"),
                   model=dict(hidden_dim=64, num_heads=4, num_blocks=2, context_length=4, chunk_size=8),
                   pretrain_epochs=3, finetune_epochs=6, batch_size=32, eval_episodes=6),
    "small": Preset("small", episodes=120, demos=100, image_size=64,
                    mae=dict(image_size=64, patch_size=8, depth=6, steps=600, batch_size=64, pool="keypoints"),
                    model=dict(context_length=8), pretrain_epochs=8, finetune_epochs=16, batch_size=64,
                    eval_episodes=50, temporal_ensemble=0.01),
    "full": Preset("full", episodes=2000, demos=500, image_size=128,
                   mae=dict(arch="vit_small", image_size=128, patch_size=16, depth=None, steps=50_000, batch_size=256),
                   model=dict(context_length=16), pretrain_epochs=300, finetune_epochs=300, batch_size=1024,
                   eval_episodes=200, workers=8),
}
PRETRAIN_TASKS = ("pick", "bin_pick")
TASK_SEEDS = {"pick": 0, "bin_pick": 100_000, "stack": 200_000, "destack": 300_000}
"""Collection seeds per task: layouts never repeat across tasks, nor in evaluation (1 000 000+)."""


def _stage_guard(path: pathlib.Path, settings: dict[str, Any]) -> bool:
    """True if ``path`` records these settings (skip the stage); raises if it records others."""
    if not path.exists():
        return False
    recorded = json.loads(path.read_text())
    if recorded != settings:
        differ = sorted(k for k in set(recorded) | set(settings) if recorded.get(k) != settings.get(k))
        raise ValueError(f"{path.parent} was made with other settings ({differ} differ): use another --out.")
    return True


def run_pipeline(out: str | pathlib.Path, *, preset: str = "tiny", task: str = "pick", encoder: str | None = None,
                 seed: int = 0, progress: bool = True, echo: Callable[[str], None] = log.info) -> dict[str, Any]:
    """Runs (or resumes) the pipeline into ``out``; returns the report (also ``out/report.json``).

    Keyword Args:
        preset: ``tiny``, ``small`` or ``full`` (:data:`PRESETS`).
        task: the fine-tuning and evaluation task.
        encoder: ``mvp:PATH`` to use an MVP checkpoint instead of training an MAE encoder.
        seed: training seed (collection and evaluation seeds are fixed per task).
        echo: called with one line per stage.
    """
    from rpt_torchrl.data import CollectConfig, collect
    from rpt_torchrl.evaluate import EVAL_SEED, evaluate
    from rpt_torchrl.models import RPTConfig
    from rpt_torchrl.train import TrainConfig, pretrain
    from rpt_torchrl.train.finetune import finetune
    from rpt_torchrl.vision import MAEConfig, encode_dataset, pretrain_mae

    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r} is unknown; choose one of {sorted(PRESETS)}.")
    p = PRESETS[preset]
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, dict[str, Any]] = {}
    timings_file = out / "timings.json"
    earlier = json.loads(timings_file.read_text()) if timings_file.exists() else {}

    def stage(name: str, fn: Callable[[], Any], skip: bool = False, done: pathlib.Path | None = None) -> Any:
        """Runs ``fn`` unless ``skip``; ``done``: a file whose presence means ``fn`` will only
        check its finished output (it is still called, to refuse other settings)."""
        found_done = skip or (done is not None and done.exists() and name in earlier)
        start = time.perf_counter()
        result = None if skip else fn()
        seconds = round(time.perf_counter() - start, 1)
        # A stage found done keeps the time it took when it ran.
        timings[name] = {**earlier.get(name, {"seconds": seconds}), "skipped": True} if found_done else \
            {"seconds": seconds, "skipped": False}
        write_json_atomic(timings_file, {**earlier, **timings})
        echo(f"{name}: {'already done' if skip else 'done'} ({seconds:.0f} s)")
        return result

    tasks = list(dict.fromkeys([*PRETRAIN_TASKS, task]))
    episodes = {t: max(p.episodes, p.demos + max(2, p.demos // 10)) if t == task else p.episodes for t in tasks}
    for t in tasks:
        config = CollectConfig(t, episodes[t], workers=p.workers, image_size=p.image_size, seed=TASK_SEEDS[t])
        dest = out / "data" / t
        done = (dest / "meta.json").exists() and json.loads((dest / "meta.json").read_text())["num_episodes"] >= episodes[t]
        stage(f"collect {t}", lambda c=config, d=dest: collect(c, d, command=f"rpt-torchrl pipeline --out {out}",
                                                               progress=progress), skip=done)

    if encoder is None:
        mae = MAEConfig(**{**p.mae, "seed": seed})
        settings = {"mae": _mae_settings(mae), "data": [str(out / "data" / t) for t in PRETRAIN_TASKS]}
        spec = str(out / "vision" / "encoder.pt")
        guard = out / "vision" / "stage.json"
        if not _stage_guard(guard, settings):
            stage("vision (MAE)", lambda: pretrain_mae([out / "data" / t for t in PRETRAIN_TASKS], spec, mae,
                                                      progress=progress))
            write_json_atomic(guard, settings)
        else:
            stage("vision (MAE)", lambda: None, skip=True)
    else:
        spec = encoder
    for t in tasks:
        stage(f"encode {t}", lambda t=t: encode_dataset(out / "data" / t, out / "encoded" / t, spec, progress=progress),
              done=out / "encoded" / t / "meta.json")

    model = RPTConfig(**p.model)
    train = TrainConfig(epochs=p.pretrain_epochs, batch_size=p.batch_size, warmup_epochs=p.pretrain_epochs / 6,
                        seed=seed)
    stage("pretrain", lambda: pretrain([out / "encoded" / t for t in PRETRAIN_TASKS], out / "pretrain",
                                       model_config=model, train_config=train, resume=True, progress=progress),
          done=_finished(out / "pretrain"))
    ft_train = dataclasses.replace(train, epochs=p.finetune_epochs, warmup_epochs=p.finetune_epochs / 6)
    finetuned = {}
    for name, init in (("rpt", out / "pretrain"), ("scratch", "scratch")):
        finetuned[name] = stage(f"finetune {name}", lambda init=init, name=name: finetune(
            out / "encoded" / task, out / f"finetune_{name}", init=init, episodes=p.demos, mask_past=p.mask_past,
            model_config=model if init == "scratch" else None, train_config=ft_train, resume=True,
            progress=progress), done=_finished(out / f"finetune_{name}"))

    results = {}
    for name in ("rpt", "scratch"):
        dest = out / f"eval_{name}"
        settings = {"episodes": p.eval_episodes, "seed": EVAL_SEED, "task": task,
                    "temporal_ensemble": p.temporal_ensemble}
        cached = dest / "results.json"
        if cached.exists() and all(json.loads(cached.read_text()).get(k) == v for k, v in settings.items()) \
                and (out / f"finetune_{name}" / "checkpoint.pt").stat().st_mtime < cached.stat().st_mtime:
            results[name] = stage(f"evaluate {name}", lambda: None, skip=True) or json.loads(cached.read_text())
        else:
            results[name] = stage(f"evaluate {name}", lambda name=name, dest=dest: evaluate(
                out / f"finetune_{name}", task=task, episodes=p.eval_episodes, seed=EVAL_SEED, out=dest,
                workers=p.workers, video=2, temporal_ensemble=p.temporal_ensemble, progress=progress))

    from rpt_torchrl.train.importance import run_importance

    # whether each actor reads its cameras or extrapolates its history (held-out BC loss, inputs swapped)
    importance = {n: run_importance(out / f"finetune_{n}")["loss"] for n in finetuned}
    report = {
        "preset": preset, "task": task, "demos": p.demos, "pretrain_tasks": list(PRETRAIN_TASKS),
        "pretrain_episodes": {t: episodes[t] for t in PRETRAIN_TASKS}, "encoder": spec,
        "success_rate": {n: {"rate": r["success_rate"], "ci95": r["ci95"], "successes": r["successes"],
                             "episodes": r["episodes"]} for n, r in results.items()},
        "eval_seeds": results["rpt"]["seeds"], "train_seed": seed,
        "pretrain": _summary(out / "pretrain"), "finetune": {n: _summary(out / f"finetune_{n}") for n in finetuned},
        "input_importance": importance, "timings": timings, "total_seconds": round(sum(t["seconds"] for t in timings.values()), 1),
        "preset_settings": dataclasses.asdict(p), "machine": machine_description(),
        "command": f"rpt-torchrl pipeline --preset {preset} --task {task} --out {out}"
                   + (f" --encoder {encoder}" if encoder else "") + (f" --seed {seed}" if seed else ""),
    }
    _plot_success(report, out / "success.png")
    write_json_atomic(out / "report.json", report)
    (out / "report.md").write_text(_markdown(report))
    return report


def machine_description() -> str:
    """One line naming the machine a result was measured on (CPU count, accelerator, versions)."""
    import os
    import platform

    import torch

    accelerator = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    return (f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPU cores, {accelerator}, "
            f"Python {platform.python_version()}, torch {torch.__version__}")


_MAE_FIELDS_ADDED_LATER = {"norm_pix_loss": True}
"""MAEConfig fields newer than some finished runs, with the value those runs used."""


def _mae_settings(mae) -> dict[str, Any]:
    """The MAE stage's identity; later fields left out at their earlier value, so older runs still resume."""
    fields = dataclasses.asdict(mae)
    return {k: v for k, v in fields.items() if k not in _MAE_FIELDS_ADDED_LATER or v != _MAE_FIELDS_ADDED_LATER[k]}


def _finished(run: pathlib.Path) -> pathlib.Path | None:
    """The run's summary file if the run finished (``None`` otherwise): a resumed stage's marker."""
    summary = run / "summary.json"
    return summary if summary.exists() and json.loads(summary.read_text()).get("finished") else None


def _summary(run: pathlib.Path) -> dict[str, Any]:
    path = run / "summary.json"
    return json.loads(path.read_text()) if path.exists() else {}


def _plot_success(report: dict[str, Any], path: pathlib.Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(report["success_rate"])
    rates = [report["success_rate"][n]["rate"] for n in names]
    low = [r - report["success_rate"][n]["ci95"][0] for n, r in zip(names, rates)]
    high = [report["success_rate"][n]["ci95"][1] - r for n, r in zip(names, rates)]
    fig, ax = plt.subplots(figsize=(4, 3.5), dpi=100)
    ax.bar(names, rates, yerr=[low, high], capsize=6, color=["tab:blue", "tab:gray"])
    ax.set_ylim(0, 1)
    ax.set_ylabel(f"success rate ({report['task']}, 95% CI)")
    ax.set_title(f"{report['demos']} demos, preset {report['preset']}")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def _markdown(report: dict[str, Any]) -> str:
    lines = [f"# RPT pipeline report — preset `{report['preset']}`, task `{report['task']}`", "",
             f"`{report['command']}` — {report['total_seconds'] / 60:.1f} minutes of stage time on "
             f"{report['machine']}.", "",
             "| policy | success | rate | 95% CI |", "| --- | --- | --- | --- |"]
    for name, r in report["success_rate"].items():
        lines.append(f"| {name} | {r['successes']}/{r['episodes']} | {r['rate']:.1%} | "
                     f"{r['ci95'][0]:.1%}–{r['ci95'][1]:.1%} |")
    val = (report["pretrain"].get("validation") or {})
    lines += ["", f"- fine-tuning demos: {report['demos']} (first episodes of the `{report['task']}` dataset); "
              f"evaluation seeds {report['eval_seeds'][0]}..{report['eval_seeds'][1]} (unseen layouts)",
              f"- pre-training data: {report['pretrain_episodes']} episodes",
              "- execution: " + (f"temporal ensembling of every step's chunk (m = {te})"
                                 if (te := report["preset_settings"].get("temporal_ensemble")) else
                                 "each 16-action chunk open loop (the paper's)")]
    if val:
        lines.append(f"- pre-training validation masked loss {val['masked_loss']:.4f} vs {val['mean_baseline']:.4f} "
                     "predicting the mean")
    if report["preset_settings"].get("mask_past"):
        lines.append(f"- the actors see {', '.join(report['preset_settings']['mask_past'])} at the current step only")
    importance = report.get("input_importance") or {}
    if importance:
        inputs = list(next(iter(importance.values())))
        lines += ["", "Held-out BC loss with one input swapped between samples (equal to `intact`: the input is "
                  "not used):", "", "| policy | " + " | ".join(inputs) + " |", "| --- |" + " --- |" * len(inputs)]
        lines += [f"| {n} | " + " | ".join(f"{v[i]:.4f}" for i in inputs) + " |" for n, v in importance.items()]
    lines += ["", "| stage | seconds | skipped on this run |", "| --- | --- | --- |"]
    lines += [f"| {k} | {v['seconds']:.0f} | {'yes' if v['skipped'] else ''} |" for k, v in report["timings"].items()]
    if report["preset"] == "tiny":
        lines += ["", "`tiny` checks the wiring end to end; it is far too small to learn the task."]
    lines += ["", "Plots: `success.png`, `pretrain/curves.png`, `finetune_*/curves.png`; videos in `eval_*/`."]
    return "\n".join(lines) + "\n"
