"""The rpt-torchrl command line: one subcommand per stage of the pipeline.

Building the parser imports nothing heavy: each subcommand declares its options only when it
is used (:class:`_Subcommand`), because their defaults and choices come from the library
(``TrainConfig``, ``MAEConfig``, ``CollectConfig``, ``TASKS``, ...), whose modules import torch
and MuJoCo. ``rpt-torchrl --help`` therefore answers at once.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from typing import Any

from rpt_torchrl.errors import CheckpointError, DatasetError, MissingExtraError, SettingsMismatchError

DESCRIPTION = ("The rpt-torchrl command: one subcommand per stage of RPT (collect, vision pre-training, "
               "encode, pre-train, fine-tune, evaluate, RL fine-tuning), or the whole pipeline at once; import and export "
               "bring your own robot data (LeRobot datasets) in and out. "
               "`rpt-torchrl COMMAND --help` lists a command's options and their defaults.")


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends ``(default: ...)`` to each option's help, unless it is required or its help states its default."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if action.required or "default:" in text:
            return text
        return super()._get_help_string(action)


class _Subcommand(argparse.ArgumentParser):
    """A subcommand's parser that declares its options the first time it parses or prints help.

    Keyword Args:
        add_options: called once with this parser to add its options. Defaults to ``None``
            (nothing to add).

    Examples:
        >>> declare = lambda p: p.add_argument("--n", type=int, default=3, help="how many")
        >>> sub = _Subcommand(prog="demo", add_options=declare)
        >>> sub.parse_args([]).n
        3
    """

    def __init__(self, *args: Any, add_options: Callable[[argparse.ArgumentParser], None] | None = None,
                 **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)
        self._add_options = add_options

    def declare_options(self) -> _Subcommand:
        """Adds the options if that has not happened yet; returns this parser."""
        if self._add_options is not None:
            add_options, self._add_options = self._add_options, None
            add_options(self)
        return self

    def parse_known_args(self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None):
        self.declare_options()
        return super().parse_known_args(args, namespace)

    def format_usage(self) -> str:
        self.declare_options()
        return super().format_usage()

    def format_help(self) -> str:
        self.declare_options()
        return super().format_help()


def _keyword_defaults(function: Callable[..., Any]) -> dict[str, Any]:
    """``{name: default}`` of a function's parameters that have one (the CLI shows and uses these)."""
    return {name: p.default for name, p in inspect.signature(function).parameters.items()
            if p.default is not inspect.Parameter.empty}


def _field_defaults(config_class: type) -> dict[str, Any]:
    """``{name: default}`` of a dataclass's fields that have one (``default_factory`` called)."""
    out = {}
    for field in dataclasses.fields(config_class):
        if field.default is not dataclasses.MISSING:
            out[field.name] = field.default
        elif field.default_factory is not dataclasses.MISSING:
            out[field.name] = field.default_factory()
    return out


def _task_names() -> list[str]:
    """The task names of :data:`rpt_torchrl.envs.TASKS` (importing it loads MuJoCo: call it lazily)."""
    from rpt_torchrl.envs import TASKS

    return list(TASKS)


def _env_task_names() -> list[str]:
    """Every task ``make_env`` builds (the Franka tasks, then the ALOHA tasks): collect's and render's choices."""
    from rpt_torchrl.envs import env_tasks

    return env_tasks()


def _cameras(text: str) -> tuple[str, ...]:
    return tuple(c.strip() for c in text.split(",") if c.strip())


def _cmd_render(args: argparse.Namespace) -> int:
    from rpt_torchrl.envs import make_env
    from rpt_torchrl.expert import DEFAULT_NOISE, ExpertNoise, make_expert
    from rpt_torchrl.keys import image_key
    from rpt_torchrl.viz import contact_sheet, save_png

    env = make_env(args.task, cameras=args.cameras, image_size=args.image_size, seed=args.seed)
    expert = make_expert(args.task, noise=DEFAULT_NOISE if args.noise else ExpertNoise(), seed=args.seed)
    start = time.perf_counter()
    td = env.rollout(env.max_steps, expert)
    elapsed = time.perf_counter() - start
    frames = {cam: td[image_key(cam)].numpy() for cam in env.cameras}
    path = save_png(contact_sheet(frames, columns=args.columns), args.out)
    success = bool(td["next", "success"].any())
    print(
        f"{args.task}: {td.shape[0]} steps in {elapsed:.1f} s, expert success={success}, "
        f"cameras={','.join(env.cameras)} -> {path}"
    )
    return 0


