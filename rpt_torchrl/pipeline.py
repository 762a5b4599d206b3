"""``rpt-torchrl pipeline``: the whole method, stage by stage, resumable, with a report.

collect (pre-training tasks + the target task's demonstrations) → in-domain MAE encoder (or an
MVP checkpoint) → encode → masked pre-training → fine-tune RPT and the scratch baseline on the
same demonstrations → evaluate both on unseen layouts → ``report.md`` / ``report.json`` + plots.
A stage is done iff its output directory holds its record, ``stage.json``, with the same
settings (:func:`run_stage`): an interrupted run continues where it stopped, a finished one
redoes nothing, and other settings in the same ``--out`` are refused. To redo a stage, remove
its directory and those of the stages that read it.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import pathlib
import time
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

from rpt_torchrl.atomic import save_figure_atomic, write_json_atomic, write_text_atomic
from rpt_torchrl.identity import check_identity
from rpt_torchrl.machine import machine_description

if TYPE_CHECKING:  # torch loads on the first run, not when the command line is built
    import torch

log = logging.getLogger(__name__)


@dataclasses.dataclass(frozen=True)
class Preset:
    """The sizes of one pipeline run.

    Attributes:
        name: ``tiny`` (a wiring check in minutes, too small to learn), ``quick`` (50 demos:
            13-29 minutes on 2 cores, 25-50% on pick, not reliably 40%), ``small`` (the default and
            the experiments' base: 100 demos, twice the data; 42-68% on pick over five runs),
            ``full`` (the GPU / long-run configuration).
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
            decay ``m``) instead of executing each action chunk open loop; ``None``: open loop.
        mask_past: modalities both fine-tuned actors (RPT and scratch) see only at the current
            step (:class:`~rpt_torchrl.models.ActionChunkActor`); ``()``: the whole history.
        parallel_arms: arms fine-tuned and evaluated side by side, each in its own process with
            ``cores / parallel_arms`` torch threads and its envs in that process: on 2 CPU cores
            two one-thread jobs get more done than one two-thread job. ``1``: one after the other.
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
    parallel_arms: int = 1


PRESETS = {
    "tiny": Preset("tiny", episodes=6, demos=5, image_size=32,
                   mae=dict(image_size=32, patch_size=8, depth=2, steps=60, batch_size=32, decoder_depth=1,
                            pool="keypoints"),
                   model=dict(hidden_dim=64, num_heads=4, num_blocks=2, context_length=4, chunk_size=8),
                   pretrain_epochs=3, finetune_epochs=6, batch_size=32, eval_episodes=6, parallel_arms=2),
    "quick": Preset("quick", episodes=60, demos=50, image_size=64,
                    mae=dict(image_size=64, patch_size=8, depth=6, steps=300, batch_size=64, pool="keypoints"),
                    model=dict(context_length=8), pretrain_epochs=8, finetune_epochs=32, batch_size=64,
                    eval_episodes=50, temporal_ensemble=0.01, parallel_arms=2),
    "small": Preset("small", episodes=120, demos=100, image_size=64,
                    mae=dict(image_size=64, patch_size=8, depth=6, steps=600, batch_size=64, pool="keypoints"),
                    model=dict(context_length=8), pretrain_epochs=8, finetune_epochs=16, batch_size=64,
                    eval_episodes=50, temporal_ensemble=0.01, parallel_arms=2),
    "full": Preset("full", episodes=2000, demos=500, image_size=128,
                   mae=dict(arch="vit_small", image_size=128, patch_size=16, depth=None, steps=50_000, batch_size=256),
                   model=dict(context_length=16), pretrain_epochs=300, finetune_epochs=300, batch_size=1024,
                   eval_episodes=200, workers=8),
}
DEFAULT_PRESET = "small"
"""What ``rpt-torchrl pipeline`` runs without ``--preset``: the smallest size whose every measured run
learned pick (both arms at 40% or better in five runs; ``quick``'s scratch arm in none of four,
``results/README.md``)."""
PRETRAIN_TASKS = ("pick", "bin_pick")
ARMS = ("rpt", "scratch", "act", "diffusion")
"""What the pipeline can fine-tune and evaluate on the same demonstrations and layouts: RPT
(pre-trained trunk), ``scratch`` (the same network untrained), and TorchRL's ACT and diffusion
policy on the same latents and state (:mod:`rpt_torchrl.peers`)."""
DEFAULT_ARMS = ("rpt", "scratch")
TASK_SEEDS = {"pick": 0, "bin_pick": 100_000, "stack": 200_000, "destack": 300_000,
              "aloha_transfer_cube": 400_000, "aloha_insertion": 500_000}
