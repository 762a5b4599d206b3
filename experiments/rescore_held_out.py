"""Issue 18: finished fine-tuning runs scored again on their held-out demonstrations, under each interaction type.

The held-out BC loss a run records is scored under the interaction type its actor was evaluated
with when it trained. Since 2026-12-24 the diffusion policy is evaluated sampling
(``DiffusionChunkActor.default_exploration``); runs trained before recorded its chunk from zeros.
This scores each ``NAME=RUN`` on its own held-out windows (``payload["demos"]["val"]``), from
zeros (``DETERMINISTIC``) and as executed now (:func:`~rpt_torchrl.train.finetune.bc_loss`),
torch seeded 0 for each score, and writes ``table.md`` / ``table.json``:

    python experiments/rescore_held_out.py --data runs/small/encoded/pick --results results/peer_search/pick/rescored \\
        --run 16x=runs/exp/peer_search/pick/diffusion/ddim_cosine_16x/finetune
"""

from __future__ import annotations

import argparse
import pathlib
import shlex
import sys

import torch


def score(run: str, data) -> dict[str, float | str]:
    """``{"executed": ..., "zeros": ..., "exploration": ...}``: the run's held-out BC loss as executed and from zeros."""
    from tensordict.nn import InteractionType

    from rpt_torchrl.evaluate import policy_exploration
    from rpt_torchrl.train.finetune import actor_inputs, bc_loss, load_actor, mean_loss
    from rpt_torchrl.train.windows import episode_windows

    actor, payload = load_actor(run)
    _, context = actor_inputs(payload)
    windows = episode_windows(data, torch.tensor(payload["demos"]["val"]), context=context, chunk=actor.chunk_size)
    zeros = bc_loss(actor)
    zeros.deterministic_sampling_mode = InteractionType.DETERMINISTIC
    figures: dict[str, float | str] = {"exploration": policy_exploration(actor)}
    for label, loss in (("executed", bc_loss(actor)), ("zeros", zeros)):
        with torch.random.fork_rng():
            torch.manual_seed(0)
            figures[label] = mean_loss(loss, windows)
    return figures


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", nargs="+", required=True, help="the encoded data the runs were fine-tuned on")
    parser.add_argument("--run", action="append", required=True, metavar="NAME=RUN", help="a finished finetune run")
    parser.add_argument("--results", required=True)
    args = parser.parse_args()
    from rpt_torchrl.atomic import write_json_atomic, write_text_atomic
    from rpt_torchrl.data.encoded import load_encoded
    from rpt_torchrl.machine import machine_description

    named = []
    for item in args.run:
        name, sep, run = item.partition("=")
        if not sep or not name or not run:
            raise SystemExit(f"--run {item!r}: give NAME=RUN, e.g. 16x=runs/x/finetune.")
        named.append((name, run))
    torch.set_num_threads(1)
    data, _ = load_encoded(args.data)
    rows = []
    for name, run in named:
        rows.append({"name": name, "run": run, **score(run, data)})
        print(f"{name}: executed ({rows[-1]['exploration']}) {rows[-1]['executed']:.4f}, from zeros {rows[-1]['zeros']:.4f}",
              flush=True)
    argv = ["python", *sys.argv]
    lines = ["# Held-out BC loss as executed vs from zeros", "", f"`{shlex.join(argv)}`", "",
             f"Machine: {machine_description()}.", "",
             "Each run on its own held-out demonstrations' windows; torch seeded 0 for each score. Lower is better.", "",
             "| run | executed as | held-out BC loss as executed | from zeros |", "| --- | --- | --- | --- |"]
    lines += [f"| {r['name']} | {r['exploration']} | {r['executed']:.4f} | {r['zeros']:.4f} |" for r in rows]
    results = pathlib.Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    write_text_atomic(results / "table.md", "\n".join(lines) + "\n")
    write_json_atomic(results / "table.json", {"command": argv, "machine": machine_description(), "rows": rows})
    print("\n".join(lines))


if __name__ == "__main__":
    main()