def _cmd_collect(args: argparse.Namespace) -> int:
    import shlex

    from rpt_torchrl.data import CollectConfig, collect
    from rpt_torchrl.data.collection import CollectionInterrupted
    from rpt_torchrl.expert import DEFAULT_NOISE, ExpertNoise

    config = CollectConfig(
        task=args.task,
        episodes=args.episodes,
        workers=args.workers,
        image_size=args.image_size,
        cameras=args.cameras,
        seed=args.seed,
        keep_failures=args.keep_failures,
        from_pixels=args.cameras is None or bool(args.cameras),
        # Unset, the noise is the task's default (Franka DEFAULT_NOISE, ALOHA none).
        noise=ExpertNoise() if args.no_noise else None if args.noise_scale is None else DEFAULT_NOISE.scaled(args.noise_scale),
        policy=args.policy,
        decay=args.decay,
    )
    command = "rpt-torchrl " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if args.record_command else None
    try:
        meta = collect(config, args.out, command=command, progress=not args.quiet)
    except CollectionInterrupted as err:  # Ctrl-C: one line saying what is safe on disk, no traceback
        print(f"rpt-torchrl collect: {err}", file=sys.stderr)
        return 130
    print(
        f"{args.out}: {meta['num_episodes']} episodes, {meta['num_steps']} steps of {meta['task']} "
        f"(expert success {meta['success_rate']:.0%} over {meta['num_attempts']} attempts)"
    )
    return 0


def _command_line() -> str:
    import shlex

    return "rpt-torchrl " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def _cmd_import(args: argparse.Namespace) -> int:
    from rpt_torchrl.data.collection import CollectionInterrupted
    from rpt_torchrl.data.lerobot import LeRobotImportConfig, import_lerobot

    config = LeRobotImportConfig(cameras=args.cameras, state=args.state, action=args.action, fps=args.fps,
                                 image_size=args.image_size, recipe=args.recipe, max_episodes=args.max_episodes)
    try:
        meta = import_lerobot(args.lerobot, args.out, config, command=_command_line(), progress=not args.quiet)
    except CollectionInterrupted as err:  # Ctrl-C: one line saying what is safe on disk, no traceback
        print(f"rpt-torchrl import: {err}", file=sys.stderr)
        return 130
    origin = meta["origin"]
    print(f"{args.out}: {meta['num_episodes']} episodes, {meta['num_steps']} steps at {meta['control_hz']:g} Hz "
          f"from LeRobot {origin['version']} {origin['path']} ({origin['resampling']['source_fps']:g} fps), cameras "
          f"{','.join(meta['cameras'])} at {meta['image_size']} px")
    return 0


def _cmd_export(args: argparse.Namespace) -> int:
    from rpt_torchrl.data.lerobot import export_lerobot

    info = export_lerobot(args.lerobot, args.out, codec=args.codec, crf=args.crf, task=args.task)
    cameras = [k for k, f in info["features"].items() if f["dtype"] == "video"]
    print(f"{args.out}: LeRobot {info['codebase_version']}, {info['total_episodes']} episodes, "
          f"{info['total_frames']} frames at {info['fps']} fps, {len(cameras)} {args.codec} videos")
    return 0


def _cmd_pipeline(args: argparse.Namespace) -> int:
    from rpt_torchrl.pipeline import run_pipeline

    report = run_pipeline(args.out, preset=args.preset, task=args.task, encoder=args.encoder, seed=args.seed,
                          arms=args.arms, parallel_arms=args.parallel_arms,
                          step_budgets={"diffusion": args.diffusion_budget}, progress=not args.quiet, echo=print,
                          device=args.device)
    for name, r in report["success_rate"].items():
        low, high = r["ci95"]
        print(f"{name}: {args.task} success {r['successes']}/{r['episodes']} = "
              f"{r['rate']:.1%} (95% CI {low:.1%}-{high:.1%})")
    print(f"report: {args.out}/report.md")
    return 0


def _cmd_pretrain_vision(args: argparse.Namespace) -> int:
    import logging

    from rpt_torchrl.vision import MAEConfig, pretrain_mae

    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING)
    config = MAEConfig(
        arch=args.arch, image_size=args.image_size, patch_size=args.patch_size,
        depth=None if args.depth == 0 else args.depth, steps=args.steps, batch_size=args.batch_size,
        lr=args.lr, seed=args.seed, threads=args.threads, save_every=args.save_every,
        mask_ratio=args.mask_ratio, norm_pix_loss=not args.no_norm_pix_loss, pool=args.pool,
    )
    result = pretrain_mae(args.data, args.out, config, progress=not args.quiet, device=args.device, bf16=args.bf16)
    losses = result["losses"]
    print(
        f"{args.out}: MAE {config.arch} (depth {config.depth or 'named'}) {config.image_size}px/patch "
        f"{config.patch_size}, {config.steps} steps of {config.batch_size} frames from {result['frames']} in "
        f"{result['seconds']:.0f} s; loss {losses[0]:.4f} -> {sum(losses[-20:]) / len(losses[-20:]):.4f} "
        f"(mean of the last 20); curve {result['loss_png']}"
    )
    return 0


def _cmd_encode(args: argparse.Namespace) -> int:
    from rpt_torchrl.vision import encode_dataset

    meta = encode_dataset(args.data, args.out, args.encoder, batch_size=args.batch_size, pool=args.pool,
                          keep_images=args.keep_images, progress=not args.quiet, device=args.device)
    enc = meta["encoder"]
    print(
        f"{args.out}: {meta['num_steps']} steps encoded by {enc['name']} ({enc['pool']} pool, "
        f"{len(enc['cameras'])} cameras x {meta['latent_dim']} dims, sha256 {enc['sha256'][:12]})"
    )
    return 0