"""Collection seeds per task: layouts never repeat across tasks, nor in evaluation (1 000 000+)."""


STAGE_RECORD = "stage.json"
"""The file a finished stage leaves in its output directory: ``{"stage", "settings", "seconds"}``."""


def run_stage(name: str, directory: pathlib.Path, settings: dict[str, Any], fn: Callable[[], Any]) -> tuple[bool, Any]:
    """Runs one pipeline stage unless it is done; the one rule the pipeline resumes by.

    A stage is done iff ``directory/stage.json`` exists and records the same ``settings``
    (:func:`~rpt_torchrl.identity.check_identity`: other settings are refused). Otherwise ``fn``
    runs and, once it returns, the record is written atomically with the seconds it took.

    Args:
        name: the stage's name, e.g. ``"collect pick"``.
        directory: the stage's output directory (its record goes there).
        settings: everything that makes the stage's output what it is (JSON values).
        fn: makes the output.

    Returns:
        ``(done_before, result)``: whether the record was found (``fn`` not called, ``result``
        ``None``), else ``fn``'s result; the record's ``seconds`` are in ``directory/stage.json``.

    Raises:
        SettingsMismatchError: the record holds other settings; the message names each field.

    Examples:
        >>> import pathlib, tempfile
        >>> where = pathlib.Path(tempfile.mkdtemp()) / "stage"
        >>> run_stage("demo", where, {"seed": 0}, lambda: "made")
        (False, 'made')
        >>> run_stage("demo", where, {"seed": 0}, lambda: "made again")
        (True, None)
        >>> run_stage("demo", where, {"seed": 1}, lambda: "other")  # doctest: +ELLIPSIS
        Traceback (most recent call last):
        ...
        rpt_torchrl.identity.SettingsMismatchError: ... (seed: recorded 0, asked 1): use another --out, or ...
    """
    record = read_stage_record(directory)
    if record is not None:
        check_identity(record["settings"], settings, where=f"{directory} (pipeline stage {name!r})",
                       fix="use another --out, or the settings it was made with")
        return True, None
    start = time.perf_counter()
    result = fn()
    write_json_atomic(directory / STAGE_RECORD, {"stage": name, "settings": settings,
                                                 "seconds": round(time.perf_counter() - start, 1)})
    return False, result


def read_stage_record(directory: pathlib.Path) -> dict[str, Any] | None:
    """The stage record in ``directory`` (``None`` if there is none).

    Runs made before stage records only left one for the vision stage, holding the settings
    themselves; it reads as a record of those settings.
    """
    path = directory / STAGE_RECORD
    if not path.exists():
        return None
    record = json.loads(path.read_text())
    if "settings" in record:
        return record
    legacy = {}  # {"mae": {...}, "data": [...]}, read as the flat settings of today's vision stage
    for key, value in record.items():
        legacy |= _flat(key, value) if isinstance(value, dict) else {key: value}
    return {"settings": legacy, "seconds": None}


def _flat(prefix: str, fields: dict[str, Any]) -> dict[str, Any]:
    """``{"prefix.name": value}``: a mismatch then names the very field that differs."""
    return {f"{prefix}.{k}": v for k, v in fields.items()}


