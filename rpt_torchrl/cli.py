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
        noise=ExpertNoise() if args.no_noise else DEFAULT_NOISE,
    )
    command = "rpt-torchrl " + " ".join(shlex.quote(a) for a in sys.argv[1:]) if args.record_command else None
    meta = collect(config, args.out, command=command, progress=not args.quiet)
    print(
        f"{args.out}: {meta['num_episodes']} episodes, {meta['num_steps']} steps of {meta['task']} "
        f"(expert success {meta['success_rate']:.0%} over {meta['num_attempts']} attempts)"
    )
    return 0


def _cmd_pipeline(args: argparse.Namespace) -> int:
    # The full RPT pipeline lands stage by stage (collect -> encode -> pre-train -> fine-tune
    # -> evaluate). Today it runs the stages that exist: a small dataset per task, and a
    # contact sheet of one rendered expert episode per task.
    import pathlib

    from rpt_torchrl.data import CollectConfig, collect

    out = pathlib.Path(args.out)
    for task in ("pick", "bin_pick", "stack", "destack"):
        config = CollectConfig(task, args.episodes, image_size=args.image_size, seed=args.seed)
        meta = collect(config, out / "data" / task, command=f"rpt-torchrl pipeline --out {out}", progress=not args.quiet)
        print(f"{task}: {meta['num_episodes']} episodes, {meta['num_steps']} steps -> {out / 'data' / task}")
        ns = argparse.Namespace(
            task=task, out=out / "frames" / f"{task}.png", seed=args.seed, image_size=args.image_size,
            cameras=("hand", "left", "right"), columns=8, noise=True,
        )
        _cmd_render(ns)
    return 0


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
    col.add_argument("--quiet", action="store_true", help="no progress bar")
    col.set_defaults(func=_cmd_collect, record_command=True)

    pipeline = sub.add_parser("pipeline", help="the whole pipeline at a small default size")
    pipeline.add_argument("--out", default="runs/pipeline")
    pipeline.add_argument("--seed", type=int, default=0)
    pipeline.add_argument("--image-size", type=int, default=64)
    pipeline.add_argument("--episodes", type=int, default=4, help="episodes collected per task")
    pipeline.add_argument("--quiet", action="store_true", help="no progress bars")
    pipeline.set_defaults(func=_cmd_pipeline)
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