def _train_config(args: argparse.Namespace, device: Any):
    from rpt_torchrl.device import use_bf16
    from rpt_torchrl.train import TrainConfig

    return TrainConfig(
        epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay,
        warmup_epochs=args.epochs / 6 if args.warmup_epochs is None else args.warmup_epochs,
        val_fraction=args.val_fraction, seed=args.seed, bf16=use_bf16(device, args.bf16),
        logger=args.logger, ema=args.ema, fused=args.fused_optimizer,
    )


def _cmd_pretrain(args: argparse.Namespace) -> int:
    from rpt_torchrl.models import RPTConfig, parse_overrides
    from rpt_torchrl.train import pretrain
    from rpt_torchrl.train.distributed import init_distributed

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    info = init_distributed(args.device)
    summary = pretrain(args.data, args.out, model_config=RPTConfig(**parse_overrides(args.config)),
                       train_config=_train_config(args, info.device), resume=args.resume, stop_after=args.stop_after,
                       progress=not args.quiet, dist_info=info)
    if info.is_main:
        val = summary["validation"] or {}
        figures = (f"; validation masked loss {val['masked_loss']:.4f} vs {val['mean_baseline']:.4f} predicting the mean"
                   if val else "")
        state = "finished" if summary["finished"] else "stopped (resume with --resume)"
        robots = summary.get("embodiments")
        if robots:
            figures += "; robots " + ", ".join(f"{name} ({r['batch_share']} windows a batch)" for name, r in robots.items())
        print(f"{args.out}: pre-training {state} at step {summary['step']}/{summary['total_steps']} in "
              f"{summary['elapsed_s']:.0f} s, train loss {summary['final_train_loss']:.4f}{figures}")
    return 0


def _cmd_finetune(args: argparse.Namespace) -> int:
    from rpt_torchrl.device import resolve_device
    from rpt_torchrl.models import RPTConfig, parse_overrides, parse_trainable
    from rpt_torchrl.peers import PEER_CONFIGS
    from rpt_torchrl.train.finetune import SCRATCH, finetune

    device = resolve_device(args.device)
    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    if args.method == "rpt" and args.init is None:
        raise ValueError("--init: --method rpt needs a pre-training run directory, or 'scratch' for the baseline.")
    init = args.init or SCRATCH
    peer_class = PEER_CONFIGS.get(args.method)
    overrides = parse_overrides(args.config, peer_class)  # a peer's --config sets its own config's fields
    if args.method == "rpt" and init != SCRATCH and overrides:
        raise ValueError("--config sets the architecture of --init scratch only; a pre-trained run brings its own.")
    summary = finetune(args.data, args.out, method=args.method, init=init, trainable=parse_trainable(args.trainable),
                       episodes=args.episodes, mask_past=tuple(args.mask_past),
                       model_config=RPTConfig(**overrides) if init == SCRATCH and args.method == "rpt" else None,
                       peer_config=peer_class(**overrides) if peer_class else None,
                       train_config=_train_config(args, device), resume=args.resume, stop_after=args.stop_after,
                       progress=not args.quiet, device=device)
    val = summary["validation"]
    state = "finished" if summary["finished"] else "stopped (resume with --resume)"
    arm = args.method if args.method != "rpt" else summary["init"]
    print(f"{args.out}: fine-tuning ({arm}, trainable={summary['trainable']}: "
          f"{summary['trainable_parameters']} parameters) on {summary['train_episodes']} demos {state} at step "
          f"{summary['step']}/{summary['total_steps']} in {summary['elapsed_s']:.0f} s, train loss "
          f"{summary['final_train_loss']:.4f}" + (f", validation BC loss {val['bc_loss']:.4f}" if val else "")
          + _stems_note(summary.get("stems")))
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from rpt_torchrl.evaluate import evaluate

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    result = evaluate(args.policy, task=args.task, episodes=args.episodes, seed=args.seed, out=args.out,
                      workers=args.workers, replan_interval=args.replan_interval,
                      temporal_ensemble=args.temporal_ensemble, video=args.video, encoder=args.encoder,
                      exploration=args.exploration, progress=not args.quiet, device=args.device)
    low, high = result["ci95"]
    print(f"{args.task}: success {result['successes']}/{result['episodes']} = {result['success_rate']:.1%} "
          f"(95% CI {low:.1%}-{high:.1%}), seeds {result['seeds'][0]}..{result['seeds'][1]}, "
          f"{result['elapsed_s']:.0f} s" + (f" ({result['episodes_reused']} episodes kept from before)"
                                             if result["episodes_reused"] else "") + f" -> {args.out}/results.json")
    return 0


