"""The ``rpt-torchrl`` command: one subcommand per stage of the pipeline."""

from __future__ import annotations

import argparse
import sys
import time


def _cameras(text: str) -> tuple[str, ...]:
    return tuple(c.strip() for c in text.split(",") if c.strip())


def _cmd_render(args: argparse.Namespace) -> int:
    from rpt_torchrl.envs import make_env
    from rpt_torchrl.expert import DEFAULT_NOISE, ExpertNoise, ScriptedExpert
    from rpt_torchrl.keys import image_key
    from rpt_torchrl.viz import contact_sheet, save_png

    env = make_env(args.task, cameras=args.cameras, image_size=args.image_size, seed=args.seed)
    expert = ScriptedExpert(args.task, noise=DEFAULT_NOISE if args.noise else ExpertNoise(), seed=args.seed)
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
    from rpt_torchrl.expert import DEFAULT_NOISE, ExpertNoise

    config = CollectConfig(
        task=args.task,
        episodes=args.episodes,
        workers=args.workers,
        image_size=args.image_size,
        cameras=args.cameras,
        seed=args.seed,
        keep_failures=args.keep_failures,
        from_pixels=bool(args.cameras),
        noise=ExpertNoise() if args.no_noise else DEFAULT_NOISE.scaled(args.noise_scale),
    )
    command = "rpt-torchrl " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if args.record_command else None
    meta = collect(config, args.out, command=command, progress=not args.quiet)
    print(
        f"{args.out}: {meta['num_episodes']} episodes, {meta['num_steps']} steps of {meta['task']} "
        f"(expert success {meta['success_rate']:.0%} over {meta['num_attempts']} attempts)"
    )
    return 0


def _cmd_pipeline(args: argparse.Namespace) -> int:
    from rpt_torchrl.pipeline import run_pipeline

    report = run_pipeline(args.out, preset=args.preset, task=args.task, encoder=args.encoder, seed=args.seed,
                          progress=not args.quiet, echo=print)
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
    result = pretrain_mae(args.data, args.out, config, progress=not args.quiet)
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
                          keep_images=args.keep_images, progress=not args.quiet)
    enc = meta["encoder"]
    print(
        f"{args.out}: {meta['num_steps']} steps encoded by {enc['name']} ({enc['pool']} pool, "
        f"{len(enc['cameras'])} cameras x {meta['latent_dim']} dims, sha256 {enc['sha256'][:12]})"
    )
    return 0


def _add_vision_commands(sub) -> None:
    from rpt_torchrl.vision.mae import MAEConfig
    from rpt_torchrl.vision.vit import POOLS

    d = MAEConfig()
    pre = sub.add_parser("pretrain-vision", help="in-domain MAE pre-training of a ViT encoder on dataset frames")
    pre.add_argument("--data", nargs="+", required=True, help="dataset directories with camera images")
    pre.add_argument("--out", required=True, help="encoder file to write (and OUT.loss.png beside it)")
    pre.add_argument("--arch", default=d.arch, choices=["vit_tiny", "vit_small", "vit_base", "vit_large"])
    pre.add_argument("--depth", type=int, default=d.depth,
                     help=f"Transformer blocks (default {d.depth}, half of vit_tiny, to fit a CPU; 0: the arch's own)")
    pre.add_argument("--image-size", type=int, default=d.image_size)
    pre.add_argument("--patch-size", type=int, default=d.patch_size)
    pre.add_argument("--steps", type=int, default=d.steps)
    pre.add_argument("--batch-size", type=int, default=d.batch_size)
    pre.add_argument("--lr", type=float, default=d.lr, help="peak AdamW learning rate (warmup, then cosine)")
    pre.add_argument("--seed", type=int, default=d.seed)
    pre.add_argument("--mask-ratio", type=float, default=d.mask_ratio, help="hidden fraction of patches")
    pre.add_argument("--no-norm-pix-loss", action="store_true",
                     help="reconstruct absolute pixels, not per-patch normalized ones")
    pre.add_argument("--pool", default=d.pool, choices=list(POOLS),
                     help="latent stored with the encoder: mean of the patch tokens (RPT), CLS, or keypoints "
                          "(each channel's spatial soft-argmax)")
    pre.add_argument("--threads", type=int, default=None, help="torch CPU threads (1 is faster on a busy 2-core box)")
    pre.add_argument("--save-every", type=int, default=None, help="also write the encoder every N steps")
    pre.add_argument("--quiet", action="store_true", help="no progress bar")
    pre.add_argument("--verbose", action="store_true", help="log progress messages")
    pre.set_defaults(func=_cmd_pretrain_vision)

    enc = sub.add_parser("encode", help="write a copy of a dataset with frozen-encoder latents instead of pixels")
    enc.add_argument("--data", required=True, help="dataset directory to encode")
    enc.add_argument("--encoder", required=True, help="ENCODER.pt (pretrain-vision output) or mvp:CHECKPOINT.pth")
    enc.add_argument("--out", required=True, help="output dataset directory")
    enc.add_argument("--pool", default=None, choices=list(POOLS),
                     help="override the encoder's pooling (default: the file's; mean for mvp:)")
    enc.add_argument("--keep-images", action="store_true", help="keep the camera images next to the latents")
    enc.add_argument("--batch-size", type=int, default=256, help="steps per encoder call (one image per camera each)")
    enc.add_argument("--quiet", action="store_true", help="no progress bar")
    enc.set_defaults(func=_cmd_encode)