def run_pipeline(out: str | pathlib.Path, *, preset: str = DEFAULT_PRESET, task: str = "pick",
                 encoder: str | None = None, seed: int = 0, arms: Sequence[str] = DEFAULT_ARMS,
                 parallel_arms: int | None = None, step_budgets: Mapping[str, int] | None = None,
                 progress: bool = True, echo: Callable[[str], None] = log.info,
                 device: str | torch.device = "auto") -> dict[str, Any]:
    """Runs (or resumes) the pipeline into ``out``; returns the report (also ``out/report.json``).

    Each stage is done iff its output directory holds a stage record with the same settings
    (:func:`run_stage`); a rerun of a finished pipeline redoes nothing, and other settings in
    the same ``out`` are refused.

    Keyword Args:
        preset: ``tiny``, ``quick``, ``small`` or ``full`` (:data:`PRESETS`). Defaults to
            ``"small"`` (:data:`DEFAULT_PRESET`).
        task: the fine-tuning and evaluation task. Defaults to ``"pick"``.
        encoder: ``mvp:PATH`` to use an MVP checkpoint instead of training an MAE encoder.
            Defaults to ``None`` (in-domain MAE).
        seed: training seed (collection and evaluation seeds are fixed per task). Defaults to 0.
        arms: the policies to fine-tune and evaluate, from :data:`ARMS`. Defaults to
            :data:`DEFAULT_ARMS` (RPT and scratch).
        parallel_arms: arms fine-tuned and evaluated side by side (:attr:`Preset.parallel_arms`).
            Defaults to ``None`` (the preset's).
        step_budgets: per peer, how many times the RPT arms' fine-tuning steps it trains, over
            :data:`~rpt_torchrl.peers.STEP_BUDGETS` (its budget search's choice: the diffusion
            policy 16×), e.g. ``{"diffusion": 1}`` for equal steps. Defaults to ``None`` (those).
        progress: show progress bars. Defaults to ``True``.
        echo: called with one line per stage. Defaults to logging at INFO level.
        device: ``auto``, ``cpu``, ``cuda`` or ``cuda:K`` (:func:`~rpt_torchrl.device.resolve_device`),
            where every stage after collection runs (MAE, encoding, pre-training, fine-tuning,
            evaluation's actor and, on CUDA, its encoder); training stages use bf16 autocast on CUDA
            (:func:`~rpt_torchrl.device.use_bf16`). Recorded in the report, not in the stages'
            settings: finished stages stay done on another machine (a training stage stopped midway
            resumes on the kind of device it started on: its checkpoint holds its precision and that
            device's random state). Defaults to ``"auto"`` (CUDA when there is one).

    Raises:
        SettingsMismatchError: ``out`` holds a stage made with other settings.
        ValueError: an unknown ``preset``, a budget that is no positive integer of a peer, or a
            device this machine does not have.
    """
    from rpt_torchrl.data import CollectConfig, collect
    from rpt_torchrl.device import resolve_device, use_bf16
    from rpt_torchrl.models import RPTConfig
    from rpt_torchrl.peers import STEP_BUDGETS
    from rpt_torchrl.train import TrainConfig, pretrain
    from rpt_torchrl.vision import MAEConfig, encode_dataset, pretrain_mae

    device = resolve_device(device)
    if preset not in PRESETS:
        raise ValueError(f"preset={preset!r} is unknown; choose one of {sorted(PRESETS)}.")
    arms = tuple(dict.fromkeys(arms))
    unknown = [a for a in arms if a not in ARMS]
    if unknown or not arms:
        raise ValueError(f"--arms {' '.join(arms)}: choose one or more of {' '.join(ARMS)}.")
    budgets = {**STEP_BUDGETS, **(step_budgets or {})}
    wrong = {k: v for k, v in budgets.items() if k not in STEP_BUDGETS or not isinstance(v, int) or v < 1}
    if wrong:
        raise ValueError(f"step_budgets={wrong}: give each peer ({' '.join(STEP_BUDGETS)}) a whole number of times "
                         f"the RPT arms' steps, at least 1 (--diffusion-budget K).")
    p = PRESETS[preset]
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    timings: dict[str, dict[str, Any]] = {}
    timings_file = out / "timings.json"
    earlier = json.loads(timings_file.read_text()) if timings_file.exists() else {}

    def record(stages: dict[str, dict[str, Any]]) -> None:
        for name, timing in stages.items():
            # A stage found done keeps the time it took when it ran.
            seconds = timing["seconds"] if timing["seconds"] is not None else earlier.get(name, {}).get("seconds", 0.0)
            timings[name] = {"seconds": seconds, "skipped": timing["skipped"]}
            echo(f"{name}: {'already done' if timing['skipped'] else 'done'} ({seconds:.0f} s)")
        write_json_atomic(timings_file, {**earlier, **timings})

    def stage(name: str, directory: pathlib.Path, settings: dict[str, Any], fn: Callable[[], Any]) -> Any:
        done, result = timed_stage(name, directory, settings, fn)
        record({name: done})
        return result

    tasks = list(dict.fromkeys([*PRETRAIN_TASKS, task]))
    episodes = {t: max(p.episodes, p.demos + max(2, p.demos // 10)) if t == task else p.episodes for t in tasks}
    for t in tasks:
        config = CollectConfig(t, episodes[t], workers=p.workers, image_size=p.image_size, seed=TASK_SEEDS[t])
        dest = out / "data" / t
        stage(f"collect {t}", dest, {"task": t, "episodes": episodes[t], "image_size": p.image_size,
                                     "seed": TASK_SEEDS[t]},
              lambda c=config, d=dest: collect(c, d, command=f"rpt-torchrl pipeline --out {out}", progress=progress))

    if encoder is None:
        mae = MAEConfig(**{**p.mae, "seed": seed})
        spec = str(out / "vision" / "encoder.pt")
        stage("vision (MAE)", out / "vision",
              {"data": [str(out / "data" / t) for t in PRETRAIN_TASKS], **_flat("mae", _mae_settings(mae))},
              lambda: pretrain_mae([out / "data" / t for t in PRETRAIN_TASKS], spec, mae, progress=progress,
                                   device=device))
    else:
        spec = encoder
    for t in tasks:
        stage(f"encode {t}", out / "encoded" / t, {"source": str(out / "data" / t), "encoder": spec},
              lambda t=t: encode_dataset(out / "data" / t, out / "encoded" / t, spec, progress=progress,
                                         device=device))

    model = RPTConfig(**p.model)
    train = TrainConfig(epochs=p.pretrain_epochs, batch_size=p.batch_size, warmup_epochs=p.pretrain_epochs / 6,
                        seed=seed, bf16=use_bf16(device))
    pretrain_data = [out / "encoded" / t for t in PRETRAIN_TASKS]
    trunk = _flat("model", p.model)
    stage("pretrain", out / "pretrain", {"data": [str(d) for d in pretrain_data], **trunk,
                                         "epochs": p.pretrain_epochs, "batch_size": p.batch_size, "seed": seed},
          lambda: pretrain(pretrain_data, out / "pretrain", model_config=model, train_config=train, resume=True,
                           progress=progress, device=device))
    ft_train = dataclasses.replace(train, epochs=p.finetune_epochs, warmup_epochs=p.finetune_epochs / 6)
    finetuned = arms
    budget = {name: budgets.get(name, 1) for name in finetuned}  # rpt and scratch: the preset's steps
    jobs = {name: dict(out=out, name=name, preset=p, task=task, seed=seed, model=model, budget=budget[name],
                       train=ft_train, device=str(device)) for name in finetuned}
    side_by_side = min(p.parallel_arms if parallel_arms is None else parallel_arms, len(finetuned))
    arms_start = time.perf_counter()
    if side_by_side > 1:
        import concurrent.futures
        import multiprocessing
        import os

        threads = max(1, (os.cpu_count() or 1) // side_by_side)
        with concurrent.futures.ProcessPoolExecutor(side_by_side, mp_context=multiprocessing.get_context("spawn"),
                                                    initializer=exit_with_parent, initargs=(os.getpid(),)) as pool:
            futures = {pool.submit(run_arm, **job, progress=False, threads=threads, workers=1): name
                       for name, job in jobs.items()}
            for future in concurrent.futures.as_completed(futures):
                record(future.result())  # a failed arm raises here, the others' stages kept
    else:
        for job in jobs.values():
            record(run_arm(**job, progress=progress))
    results = {name: json.loads((out / f"eval_{name}" / "results.json").read_text()) for name in finetuned}
    arm_stages = [n for n in timings if n.split(" ", 1)[0] in ("finetune", "evaluate")]
    arms_wall = sum(timings[n]["seconds"] for n in arm_stages)
    if side_by_side > 1:  # the chains overlapped: their wall time, not their sum
        ran = any(not timings[n]["skipped"] for n in arm_stages)
        previous = out / "report.json"
        arms_wall = round(time.perf_counter() - arms_start, 1) if ran or not previous.exists() else \
            json.loads(previous.read_text()).get("arms_wall_seconds", arms_wall)

    from rpt_torchrl.train.importance import run_importance

    # whether each actor reads its cameras or extrapolates its history (held-out BC loss, inputs swapped)
    importance = {n: run_importance(out / f"finetune_{n}")["loss"] for n in finetuned if n in ("rpt", "scratch")}
    report = {
        "preset": preset, "task": task, "demos": p.demos, "pretrain_tasks": list(PRETRAIN_TASKS),
        "pretrain_episodes": {t: episodes[t] for t in PRETRAIN_TASKS}, "encoder": spec,
        "chunk_size": model.chunk_size,
        "success_rate": {n: {"rate": r["success_rate"], "ci95": r["ci95"], "successes": r["successes"],
                             "episodes": r["episodes"]} for n, r in results.items()},
        "eval_seeds": results[finetuned[0]]["seeds"], "train_seed": seed, "arms": list(finetuned),
        "pretrain": _summary(out / "pretrain"), "finetune": {n: _summary(out / f"finetune_{n}") for n in finetuned},
        "input_importance": importance, "timings": timings, "total_seconds": round(sum(t["seconds"] for t in timings.values()), 1),
        "step_budgets": {n: k for n, k in budget.items() if k > 1},
        "arms_wall_seconds": arms_wall, "parallel_arms": side_by_side,
        "wall_seconds": round(sum(t["seconds"] for n, t in timings.items() if n not in arm_stages) + arms_wall, 1),
        "preset_settings": dataclasses.asdict(p), "machine": machine_description(), "device": str(device),
        "command": f"rpt-torchrl pipeline --preset {preset} --task {task} --out {out}"
                   + (f" --encoder {encoder}" if encoder else "") + (f" --seed {seed}" if seed else "")
                   + (f" --arms {' '.join(finetuned)}" if finetuned != DEFAULT_ARMS else "")
                   + (f" --diffusion-budget {budget['diffusion']}"
                      if budget.get("diffusion", STEP_BUDGETS["diffusion"]) != STEP_BUDGETS["diffusion"] else ""),
    }
    write_report(report, out)
    return report


def timed_stage(name: str, directory: pathlib.Path, settings: dict[str, Any],
                fn: Callable[[], Any]) -> tuple[dict[str, Any], Any]:
    """:func:`run_stage`, returning ``({"seconds", "skipped"}, result)``: the seconds its record holds,
    so a rerun that finds the stage done reports what the first run did (``None`` in records older
    than stage times)."""
    done, result = run_stage(name, directory, settings, fn)
    return {"seconds": read_stage_record(directory)["seconds"], "skipped": done}, result


def exit_with_parent(parent: int, *, poll_s: float = 1.0) -> None:
    """Ends this process once ``parent`` has (a process pool's initializer).

    A pool's workers outlive a pipeline stopped by ``kill`` (SIGTERM or SIGKILL; Ctrl-C reaches the
    whole process group) and go on training and evaluating into its ``--out`` unseen, beside the
    next run there. A daemon thread polls the parent's pid and exits within ``poll_s`` seconds;
    a stopped arm resumes from its last checkpoint like any other stage.

    Args:
        parent: the pid of the process that must stay alive (the pipeline's ``os.getpid()``).

    Keyword Args:
        poll_s: seconds between checks. Defaults to ``1.0``.
    """
    import os
    import threading

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(poll_s)
        log.warning("the pipeline (pid %d) has stopped: this arm's process %d stops too", parent, os.getpid())
        os._exit(1)

    threading.Thread(target=watch, name="exit-with-parent", daemon=True).start()


def run_arm(*, out: pathlib.Path, name: str, preset: Preset, task: str, seed: int, model, train,
            budget: int = 1, progress: bool = True, threads: int | None = None, workers: int | None = None,
            device: str = "auto") -> dict[str, dict[str, Any]]:
    """One arm's two stages: fine-tune ``name`` on ``out/encoded/<task>``, then evaluate it.

    A function of its own so that :func:`run_pipeline` can run arms in processes side by side.

    Keyword Args:
        out: the pipeline directory.
        name: an arm of :data:`ARMS`.
        preset: the run's sizes.
        task: the fine-tuning and evaluation task.
        seed: training seed.
        model: the :class:`~rpt_torchrl.models.RPTConfig` of the scratch arm (and the chunk size).
        train: the fine-tuning :class:`~rpt_torchrl.train.TrainConfig`.
        budget: this arm trains ``budget`` times ``train``'s epochs (and warm-up), a peer's step
            budget (:data:`~rpt_torchrl.peers.STEP_BUDGETS`). Defaults to ``1``.
        progress: progress bars. Defaults to ``True``.
        threads: torch threads in this process. Defaults to ``None`` (torch's choice).
        workers: evaluation envs (``1``: in this process). Defaults to ``None`` (the preset's).
        device: where fine-tuning and the evaluated actor run (a string: arms may run in spawned
            processes). Defaults to ``"auto"``.

    Returns:
        ``{stage name: {"seconds", "skipped"}}`` for ``finetune <name>`` and ``evaluate <name>``.
    """
    from rpt_torchrl.evaluate import EVAL_SEED, evaluate
    from rpt_torchrl.train.finetune import finetune

    if threads:
        import torch

        torch.set_num_threads(threads)
    p, workers = preset, workers or preset.workers
    method = name if name in ("act", "diffusion") else "rpt"
    init = out / "pretrain" if name == "rpt" else "scratch"
    train = dataclasses.replace(train, epochs=train.epochs * budget, warmup_epochs=train.warmup_epochs * budget)
    common = {"data": str(out / "encoded" / task), "demos": p.demos, "epochs": p.finetune_epochs * budget,
              "batch_size": p.batch_size, "seed": seed}
    if method == "rpt":
        settings = {**common, "init": str(init), "mask_past": list(p.mask_past), **_flat("model", p.model)}
    else:  # a peer: its own architecture (defaults, recorded: a changed default is a new stage), RPT's chunk
        from rpt_torchrl.peers import PEER_CONFIGS

        settings = {**common, "method": method, "chunk_size": model.chunk_size,
                    "peer_config": PEER_CONFIGS[method]().to_dict()}
    timings = {}
    timings[f"finetune {name}"], _ = timed_stage(f"finetune {name}", out / f"finetune_{name}", settings, lambda: finetune(
        out / "encoded" / task, out / f"finetune_{name}", method=method, init=init, episodes=p.demos,
        mask_past=p.mask_past if method == "rpt" else (), chunk_size=None if method == "rpt" else model.chunk_size,
        model_config=model if init == "scratch" and method == "rpt" else None, train_config=train, resume=True,
        progress=progress, device=device))
    dest = out / f"eval_{name}"
    settings = {"policy": str(out / f"finetune_{name}"), "task": task, "episodes": p.eval_episodes,
                "seed": EVAL_SEED, "temporal_ensemble": p.temporal_ensemble, "video": 2}
    if method == "diffusion":  # the only arm that samples: a run from before executed the chain from zeros
        settings["exploration"] = "random"
    timings[f"evaluate {name}"], _ = timed_stage(f"evaluate {name}", dest, settings, lambda: evaluate(
        out / f"finetune_{name}", task=task, episodes=p.eval_episodes, seed=EVAL_SEED, out=dest, workers=workers,
        parallel=workers > 1, video=2, temporal_ensemble=p.temporal_ensemble, progress=progress, device=device))
    return timings


def write_report(report: dict[str, Any], out: str | pathlib.Path) -> None:
    """Writes ``report.json``, ``report.md`` and ``success.png`` into ``out``, each atomically.

    Args:
        report: what :func:`run_pipeline` returns.
        out: the pipeline directory.
    """
    out = pathlib.Path(out)
    save_figure_atomic(success_figure(report), out / "success.png")
    write_json_atomic(out / "report.json", report)
    write_text_atomic(out / "report.md", _markdown(report))


_MAE_FIELDS_ADDED_LATER = {"norm_pix_loss": True}
"""MAEConfig fields newer than some finished runs, with the value those runs used."""


def _mae_settings(mae) -> dict[str, Any]:
    """The MAE stage's identity; later fields left out at their earlier value, so older runs still resume."""
    fields = dataclasses.asdict(mae)
    return {k: v for k, v in fields.items() if k not in _MAE_FIELDS_ADDED_LATER or v != _MAE_FIELDS_ADDED_LATER[k]}


def _summary(run: pathlib.Path) -> dict[str, Any]:
    path = run / "summary.json"
    return json.loads(path.read_text()) if path.exists() else {}


def success_figure(report: dict[str, Any]):
    """The success-rate bars of a pipeline report, each with its 95% interval and its rate written above it.

    A rate of 0% has no bar to see: its marker and label sit on the axis.

    Examples:
        >>> fig = success_figure({"task": "pick", "demos": 5, "preset": "tiny", "success_rate": {
        ...     "rpt": {"rate": 0.5, "ci95": [0.2, 0.8]}, "scratch": {"rate": 0.0, "ci95": [0.0, 0.4]}}})
        >>> [t.get_text() for t in fig.axes[0].texts]
        ['50%', '0%']
    """
    from matplotlib.figure import Figure

    names = list(report["success_rate"])
    rates = [report["success_rate"][n]["rate"] for n in names]
    # clamped: an interval's end can miss the rate by a rounding error (1e-17 above 0%)
    low = [max(0.0, r - report["success_rate"][n]["ci95"][0]) for n, r in zip(names, rates)]
    high = [max(0.0, report["success_rate"][n]["ci95"][1] - r) for n, r in zip(names, rates)]
    fig = Figure(figsize=(4, 3.5), dpi=100)
    ax = fig.subplots()
    colours = {"rpt": "tab:blue", "scratch": "tab:gray", "act": "tab:orange", "diffusion": "tab:green"}
    ax.bar(names, rates, yerr=[low, high], capsize=6, color=[colours.get(n, "tab:purple") for n in names])
    ax.plot(range(len(names)), rates, linestyle="none", marker="D", color="black", zorder=3, clip_on=False)
    for i, rate in enumerate(rates):
        ax.annotate(f"{rate:.0%}", (i, rate), xytext=(8, 4), textcoords="offset points", fontsize=9)
    ax.set_ylim(0, 1)
    ax.set_ylabel(f"success rate ({report['task']}, 95% CI)")
    ax.set_title(f"{report['demos']} demos, preset {report['preset']}")
    fig.tight_layout()
    return fig


def _markdown(report: dict[str, Any]) -> str:
    lines = [f"# RPT pipeline report — preset `{report['preset']}`, task `{report['task']}`", "",
             f"`{report['command']}` — {report.get('wall_seconds', report['total_seconds']) / 60:.1f} minutes "
             + (f"({report['total_seconds'] / 60:.1f} of stage time, {report['parallel_arms']} arms at a time) "
                if report.get("parallel_arms", 1) > 1 else "of stage time ")
             + f"on {report['machine']}" + (f", stages on {report['device']}" if report.get("device") else "") + ".", "",
             "| policy | success | rate | 95% CI |", "| --- | --- | --- | --- |"]
    for name, r in report["success_rate"].items():
        lines.append(f"| {name} | {r['successes']}/{r['episodes']} | {r['rate']:.1%} | "
                     f"{r['ci95'][0]:.1%}–{r['ci95'][1]:.1%} |")
    val = (report["pretrain"].get("validation") or {})
    lines += ["", f"- fine-tuning demos: {report['demos']} (first episodes of the `{report['task']}` dataset); "
              f"evaluation seeds {report['eval_seeds'][0]}..{report['eval_seeds'][1]} (unseen layouts)",
              "- pre-training data: " + ", ".join(f"{t} {n}" for t, n in report["pretrain_episodes"].items())
              + " episodes",
              "- execution: " + (f"temporal ensembling of every step's chunk (m = {te})"
                                 if (te := report["preset_settings"].get("temporal_ensemble")) else
                                 f"each {report['chunk_size']}-action chunk open loop (the paper's)")]
    from rpt_torchrl.peers import STEP_BUDGETS

    for name, budget in (report.get("step_budgets") or {}).items():
        steps = (report["finetune"].get(name) or {}).get("step")
        searched = STEP_BUDGETS.get(name, 1)
        lines.append(f"- {name}: {budget}× the other arms' fine-tuning steps" + (f" ({steps})" if steps else "")
                     + (", the budget its search chose (`rpt_torchrl.peers.STEP_BUDGETS`)" if budget == searched
                        else f", set by {'--diffusion-budget' if name == 'diffusion' else 'step_budgets'} "
                             f"(its search chose {searched}×)"))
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