def _cmd_rl_finetune(args: argparse.Namespace) -> int:
    from rpt_torchrl.agents.rl_finetune import RLConfig, rl_finetune

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    fields = {f: getattr(args, f) for f in _RL_FIELDS}
    config = RLConfig(total_frames=args.steps, hidden=tuple(args.hidden), **fields)

    def report(entry: dict) -> None:
        if args.quiet:
            return
        rate = "-" if entry["success_rate"] is None else f"{entry['success_rate']:.0%}"
        ret = "-" if entry["mean_return"] is None else f"{entry['mean_return']:.2f}"
        print(f"iteration {entry['iteration']}/{config.iterations}: {entry['frames']} env steps, "
              f"{entry['episodes']} episodes ended, success {rate}, return {ret}, "
              f"correction {entry['correction']:.3f} std"
              + (" (critic warm-up)" if entry["critic_only"] else "")
              + (f", trained on {entry['trained_steps']} steps (groups so far: {entry['groups']['written_groups']} "
                 f"with signal, {entry['groups']['dropped_groups']} all alike)" if "groups" in entry else "")
              + f", {entry['steps_per_s']:.0f} steps/s", flush=True)

    summary = rl_finetune(args.policy, args.out, task=args.task, config=config, encoder=args.encoder,
                          resume=args.resume, stop_after=args.stop_after, on_iteration=report)
    state = "finished" if summary["finished"] else "stopped (resume with --resume)"
    print(f"{args.out}: RL fine-tuning {state} after {summary['iterations']}/{summary['total_iterations']} "
          f"iterations, {summary['frames']} env steps -> {args.out}/progress.json, progress.png")
    return 0


# Each subcommand's options. They run when the subcommand is used, so their imports (and the
# torch / MuJoCo imports behind them) never slow down another command or the top-level help.

def _device_option(parser: argparse.ArgumentParser) -> None:
    """``--device``, the same on every stage that computes (checked by rpt_torchrl.device.resolve_device)."""
    parser.add_argument("--device", default="auto", metavar="auto|cpu|cuda[:K]",
                        help="where it runs: auto (a CUDA device when there is one, else the CPU), cpu, cuda "
                             "or cuda:K")


def _bf16_option(parser: argparse.ArgumentParser) -> None:
    """``--bf16`` / ``--no-bf16``; unset, the device decides (rpt_torchrl.device.use_bf16)."""
    parser.add_argument("--bf16", action=argparse.BooleanOptionalAction, default=None,
                        help="bfloat16 autocast (default: on a CUDA device, off on the CPU)")


def _render_options(parser: argparse.ArgumentParser) -> None:
    from rpt_torchrl.envs import make_env
    from rpt_torchrl.viz import contact_sheet

    env = _keyword_defaults(make_env)
    parser.add_argument("--task", required=True, choices=_env_task_names(), help="the task to run")
    parser.add_argument("--out", required=True, help="PNG file to write")
    parser.add_argument("--seed", type=int, default=0, help="seeds the layout and the expert")
    parser.add_argument("--image-size", type=int, default=env["image_size"], help="camera image side in pixels")
    parser.add_argument("--cameras", type=_cameras, default=env["cameras"],
                        help="comma-separated camera names (default: the robot's, Franka hand,left,right; ALOHA top)")
    parser.add_argument("--columns", type=int, default=_keyword_defaults(contact_sheet)["columns"],
                        help="time steps shown per camera")
    parser.add_argument("--noise", action="store_true", help="use the expert's default diversity noise")
    parser.set_defaults(func=_cmd_render)