def _train_config(args: argparse.Namespace):
    from rpt_torchrl.train import TrainConfig

    return TrainConfig(
        epochs=args.epochs, batch_size=args.batch_size, lr=args.lr, weight_decay=args.weight_decay,
        warmup_epochs=args.epochs / 6 if args.warmup_epochs is None else args.warmup_epochs,
        val_fraction=args.val_fraction, seed=args.seed, bf16=args.bf16,
        logger=args.logger,
    )


def _cmd_pretrain(args: argparse.Namespace) -> int:
    from rpt_torchrl.models import RPTConfig, parse_overrides
    from rpt_torchrl.train import pretrain
    from rpt_torchrl.train.distributed import init_distributed

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    info = init_distributed()
    summary = pretrain(args.data, args.out, model_config=RPTConfig(**parse_overrides(args.config)),
                       train_config=_train_config(args), resume=args.resume, stop_after=args.stop_after,
                       progress=not args.quiet, dist_info=info)
    if info.is_main:
        val = summary["validation"] or {}
        figures = (f"; validation masked loss {val['masked_loss']:.4f} vs {val['mean_baseline']:.4f} predicting the mean"
                   if val else "")
        state = "finished" if summary["finished"] else "stopped (resume with --resume)"
        print(f"{args.out}: pre-training {state} at step {summary['step']}/{summary['total_steps']} in "
              f"{summary['elapsed_s']:.0f} s, train loss {summary['final_train_loss']:.4f}{figures}")
    return 0


