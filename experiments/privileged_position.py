"""Is perception the limit? Behaviour cloning with the target's true position in place of one camera.

A diagnostic, not a method: the ``--base`` pipeline run's fine-tuning is repeated, identically
(trunk, epochs scaled to equal gradient steps for fewer ``--demos``, execution), except that one
camera's latent slot (``--camera``, default the least used, ``right``) holds the task target's
true position (``("privileged", "object_pos")`` of the target, standardized, repeated to the
latent width) at every step, in training and in evaluation. ``--inits rpt`` also pre-trains, as
the base run did, on its pre-training datasets privileged the same way. If these actors succeed
where the vision-only one fails, the frozen latents, not the control or the amount of data, are
what is missing.

    python experiments/privileged_position.py --base runs/small --task pick --demos 25 50 100 --inits rpt scratch
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import sys

import torch
from tensordict import TensorDict, TensorDictBase

sys.path.insert(0, str(pathlib.Path(__file__).parent))

import grid  # noqa: E402

from rpt_torchrl.keys import CAMERAS, EPISODE_KEY, LATENT_KEY  # noqa: E402

POSITION_KEY, TARGET_KEY = ("privileged", "object_pos"), ("privileged", "target")


def target_position(td: TensorDictBase) -> torch.Tensor:
    """The target object's xyz ``[*B, 3]`` from the privileged poses ``[*B, K, 3]`` and index ``[*B, 1]``."""
    positions, target = td.get(POSITION_KEY), td.get(TARGET_KEY).long()
    return torch.gather(positions, -2, target[..., None].expand(*target.shape[:-1], 1, 3)).squeeze(-2)


