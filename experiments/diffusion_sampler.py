"""Issue 18: which reverse chain the diffusion arm samples with, scored on held-out BC loss.

A fine-tuned diffusion run (``rpt-torchrl finetune --method diffusion``) is scored on its own
held-out demonstrations (the BC loss every arm reports: standardized squared error of the chunk
it executes) under each sampler, on the same trained weights: TorchRL's ``DiffusionActor``
chain (``sampler="ddpm"``, every step, no clipping) and ours (``"ddim"``,
:func:`rpt_torchrl.peers.diffusion.reverse_chain`: DDPM's posterior steps or DDIM's fewer
steps, the clean estimate clipped or not). Each is scored from the prior mean (the chain
started at zeros without noise: TorchRL's ``DETERMINISTIC`` interaction type, what
``rpt-torchrl evaluate`` executes by default and its losses score) and sampled (``RANDOM``);
the mean of 8 samples shows how much of a sample's loss is its spread rather than its bias.
Each row also gives the time per chunk at batch 1 (one thread), what a closed-loop step pays.

    python experiments/diffusion_sampler.py --run runs/experiments/peer_search/pick/diffusion/defaults/finetune \\
        --data runs/small/encoded/pick
"""

from __future__ import annotations

import argparse
import dataclasses
import pathlib
import shlex
import sys
import time
import types

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType

SAMPLERS = [
    # (name, DiffusionConfig sampler fields)
    ("ddpm: TorchRL DiffusionActor chain, 100 steps", dict(sampler="ddpm")),
    ("ddim: 100 steps, eta 1 (DDPM posterior), no clip", dict(sampler="ddim", inference_steps=100, eta=1.0,
                                                            clip_sample=None)),
    ("ddim: 100 steps, eta 1, clip 4", dict(sampler="ddim", inference_steps=100, eta=1.0, clip_sample=4.0)),
    ("ddim: 100 steps, eta 1, clip 2", dict(sampler="ddim", inference_steps=100, eta=1.0, clip_sample=2.0)),
    ("ddim: 100 steps, eta 0, clip 4", dict(sampler="ddim", inference_steps=100, eta=0.0, clip_sample=4.0)),
    ("ddim: 10 steps, no clip", dict(sampler="ddim", inference_steps=10, eta=0.0, clip_sample=None)),
    ("ddim: 10 steps, clip 4", dict(sampler="ddim", inference_steps=10, eta=0.0, clip_sample=4.0)),
    ("ddim: 16 steps, clip 4", dict(sampler="ddim", inference_steps=16, eta=0.0, clip_sample=4.0)),
    ("ddim: 32 steps, clip 4", dict(sampler="ddim", inference_steps=32, eta=0.0, clip_sample=4.0)),
]


def use_sampler(actor, trained, fields: dict) -> None:
    """Points the actor's net at a sampler: the trained config with ``fields`` replaced, its own forward."""
    from rpt_torchrl.peers.diffusion import DiffusionChunkNet

    actor.net.forward = types.MethodType(DiffusionChunkNet.forward, actor.net)
    if "inference_steps" in fields:  # a model trained with fewer steps visits all of them
        fields = {**fields, "inference_steps": min(fields["inference_steps"], trained.num_steps)}
    actor.net.config = dataclasses.replace(trained, **fields)


def average_samples(actor, n: int) -> None:
    """Makes the actor's net return the mean of ``n`` chunks from its sampler: a sample's loss without its spread."""
    sample = actor.net.forward

    def mean_of_samples(self, latent, state):
        return torch.stack([sample(latent, state) for _ in range(n)]).mean(0)

    actor.net.forward = types.MethodType(mean_of_samples, actor.net)