def _cmd_finetune(args: argparse.Namespace) -> int:
    from rpt_torchrl.models import RPTConfig, parse_overrides, parse_trainable
    from rpt_torchrl.train.finetune import SCRATCH, finetune

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    overrides = parse_overrides(args.config)
    if args.init != SCRATCH and overrides:
        raise ValueError("--config sets the architecture of --init scratch only; a pre-trained run brings its own.")
    summary = finetune(args.data, args.out, init=args.init, trainable=parse_trainable(args.trainable),
                       episodes=args.episodes, mask_past=tuple(args.mask_past),
                       model_config=RPTConfig(**overrides) if args.init == SCRATCH else None,
                       train_config=_train_config(args), resume=args.resume, stop_after=args.stop_after,
                       progress=not args.quiet)
    val = summary["validation"]
    state = "finished" if summary["finished"] else "stopped (resume with --resume)"
    print(f"{args.out}: fine-tuning ({summary['init']}, trainable={summary['trainable']}: "
          f"{summary['trainable_parameters']} parameters) on {summary['train_episodes']} demos {state} at step "
          f"{summary['step']}/{summary['total_steps']} in {summary['elapsed_s']:.0f} s, train BC loss "
          f"{summary['final_train_loss']:.4f}" + (f", validation {val['bc_loss']:.4f}" if val else ""))
    return 0


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from rpt_torchrl.evaluate import evaluate

    if args.threads:
        import torch

        torch.set_num_threads(args.threads)
    result = evaluate(args.policy, task=args.task, episodes=args.episodes, seed=args.seed, out=args.out,
                      workers=args.workers, replan_interval=args.replan_interval,
                      temporal_ensemble=args.temporal_ensemble, video=args.video, encoder=args.encoder,
                      progress=not args.quiet)
    low, high = result["ci95"]
    print(f"{args.task}: success {result['successes']}/{result['episodes']} = {result['success_rate']:.1%} "
          f"(95% CI {low:.1%}-{high:.1%}), seeds {result['seeds'][0]}..{result['seeds'][1]}, "
          f"{result['elapsed_s']:.0f} s -> {args.out}/results.json")
    return 0