def position_latent(position: torch.Tensor, statistics: torch.Tensor, width: int) -> torch.Tensor:
    """The standardized position repeated to ``width`` dims (``width`` must be a multiple of 3)."""
    if width % 3:
        raise ValueError(f"the latent width {width} is not a multiple of 3: the position cannot tile it.")
    return ((position - statistics[0]) / statistics[1]).repeat_interleave(width // 3, -1)


def privileged_dataset(raw: pathlib.Path, encoded: pathlib.Path, out: pathlib.Path, *, camera: int,
                       statistics: torch.Tensor | None = None) -> torch.Tensor:
    """A copy of the encoded dataset with camera ``camera``'s latents replaced; returns the position statistics
    (computed here unless given: one standardization for every dataset of the experiment)."""
    from rpt_torchrl.data import read_meta

    raw_meta, enc_meta = read_meta(raw), read_meta(encoded)
    raw_td = TensorDict.load_memmap(raw / raw_meta["data_dir"])
    position = target_position(raw_td.select(POSITION_KEY, TARGET_KEY).to_tensordict())
    if statistics is None:
        statistics = torch.stack([position.mean(0), position.std(0).clamp_min(1e-6)])
    tmp = out.with_name(out.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(encoded, tmp)
    td = TensorDict.load_memmap(tmp / enc_meta["data_dir"])
    if not torch.equal(td.get(EPISODE_KEY), raw_td.get(EPISODE_KEY)):
        raise ValueError(f"{encoded} is not row-aligned with {raw}: encode the dataset again.")
    latents = td.get(LATENT_KEY).clone()
    latents[:, camera] = position_latent(position, statistics, latents.shape[-1])
    td.get(LATENT_KEY).copy_(latents)
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)  # whole or not at all
    return statistics


def privileged_vision(camera: int, statistics: torch.Tensor):
    """``LatentVisionTransform`` whose output has camera ``camera``'s latent replaced as in training."""
    from rpt_torchrl.vision import LatentVisionTransform

    class PrivilegedPositionVision(LatentVisionTransform):
        def _write(self, td: TensorDictBase) -> TensorDictBase:
            latents = td.get(LATENT_KEY).clone()
            latents[..., camera, :] = position_latent(target_position(td), statistics, latents.shape[-1])
            return td.set(LATENT_KEY, latents)

        def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
            return self._write(super()._call(next_tensordict))

        def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
            return self._write(super()._step(tensordict, next_tensordict))  # Compose steps its parts, not _call

        def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
            return self._write(super()._reset(tensordict, tensordict_reset))

    return PrivilegedPositionVision


def evaluate_point(args) -> None:
    """The evaluation step of one point: ``rpt-torchrl evaluate`` with the privileged camera slot."""
    import rpt_torchrl.vision as vision

    torch.set_num_threads(1)
    statistics = torch.load(pathlib.Path(args.evaluate_run).parent.parent / "position_statistics.pt")
    vision.LatentVisionTransform = privileged_vision(CAMERAS.index(args.camera), statistics)
    from rpt_torchrl.evaluate import evaluate

    # SerialEnv: the patched transform exists in this process only
    evaluate(pathlib.Path(args.evaluate_run) / "finetune", task=args.task, episodes=args.eval_episodes,
             out=pathlib.Path(args.evaluate_run) / "eval", temporal_ensemble=args.temporal_ensemble or None,
             parallel=False, progress=False, video=2)


def main() -> None:
    parser = grid.experiment_parser(__doc__, name="privileged_position")
    parser.add_argument("--camera", default="right", choices=CAMERAS, help="the camera slot that carries the position")
    parser.add_argument("--demos", type=int, nargs="+", default=None,
                        help="fine-tuning demos per point (default: the base run's)")
    parser.add_argument("--inits", nargs="+", default=["scratch"], choices=["rpt", "scratch"],
                        help="rpt: pre-train on the base run's pre-training data, privileged the same way")
    parser.add_argument("--evaluate-run", default=None, help=argparse.SUPPRESS)  # one point's evaluation step
    args = parser.parse_args()
    paths = grid.resolve_defaults(args)
    if args.evaluate_run:
        return evaluate_point(args)
    work, results = pathlib.Path(args.work) / args.task, pathlib.Path(args.results) / args.task
    camera = CAMERAS.index(args.camera)
    from rpt_torchrl.train.checkpoint import load_checkpoint

    base = load_checkpoint(paths["base"] / "finetune_scratch", kind="finetune")
    demos = args.demos or [len(base["demos"]["train"])]
    encoded = work / "encoded"
    pretrain_names = [pathlib.Path(d).name for d in grid.pretrain_data(paths["pretrain"])] if "rpt" in args.inits else []
    if not (args.dry_run or args.report_only):
        statistics_file = work / "position_statistics.pt"
        if not statistics_file.exists():  # the task's standardization, applied to every dataset
            work.mkdir(parents=True, exist_ok=True)
            statistics = privileged_dataset(paths["data"] / args.task, paths["encoded"] / args.task,
                                            encoded / args.task, camera=camera)
            torch.save(statistics, statistics_file)
        statistics = torch.load(statistics_file)
        for name in pretrain_names:
            if not (encoded / name / "meta.json").exists():
                privileged_dataset(paths["data"] / name, paths["encoded"] / name, encoded / name, camera=camera,
                                   statistics=statistics)
    jobs, keys = [], []
    pre_steps = []
    if "rpt" in args.inits:
        base_pretrain = json.loads((paths["pretrain"] / "summary.json").read_text())
        config = grid.pretrain_overrides(paths["pretrain"])
        pre_steps = [grid.pretrain_step(data=[encoded / n for n in pretrain_names], run=work / "pretrain",
                                        epochs=base_pretrain["epochs"], config=config)]
    for n in demos:
        for init in args.inits:
            run = work / "points" / f"{init}_{n}"
            # --epochs is the base run's count at its own demos: every point gets its gradient steps
            epochs = grid.scaled_epochs(args.epochs, n, max(len(base["demos"]["train"]), *demos))
            fine = grid.finetune_steps(data=[encoded / args.task], init=work / "pretrain" if init == "rpt" else "scratch",
                                       run=run, task=args.task, episodes=n, epochs=epochs,
                                       eval_episodes=args.eval_episodes, **grid.policy_settings(args),
                                       config=grid.trunk_overrides(paths["pretrain"]) if init == "scratch" else ())[0]
            evaluate = [sys.executable, str(pathlib.Path(__file__).resolve()), "--base", str(paths["base"]),
                        "--task", args.task, "--camera", args.camera, "--eval-episodes", str(args.eval_episodes),
                        "--temporal-ensemble", str(args.temporal_ensemble or 0), "--evaluate-run", str(run)]
            steps = [fine, grid.Step(evaluate, run / "eval" / "results.json")]
            jobs.append(grid.Job(f"{init}_{n}", steps))
            keys.append((init, n, run))
    prep = [grid.Job("pretrain", pre_steps)] if pre_steps else []
    # the scratch points train beside the shared pre-training; the rpt points start after it
    pending = pre_steps and not all(step.finished() for step in pre_steps)
    later = [job for job, (init, _, _) in zip(jobs, keys) if init == "rpt"] if pending else []
    for phase in ([*prep, *(job for job in jobs if job not in later)], later):
        grid.run_jobs(phase, parallel=args.parallel, log_dir=work / "logs", dry_run=args.dry_run,
                      report_only=args.report_only)
    if args.dry_run:
        return
    points = [(grid.Job("vision only", []), grid.point(paths["base"], eval_dir="eval_scratch", finetune_dir="finetune_scratch",
                                                       actor="scratch, vision only", demos=len(base["demos"]["train"])))]
    points += [(job, grid.point(run, actor=f"{init}, true position in `{args.camera}`", demos=n))
               for job, (init, n, run) in zip(jobs, keys)]
    grid.write_results(results, title=f"Behaviour cloning with the target's true position ({args.task})",
                       points=points, columns=["actor", "demos"], argv=sys.argv, prep=prep,
                       notes="Every actor: the base run's trunk, epochs (scaled to equal steps for fewer demos) and "
                             "execution; all but the first read the target's standardized xyz in one camera's "
                             "latent slot, in training (pre-training too, for rpt) and in evaluation.")
    print((results / "table.md").read_text())


if __name__ == "__main__":
    sys.exit(grid.run_script(main))