def _collect_options(parser: argparse.ArgumentParser) -> None:
    from rpt_torchrl.data import CollectConfig

    d = _field_defaults(CollectConfig)
    parser.add_argument("--task", required=True, choices=_env_task_names(), help="the task the expert demonstrates")
    parser.add_argument("--episodes", type=int, required=True, help="episodes to store")
    parser.add_argument("--out", required=True, help="dataset directory (rerun to resume or append)")
    parser.add_argument("--workers", type=int, default=d["workers"], help="environment processes")
    parser.add_argument("--image-size", type=int, default=d["image_size"],
                        help="camera image side in pixels (default: 128; with --policy, the policy's)")
    parser.add_argument("--seed", type=int, default=d["seed"], help="base seed; episode i is seeded SEED + i")
    parser.add_argument("--keep-failures", action="store_true", help="store failed episodes too")
    parser.add_argument("--cameras", type=_cameras, default=d["cameras"],
                        help="comma-separated; an empty string records state only (default: the robot's, Franka "
                             "hand,left,right; ALOHA top)")
    parser.add_argument("--no-noise", action="store_true", help="expert without diversity noise")
    parser.add_argument("--noise-scale", type=float, default=None,
                        help="multiply the Franka expert's pose noise (5 mm / 5 deg; default 1); 4 gives many failed "
                             "grasps. The ALOHA expert, as ACT's, has none")
    parser.add_argument("--policy", default=None, metavar="RUN",
                        help="a fine-tuned RPT or scratch run (`rpt-torchrl finetune --method rpt`) acts instead of "
                             "the expert, as it is evaluated; its successful episodes are kept (self-imitation: "
                             "fine-tune again on demonstrations plus these). Cameras and image size are its own "
                             "(default: the scripted expert)")
    parser.add_argument("--decay", type=float, default=d["decay"],
                        help="the --policy's temporal-ensemble decay (ACT's m)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=_cmd_collect, record_command=True)


def _import_options(parser: argparse.ArgumentParser) -> None:
    from rpt_torchrl.data.lerobot import RECIPES, LeRobotImportConfig

    d = _field_defaults(LeRobotImportConfig)
    parser.add_argument("--lerobot", required=True, metavar="DIR",
                        help="a LeRobot dataset folder (v2.1 or v3.0, holding meta/info.json), already on disk")
    parser.add_argument("--out", required=True, help="our dataset directory to write (rerun to resume)")
    parser.add_argument("--cameras", type=_cameras, default=d["cameras"], metavar="FEATURE|NAME=FEATURE,...",
                        help="camera features, comma-separated; observation.images.hand becomes camera hand "
                             "(default: the recipe's, else every video or image feature)")
    parser.add_argument("--state", type=_cameras, default=d["state"], metavar="FEATURE,...",
                        help="features concatenated into the state (default: the recipe's, else observation.state)")
    parser.add_argument("--action", type=_cameras, default=d["action"], metavar="FEATURE,...",
                        help="features concatenated into the action (default: the recipe's, else action)")
    parser.add_argument("--fps", type=float, default=d["fps"], help="control rate to resample to (Hz)")
    parser.add_argument("--image-size", type=int, default=d["image_size"], help="square image side in pixels")
    parser.add_argument("--recipe", default=d["recipe"], choices=list(RECIPES),
                        help="a named mapping of a published dataset, e.g. berkeley_rpt, the paper's data "
                             "(default: none, the features as they are)")
    parser.add_argument("--max-episodes", type=int, default=d["max_episodes"],
                        help="import only the first N episodes (default: all)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=_cmd_import)


def _export_options(parser: argparse.ArgumentParser) -> None:
    from rpt_torchrl.data.lerobot import export_lerobot
    from rpt_torchrl.data.lerobot.video import CODECS

    d = _keyword_defaults(export_lerobot)
    parser.add_argument("--lerobot", required=True, metavar="DATASET",
                        help="our dataset directory (collected or imported, with images) to write as LeRobot v3.0")
    parser.add_argument("--out", required=True, help="the LeRobot dataset folder to create")
    parser.add_argument("--codec", default=d["codec"], choices=list(CODECS),
                        help="video codec: h264 plays everywhere, av1 is LeRobot's default")
    parser.add_argument("--crf", type=int, default=d["crf"], help="video quality factor (lower: closer to the frames)")
    parser.add_argument("--task", default=d["task"], help="task text of every episode (default: the dataset's task)")
    parser.set_defaults(func=_cmd_export)


def _pipeline_options(parser: argparse.ArgumentParser) -> None:
    from rpt_torchrl.peers import STEP_BUDGETS
    from rpt_torchrl.pipeline import ARMS, PRESETS, run_pipeline

    d = _keyword_defaults(run_pipeline)
    parser.add_argument("--out", default="runs/pipeline", help="run directory (rerun the same command to resume)")
    parser.add_argument("--preset", default=d["preset"], choices=list(PRESETS),
                        help="tiny: wiring check in minutes; quick: 50 demos, faster, learns pick less reliably; "
                             "small (default): 100 demos, learned pick in every measured run, the experiments' "
                             "base; full: GPU")
    parser.add_argument("--task", default=d["task"], choices=_task_names(), help="fine-tuning and evaluation task")
    parser.add_argument("--encoder", default=d["encoder"],
                        help="mvp:PATH to use an MVP checkpoint (default: train an in-domain MAE encoder)")
    parser.add_argument("--seed", type=int, default=d["seed"],
                        help="training seed (collection and evaluation seeds are fixed per task)")
    parser.add_argument("--parallel-arms", type=int, default=d["parallel_arms"], metavar="N",
                        help="arms fine-tuned and evaluated side by side, one process each (default: the preset's; "
                             "1: one after the other)")
    parser.add_argument("--arms", nargs="+", default=list(d["arms"]), choices=list(ARMS),
                        help="policies fine-tuned and evaluated on the same demonstrations and layouts: rpt, "
                             "scratch (same network, no pre-training), act and diffusion (TorchRL's)")
    parser.add_argument("--diffusion-budget", type=int, default=STEP_BUDGETS["diffusion"], metavar="K",
                        help="the diffusion arm trains K times the other arms' fine-tuning steps (its budget "
                             "search's choice; 1: equal steps)")
    _device_option(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress bars")
    parser.set_defaults(func=_cmd_pipeline)


def _pretrain_vision_options(parser: argparse.ArgumentParser) -> None:
    from rpt_torchrl.vision.mae import MAEConfig
    from rpt_torchrl.vision.vit import ARCHS, POOLS

    d = MAEConfig()
    parser.add_argument("--data", nargs="+", required=True, help="dataset directories with camera images")
    parser.add_argument("--out", required=True, help="encoder file to write (and its loss curve beside it: encoder.pt -> encoder.loss.png)")
    parser.add_argument("--arch", default=d.arch, choices=list(ARCHS), help="the ViT's named architecture")
    parser.add_argument("--depth", type=int, default=d.depth,
                        help="Transformer blocks (half of vit_tiny's by default, to fit a CPU; 0: the arch's own)")
    parser.add_argument("--image-size", type=int, default=d.image_size, help="input image side in pixels")
    parser.add_argument("--patch-size", type=int, default=d.patch_size, help="ViT patch side in pixels")
    parser.add_argument("--steps", type=int, default=d.steps, help="optimizer steps")
    parser.add_argument("--batch-size", type=int, default=d.batch_size, help="frames per step")
    parser.add_argument("--lr", type=float, default=d.lr, help="peak AdamW learning rate (warmup, then cosine)")
    parser.add_argument("--seed", type=int, default=d.seed, help="seeds the initialisation, masks and sampling")
    parser.add_argument("--mask-ratio", type=float, default=d.mask_ratio, help="hidden fraction of patches")
    parser.add_argument("--no-norm-pix-loss", action="store_true",
                        help="reconstruct absolute pixels, not per-patch normalized ones")
    parser.add_argument("--pool", default=d.pool, choices=list(POOLS),
                        help="latent stored with the encoder: mean of the patch tokens (RPT), CLS, or keypoints "
                             "(each channel's spatial soft-argmax)")
    parser.add_argument("--threads", type=int, default=d.threads,
                        help="torch CPU threads (default: torch's own; 1 is faster on a busy 2-core box)")
    parser.add_argument("--save-every", type=int, default=d.save_every,
                        help="also write the encoder every N steps (default: at the end only)")
    _device_option(parser)
    _bf16_option(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--verbose", action="store_true", help="log progress messages")
    parser.set_defaults(func=_cmd_pretrain_vision)


def _encode_options(parser: argparse.ArgumentParser) -> None:
    from rpt_torchrl.vision.encode import encode_dataset
    from rpt_torchrl.vision.vit import POOLS

    d = _keyword_defaults(encode_dataset)
    parser.add_argument("--data", required=True, help="dataset directory to encode")
    parser.add_argument("--encoder", required=True, help="ENCODER.pt (pretrain-vision output) or mvp:CHECKPOINT.pth")
    parser.add_argument("--out", required=True, help="output dataset directory")
    parser.add_argument("--pool", default=d["pool"], choices=list(POOLS),
                        help="override the encoder's pooling (default: the file's; mean for mvp:)")
    parser.add_argument("--keep-images", action="store_true", help="keep the camera images next to the latents")
    parser.add_argument("--batch-size", type=int, default=d["batch_size"],
                        help="steps per encoder call (one image per camera each)")
    _device_option(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=_cmd_encode)


def _stems_note(stems: dict | None) -> str:
    """What a fine-tuning run did not get from its pre-training: ``""`` when it got every stem."""
    if not stems or not stems["fresh"]:
        return ""
    robot = stems["embodiment"] or "a robot the pre-training never saw"
    return f"; fresh stems for {robot}: {', '.join(stems['fresh'])} (the trunk is pre-trained)"


def _training_options(parser: argparse.ArgumentParser) -> None:
    """The options ``pretrain`` and ``finetune`` share; defaults from :class:`~rpt_torchrl.train.TrainConfig`."""
    from rpt_torchrl.train.loop import LOGGERS, TrainConfig

    d = TrainConfig()
    parser.add_argument("--out", required=True, help="run directory (checkpoint.pt, summary.json, logs/, curves.png)")
    parser.add_argument("--config", nargs="*", default=[], metavar="NAME=VALUE",
                        help="architecture fields: RPTConfig's (pretrain; finetune --init scratch), e.g. "
                             "hidden_dim=128 context_length=8, or the peer's ACTConfig / DiffusionConfig "
                             "(finetune --method act|diffusion), e.g. kl_weight=1 (default: none, the defaults)")
    parser.add_argument("--epochs", type=int, default=d.epochs, help="passes over the training windows")
    parser.add_argument("--batch-size", type=int, default=d.batch_size, help="windows per step, over all processes")
    parser.add_argument("--lr", type=float, default=d.lr, help="peak AdamW learning rate")
    parser.add_argument("--weight-decay", type=float, default=d.weight_decay, help="AdamW weight decay")
    parser.add_argument("--warmup-epochs", type=float, default=None,
                        help="linear warm-up length (default: a sixth of --epochs, as the paper's 50/300)")
    parser.add_argument("--val-fraction", type=float, default=d.val_fraction, help="share of episodes held out")
    parser.add_argument("--seed", type=int, default=d.seed, help="seeds the initialisation, the split and sampling")
    parser.add_argument("--ema", type=float, default=d.ema, metavar="DECAY",
                        help="keep a moving average of the weights with this decay at most (e.g. 0.9999, Diffusion "
                             "Policy's); validation and the saved policy use it (default: none)")
    parser.add_argument("--fused-optimizer", action=argparse.BooleanOptionalAction, default=d.fused,
                        help="AdamW's fused kernel (default: where the device has it); --no-fused-optimizer is "
                             "torch's default, which trained every run before 2026-12-24 (reproduce one to the bit)")
    _bf16_option(parser)
    parser.add_argument("--logger", default=d.logger, choices=list(LOGGERS), help="where the losses are logged")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out exactly")
    parser.add_argument("--stop-after", type=int, default=None,
                        help="stop after this many steps, to resume later (default: run to the end)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    _device_option(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _pretrain_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--data", nargs="+", required=True,
                        help="encoded dataset directories (rpt-torchrl encode), of one robot or several: each robot "
                             "(meta.json's robot) gets its own state, action and camera stems on one shared trunk")
    _training_options(parser)
    parser.set_defaults(func=_cmd_pretrain)


def _finetune_options(parser: argparse.ArgumentParser) -> None:
    from rpt_torchrl.train.finetune import finetune

    d = _keyword_defaults(finetune)
    from rpt_torchrl.train.finetune import METHODS

    parser.add_argument("--data", nargs="+", required=True, help="encoded demonstration datasets")
    parser.add_argument("--method", default=d["method"], choices=list(METHODS),
                        help="rpt: RPT's chunk actor (pre-trained with --init RUN, or scratch); act / diffusion: "
                             "TorchRL's ACT or diffusion policy on the same latents, state and chunk")
    parser.add_argument("--init", default=None,
                        help="a pre-training run directory, or 'scratch' (required for --method rpt; "
                             "act and diffusion train from scratch)")
    parser.add_argument("--trainable", default=d["trainable"],
                        help="all (full), head (linear probe) or K (last K blocks)")
    parser.add_argument("--episodes", type=int, default=d["episodes"],
                        help="use the first N demonstrations (default: all)")
    parser.add_argument("--mask-past", nargs="*", default=list(d["mask_past"]), metavar="MODALITY",
                        help="modalities hidden behind their mask token at the past context steps, e.g. 'action' "
                             "against copycat extrapolation (default: none, as RPT)")
    _training_options(parser)
    parser.set_defaults(func=_cmd_finetune)


def _evaluate_options(parser: argparse.ArgumentParser) -> None:
    from rpt_torchrl.evaluate import EXPLORATIONS, evaluate

    d = _keyword_defaults(evaluate)
    parser.add_argument("--policy", required=True, help="a fine-tuning (or rl-finetune) run directory")
    parser.add_argument("--task", required=True, choices=_env_task_names(), help="the task to run")
    parser.add_argument("--episodes", type=int, default=d["episodes"], help="evaluation episodes")
    parser.add_argument("--seed", type=int, default=d["seed"], help="base seed; episode i is seeded SEED + i")
    parser.add_argument("--out", required=True,
                        help="directory for results.json, the videos and episodes/ (every finished episode: a rerun "
                             "into it resumes, a larger --episodes runs only the new layouts)")
    parser.add_argument("--workers", type=int, default=d["workers"], help="ParallelEnv processes")
    parser.add_argument("--replan-interval", type=int, default=d["replan_interval"],
                        help="actions executed per chunk (default: all)")
    parser.add_argument("--temporal-ensemble", type=float, default=d["temporal_ensemble"], metavar="DECAY",
                        help="query every step and ensemble overlapping chunks (ACT's m, e.g. 0.01; "
                             "default: execute each chunk open loop)")
    parser.add_argument("--video", type=int, default=d["video"], help="episodes to save as GIFs, successes first")
    parser.add_argument("--exploration", default=d["exploration"], choices=list(EXPLORATIONS),
                        help="TorchRL interaction type of the rollouts: random (the diffusion policy samples, "
                             "noise seeded per episode and step) or deterministic (its chain starts from zeros); "
                             "RPT and ACT are the same either way (default: the policy's own: random for the "
                             "diffusion policy, deterministic otherwise)")
    parser.add_argument("--encoder", default=d["encoder"],
                        help="the encoder file, if it moved since encoding (default: the recorded one)")
    parser.add_argument("--threads", type=int, default=0,
                        help="torch threads of the policy process (0: torch's default)")
    _device_option(parser)
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.set_defaults(func=_cmd_evaluate)


_RL_FIELDS = ("frames_per_batch", "workers", "ppo_epochs", "minibatch_size", "lr", "gamma", "lmbda", "clip_epsilon",
              "entropy_coeff", "critic_coeff", "grad_clip", "critic_warmup", "bound", "hold", "init_scale",
              "decay", "max_steps", "advantage", "group_size", "seed")
"""The :class:`~rpt_torchrl.agents.rl_finetune.RLConfig` fields ``rl-finetune`` sets by their own names."""


def _rl_finetune_options(parser: argparse.ArgumentParser) -> None:
    from rpt_torchrl.agents.rl_finetune import ADVANTAGES, RLConfig

    d = _field_defaults(RLConfig)
    parser.add_argument("--policy", required=True,
                        help="a behaviour-cloning run (`rpt-torchrl finetune --method rpt`: RPT or scratch)")
    parser.add_argument("--task", required=True, choices=_env_task_names(), help="the task to train on")
    parser.add_argument("--out", required=True, help="the RL run directory (rerun with --resume to continue)")
    parser.add_argument("--steps", type=int, default=d["total_frames"], help="env steps to train for, all workers")
    helps = {"frames_per_batch": "env steps collected per PPO iteration, all workers",
             "workers": "ParallelEnv processes, each with its own frozen encoder and actor",
             "ppo_epochs": "passes over an iteration's steps", "minibatch_size": "steps per optimizer step",
             "lr": "Adam's learning rate", "gamma": "discount", "lmbda": "GAE's lambda",
             "clip_epsilon": "PPO's ratio clip", "entropy_coeff": "entropy bonus (0: none)",
             "critic_coeff": "value-loss weight", "grad_clip": "gradient-norm clip",
             "critic_warmup": "first iterations that train the critic alone (default: 1 with gae, 0 with group)",
             "advantage": "gae: a critic's GAE; group: GRPO's group-relative success, group-size episodes a layout",
             "group_size": "episodes per layout with --advantage group",
             "bound": "largest correction per action dimension, in demonstration standard deviations",
             "hold": "steps each sampled correction is held for (temporally correlated exploration; 1: none)",
             "init_scale": "initial standard deviation of the correction (before its tanh)",
             "decay": "the behaviour-cloned actor's temporal-ensemble exponent (ACT's m)",
             "max_steps": "episode length (default: the task's)", "seed": "seeds the networks and the sampling"}
    for name in _RL_FIELDS:
        kind = type(d[name]) if d[name] is not None else int
        choices = ADVANTAGES if name == "advantage" else None
        parser.add_argument("--" + name.replace("_", "-"), type=kind, default=d[name], choices=choices,
                            help=helps[name])
    parser.add_argument("--hidden", type=int, nargs="+", default=list(d["hidden"]),
                        help="hidden widths of the residual and value MLPs")
    parser.add_argument("--encoder", default=None,
                        help="the encoder file, if it moved since encoding (default: the recorded one)")
    parser.add_argument("--resume", action="store_true", help="continue the run in --out")
    parser.add_argument("--stop-after", type=int, default=None, help="stop (checkpointed) after N iterations")
    parser.add_argument("--threads", type=int, default=0, help="torch threads of the learner process (0: default)")
    parser.add_argument("--quiet", action="store_true", help="no line per iteration")
    parser.set_defaults(func=_cmd_rl_finetune)


SUBCOMMANDS: tuple[tuple[str, str, Callable[[argparse.ArgumentParser], None]], ...] = (
    ("render", "run one scripted episode and save a contact sheet of the cameras", _render_options),
    ("collect", "collect scripted-expert (or a fine-tuned policy's) trajectories into a dataset directory",
     _collect_options),
    ("import", "import a LeRobot dataset from disk (v2.1 or v3.0; --recipe berkeley_rpt for the paper's data) "
               "as a dataset directory", _import_options),
    ("export", "write a dataset directory as a LeRobot v3.0 dataset (parquet, an mp4 per camera, meta)",
     _export_options),
    ("pipeline", "the whole method: collect, vision, encode, pre-train, fine-tune each arm (--arms), evaluate, "
                 "report", _pipeline_options),
    ("pretrain-vision", "in-domain MAE pre-training of a ViT encoder on dataset frames", _pretrain_vision_options),
    ("encode", "write a copy of a dataset with frozen-encoder latents instead of pixels", _encode_options),
    ("pretrain", "masked sensorimotor pre-training on encoded datasets (under torchrun: DistributedDataParallel)",
     _pretrain_options),
    ("finetune", "behaviour cloning of a chunk actor: RPT (pre-trained or scratch), or TorchRL's ACT or "
                 "diffusion policy", _finetune_options),
    ("evaluate", "success rate of a fine-tuned actor over seeded episodes", _evaluate_options),
    ("rl-finetune", "online RL fine-tuning of a behaviour-cloned actor: PPO on a bounded residual policy",
     _rl_finetune_options),
)
"""``(name, help, add_options)`` of each subcommand, in the order ``--help`` lists them."""


def build_parser() -> argparse.ArgumentParser:
    """The ``rpt-torchrl`` parser; each subcommand declares its options when it is used.

    Examples:
        >>> build_parser().parse_args(["pretrain", "--data", "encoded/pick", "--out", "runs/pre"]).epochs
        30
    """
    parser = argparse.ArgumentParser(prog="rpt-torchrl", description=DESCRIPTION, formatter_class=_HelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Subcommand)
    for name, text, add_options in SUBCOMMANDS:
        sub.add_parser(name, help=text, description=text[0].upper() + text[1:] + ".", add_options=add_options)
    return parser


HIDDEN_WARNINGS: tuple[tuple[type[Warning], str], ...] = (
    # TorchRL 0.15 announces a new default for collectors that sync policy weights to their
    # workers; the scripted expert has none to sync. Passing the scheme explicitly in
    # data/collection.py silences it but, with torchrl 0.15, leaves the process hanging at exit.
    (FutureWarning, r"SharedMemWeightSyncScheme was created without `atomic`"),
)
"""``(category, message regex)`` of the library warnings the command line does not print (a
program importing the library still sees them)."""


def main(argv: list[str] | None = None) -> int:
    """Runs one ``rpt-torchrl`` command; returns its exit code.

    A bad input (a ``ValueError``: ``DatasetError``, ``CheckpointError``,
    ``SettingsMismatchError``, ...) or a missing optional extra (``MissingExtraError``) prints one
    line and returns 2; any other exception is a bug
    and propagates with its traceback. The :data:`HIDDEN_WARNINGS` are not printed while it runs.
    """
    with warnings.catch_warnings():
        for category, message in HIDDEN_WARNINGS:
            warnings.filterwarnings("ignore", message=message, category=category)
        args = build_parser().parse_args(argv)
        try:
            return args.func(args)
        except (DatasetError, CheckpointError, SettingsMismatchError, MissingExtraError, ValueError) as err:
            print(f"rpt-torchrl {args.command}: error: {err}", file=sys.stderr)
            return 2


if __name__ == "__main__":
    sys.exit(main())