def _add_training_arguments(parser: argparse.ArgumentParser, *, epochs: int, batch_size: int) -> None:
    parser.add_argument("--out", required=True, help="run directory (checkpoint.pt, summary.json, logs/, curves.png)")
    parser.add_argument("--config", nargs="*", default=[], metavar="NAME=VALUE",
                        help="RPTConfig fields, e.g. hidden_dim=128 context_length=8 masking=timestep")
    parser.add_argument("--epochs", type=int, default=epochs)
    parser.add_argument("--batch-size", type=int, default=batch_size, help="windows per step, over all processes")
    parser.add_argument("--lr", type=float, default=4e-4)
    parser.add_argument("--weight-decay", type=float, default=0.01)
    parser.add_argument("--warmup-epochs", type=float, default=None, help="default: a sixth of --epochs (paper: 50/300)")
    parser.add_argument("--val-fraction", type=float, default=0.1, help="share of episodes held out")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--bf16", action="store_true", help="bfloat16 autocast")
    parser.add_argument("--logger", default="csv", choices=["csv", "tensorboard", "wandb", "none"])
    parser.add_argument("--resume", action="store_true", help="continue the run in --out exactly")
    parser.add_argument("--stop-after", type=int, default=None, help="stop after this many steps (resume later)")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def _add_training_commands(sub) -> None:
    pre = sub.add_parser("pretrain", help="masked sensorimotor pre-training on encoded datasets "
                                          "(under torchrun: DistributedDataParallel)")
    pre.add_argument("--data", nargs="+", required=True, help="encoded dataset directories (rpt-torchrl encode)")
    _add_training_arguments(pre, epochs=30, batch_size=64)
    pre.set_defaults(func=_cmd_pretrain)

    fine = sub.add_parser("finetune", help="behaviour cloning of an action-chunk actor (RPT or from scratch)")
    fine.add_argument("--data", nargs="+", required=True, help="encoded demonstration datasets")
    fine.add_argument("--init", required=True, help="a pre-training run directory, or 'scratch'")
    fine.add_argument("--trainable", default="all", help="all (full), head (linear probe) or K (last K blocks)")
    fine.add_argument("--episodes", type=int, default=None, help="use the first N demonstrations")
    fine.add_argument("--mask-past", nargs="*", default=[], metavar="MODALITY",
                      help="modalities hidden behind their mask token at the past context steps, e.g. 'action' "
                           "against copycat extrapolation (default: none, as RPT)")
    _add_training_arguments(fine, epochs=30, batch_size=64)
    fine.set_defaults(func=_cmd_finetune)

    ev = sub.add_parser("evaluate", help="success rate of a fine-tuned actor over seeded episodes")
    ev.add_argument("--policy", required=True, help="a fine-tuning run directory")
    ev.add_argument("--task", required=True, choices=["pick", "bin_pick", "stack", "destack"])
    ev.add_argument("--episodes", type=int, default=50)
    ev.add_argument("--seed", type=int, default=1_000_000, help="base seed; episode i is seeded SEED + i")
    ev.add_argument("--out", required=True)
    ev.add_argument("--workers", type=int, default=2, help="ParallelEnv processes")
    ev.add_argument("--replan-interval", type=int, default=None, help="actions executed per chunk (default: all)")
    ev.add_argument("--temporal-ensemble", type=float, default=None, metavar="DECAY",
                    help="query every step and ensemble overlapping chunks (ACT's m, e.g. 0.01)")
    ev.add_argument("--video", type=int, default=0, help="episodes to save as GIFs")
    ev.add_argument("--encoder", default=None, help="the encoder file, if it moved since encoding")
    ev.add_argument("--threads", type=int, default=0, help="torch threads of the policy process (0: torch's default)")
    ev.add_argument("--quiet", action="store_true")
    ev.set_defaults(func=_cmd_evaluate)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rpt-torchrl", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)

    render = sub.add_parser("render", help="run one scripted episode and save a contact sheet of the cameras")
    render.add_argument("--task", required=True, choices=["pick", "bin_pick", "stack", "destack"])
    render.add_argument("--out", required=True, help="PNG file to write")
    render.add_argument("--seed", type=int, default=0)
    render.add_argument("--image-size", type=int, default=128)
    render.add_argument("--cameras", type=_cameras, default=("hand", "left", "right"))
    render.add_argument("--columns", type=int, default=8, help="time steps shown per camera")
    render.add_argument("--noise", action="store_true", help="use the expert's default diversity noise")
    render.set_defaults(func=_cmd_render)

    col = sub.add_parser("collect", help="collect scripted-expert trajectories into a dataset directory")
    col.add_argument("--task", required=True, choices=["pick", "bin_pick", "stack", "destack"])
    col.add_argument("--episodes", type=int, required=True, help="episodes to store")
    col.add_argument("--out", required=True, help="dataset directory (rerun to resume or append)")
    col.add_argument("--workers", type=int, default=1, help="environment processes")
    col.add_argument("--image-size", type=int, default=128)
    col.add_argument("--seed", type=int, default=0)
    col.add_argument("--keep-failures", action="store_true", help="store failed episodes too")
    col.add_argument("--cameras", type=_cameras, default=("hand", "left", "right"),
                     help="comma-separated; an empty string records state only")
    col.add_argument("--no-noise", action="store_true", help="expert without diversity noise")
    col.add_argument("--noise-scale", type=float, default=1.0,
                     help="multiply the expert's pose noise (5 mm / 5 deg); 4 gives many failed grasps")
    col.add_argument("--quiet", action="store_true", help="no progress bar")
    col.set_defaults(func=_cmd_collect, record_command=True)

    pipeline = sub.add_parser("pipeline", help="the whole method: collect, vision, encode, pre-train, "
                                                 "fine-tune RPT and scratch, evaluate, report")
    pipeline.add_argument("--out", default="runs/pipeline")
    pipeline.add_argument("--preset", default="tiny", choices=["tiny", "small", "full"],
                          help="tiny: wiring check in minutes; small: learns on 2 CPU cores in under 45 minutes; full: GPU")
    pipeline.add_argument("--task", default="pick", choices=["pick", "bin_pick", "stack", "destack"],
                          help="fine-tuning and evaluation task")
    pipeline.add_argument("--encoder", default=None, help="mvp:PATH to use an MVP checkpoint instead of in-domain MAE")
    pipeline.add_argument("--seed", type=int, default=0)
    pipeline.add_argument("--quiet", action="store_true", help="no progress bars")
    pipeline.set_defaults(func=_cmd_pipeline)

    _add_vision_commands(sub)
    _add_training_commands(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except (ValueError, KeyError) as err:
        print(f"rpt-torchrl {args.command}: error: {err}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