def write_table(results: pathlib.Path, rows: list[dict], *, payload: dict, trained: dict, run: str,
                held_out: int, windows: int, total_windows: int) -> list[str]:
    """Writes ``table.md`` and ``table.json`` (atomically) for the rows scored so far; returns the lines."""
    from rpt_torchrl.atomic import write_json_atomic, write_text_atomic
    from rpt_torchrl.machine import machine_description

    argv = ["python", *sys.argv]
    lines = ["# Diffusion arm: reverse chain vs held-out BC loss", "", f"`{shlex.join(argv)}`", "",
             f"Machine: {machine_description()}.", "",
             f"Weights: `{run}` ({payload['step']} steps; trained with num_steps={trained['num_steps']}, "
             f"beta {trained['beta_start']}..{trained['beta_end']}, hidden_dim={trained['hidden_dim']}); "
             f"{held_out} held-out demonstrations, {windows} of their {total_windows} windows. Lower is better; "
             "noise seed 0.", "",
             "| sampler | from the prior mean (zero start) | sampled | mean of 8 samples | ms / chunk (batch 1, 1 thread) |",
             "| --- | --- | --- | --- | --- |"]
    lines += [f"| {r['sampler']} | {r['val_bc_loss_zero_start']:.4f} | {r['val_bc_loss_sampled']:.4f} | "
              f"{r['val_bc_loss_mean_of_8']:.4f} | {r['ms_per_chunk']:.1f} |" for r in rows]
    if len(rows) < len(SAMPLERS):
        lines += ["", f"{len(rows)} of {len(SAMPLERS)} samplers scored so far."]
    results.mkdir(parents=True, exist_ok=True)
    write_text_atomic(results / "table.md", "\n".join(lines) + "\n")
    write_json_atomic(results / "table.json", {"command": argv, "machine": machine_description(), "run": run,
                                               "trained_config": trained, "windows": windows,
                                               "total_windows": total_windows, "rows": rows})
    return lines


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run", required=True, help="a finished `rpt-torchrl finetune --method diffusion` run")
    parser.add_argument("--data", nargs="+", required=True, help="the encoded data it was fine-tuned on")
    parser.add_argument("--results", default="results/diffusion_sampler/pick")
    parser.add_argument("--timing-repeats", type=int, default=20)
    parser.add_argument("--max-windows", type=int, default=None,
                        help="score this many held-out windows, evenly spaced over them (default: all)")
    args = parser.parse_args()

    from rpt_torchrl.data.encoded import load_encoded
    from rpt_torchrl.train.finetune import bc_loss, load_actor, mean_loss
    from rpt_torchrl.train.windows import episode_windows

    torch.set_num_threads(1)
    actor, payload = load_actor(args.run)
    if payload.get("method") != "diffusion":
        raise SystemExit(f"--run {args.run} is a {payload.get('method', 'rpt')} run; pass a diffusion run.")
    data, _ = load_encoded(args.data)
    val_ids = torch.tensor(payload["demos"]["val"])
    windows = episode_windows(data, val_ids, context=1, chunk=actor.chunk_size)
    total_windows = windows.shape[0]
    if args.max_windows and args.max_windows < total_windows:
        windows = windows[torch.linspace(0, total_windows - 1, args.max_windows).round().long()]
    one = windows[:1].clone()
    trained_config = actor.net.config
    trained = dataclasses.asdict(trained_config)
    rows = []
    for name, fields in SAMPLERS:
        try:
            use_sampler(actor, trained_config, fields)
        except ValueError as err:  # a sampler this schedule refuses (TorchRL's DDPM step on squaredcos diverges)
            print(f"{name:45s} skipped: {err}", flush=True)
            continue
        with torch.random.fork_rng():
            torch.manual_seed(0)
            zero_start = bc_loss(actor)
            zero_start.deterministic_sampling_mode = ExplorationType.DETERMINISTIC  # the chain from zeros
            deterministic = mean_loss(zero_start, windows)
            sampled_loss = bc_loss(actor)
            sampled_loss.deterministic_sampling_mode = ExplorationType.RANDOM
            loss = mean_loss(sampled_loss, windows)
            average_samples(actor, 8)
            loss_of_mean = mean_loss(sampled_loss, windows)
            use_sampler(actor, trained_config, fields)
        with torch.no_grad():
            actor(one.clone())
            start = time.perf_counter()
            for _ in range(args.timing_repeats):
                actor(one.clone())
            ms = (time.perf_counter() - start) / args.timing_repeats * 1e3
        rows.append({"sampler": name, "fields": fields, "val_bc_loss_zero_start": deterministic,
                     "val_bc_loss_sampled": loss, "val_bc_loss_mean_of_8": loss_of_mean, "ms_per_chunk": ms})
        lines = write_table(pathlib.Path(args.results), rows, payload=payload, trained=trained, run=args.run,
                            held_out=len(val_ids), windows=windows.shape[0], total_windows=total_windows)
        print(f"{name:45s} zero start {deterministic:8.4f}  sampled {loss:8.4f}  mean-of-8 {loss_of_mean:8.4f}  "
              f"{ms:6.1f} ms/chunk", flush=True)
    print("\n".join(lines))


if __name__ == "__main__":
    main()
