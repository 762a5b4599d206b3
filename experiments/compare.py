"""Comparing arms: success pooled over training seeds on shared layouts, and differences with intervals.

Every arm's training seed ``s`` is evaluated on the same layouts (evaluation seeds
1 000 000 + e), so an arm at one point is an ``[S, E]`` array of success flags. Its rate comes
with a bootstrap interval over seeds and layouts, the layouts drawn once for all seeds
(:func:`~rpt_torchrl.stats.hierarchical_bootstrap`; Wilson's with one seed), and the
difference of two arms with a paired bootstrap interval that draws the layouts once for both
(:func:`~rpt_torchrl.stats.paired_difference`). A difference is *established* when its 95%
interval excludes 0.

As a script it compares evaluations that already ran, arm by arm on the layouts they share, and
writes the same ``table.md`` / ``table.json`` as the experiment scripts. ``NAME=DIR`` names one
evaluation (``rpt-torchrl evaluate --out DIR``); ``DIR,DIR`` are training seeds of one arm on the
same layouts; ``DIR+DIR`` joins evaluations of consecutive layouts (``--seed 1000000 --episodes
400``, then ``--seed 1000400``) into one. Each arm's rows are keyed by their layouts, so one call
can compare fresh layouts and the pooled ones side by side:

    python experiments/compare.py --reference after --results results/x \
        --arm before=runs/b_fresh --arm after=runs/a_fresh \
        --arm before=runs/b_first+runs/b_fresh --arm after=runs/a_first+runs/a_fresh
"""

from __future__ import annotations

import argparse
import json
import pathlib
import shlex
import sys
from collections.abc import Sequence
from typing import Any

import numpy as np

from rpt_torchrl.stats import hierarchical_bootstrap, newcombe_difference, paired_difference, wilson_interval

sys.path.insert(0, str(pathlib.Path(__file__).parent))

from grid import run_script, save_rate_figure, write_table_files  # noqa: E402


def outcomes(evaluations: Sequence[pathlib.Path], *, first_layout: int | None = None) -> np.ndarray | None:
    """``[S, E]`` success flags from the ``results.json`` of each seed's evaluation, on their common layouts.

    ``E`` is the largest number of layouts every evaluation ran (column ``e`` is layout
    ``seed + e`` in each). ``None`` while any evaluation is missing.

    Keyword Args:
        first_layout: the evaluation seed every evaluation must start from (the arms a table
            compares share it). Defaults to ``None``: whichever the first evaluation starts from.

    Raises:
        ValueError: the evaluations started from different evaluation seeds (not paired), or not from
            ``first_layout``.
    """
    flags, bases = [], set() if first_layout is None else {first_layout}
    for path in evaluations:
        if not path.exists():
            return None
        seed, found = layout_flags(path)
        bases.add(seed)
        flags.append(found)
    if len(bases) > 1:
        raise ValueError(f"evaluations {[str(p) for p in evaluations]} start from different seeds {sorted(bases)}"
                         + (f" (expected {first_layout})" if first_layout is not None else "")
                         + ": evaluate every arm on the same --seed.")
    episodes = min(len(f) for f in flags)
    return np.array([f[:episodes] for f in flags], dtype=bool)


def layout_flags(path: pathlib.Path) -> tuple[int, list[bool]]:
    """The first evaluation seed of one ``results.json`` and its success flags, layout ``seed + e`` at index ``e``.

    Episodes are placed by their layout (``per_episode[i]["seed"]``, else the run's ``seed`` plus
    ``episode``), so an arm's column ``e`` is the same layout as every other arm's.

    Raises:
        ValueError: the file skips or repeats a layout (a column would then pair two different layouts).
    """
    result = json.loads(path.read_text())
    first = int(result["seed"])
    by_layout: dict[int, bool] = {}
    for record in result["per_episode"]:
        layout = int(record.get("seed", first + record["episode"]))
        if layout in by_layout:
            raise ValueError(f"{path}: layout {layout} appears twice in per_episode; rerun `rpt-torchrl evaluate` "
                             "into a fresh --out.")
        by_layout[layout] = bool(record["success"])
    missing = sorted(set(range(first, first + len(by_layout))) - set(by_layout))
    if missing:
        raise ValueError(f"{path}: per_episode lacks layouts {missing[:5]} of {first}..{first + len(by_layout) - 1}; "
                         "rerun the same `rpt-torchrl evaluate` command, which fills them in.")
    return first, [by_layout[first + e] for e in range(len(by_layout))]


def joined_flags(paths: Sequence[pathlib.Path]) -> tuple[int, list[bool]]:
    """:func:`layout_flags` of evaluations of consecutive layouts, joined into one run of layouts.

    Raises:
        ValueError: an evaluation does not start where the one before it ends.
    """
    first, flags = layout_flags(paths[0])
    for path in paths[1:]:
        seed, more = layout_flags(path)
        if seed != first + len(flags):
            raise ValueError(f"{path} starts at layout {seed}, not {first + len(flags)} where the evaluation before "
                             "it ends: join only consecutive layouts (--seed of each = the one before's + --episodes).")
        flags += more
    return first, flags


def encoder_digest(path: pathlib.Path) -> str:
    """The first 8 hex digits of the sha256 of the frozen encoder one evaluation's policy read
    (its ``results.json`` ``encoder.sha256``); ``"?"`` where it records none.

    Every arm reads the base run's encoder, so equal digests say two points share a base run's
    latents; a point kept from an earlier base run (another machine or session) differs.
    """
    encoder = json.loads(path.read_text()).get("encoder") or {}
    return str(encoder.get("sha256", "?"))[:8]


def point_encoders(runs: dict[Any, Sequence[pathlib.Path]], *, eval_dir: str = "eval") -> dict[Any, list[str]]:
    """:func:`encoder_digest` of every seed of each point that :func:`point_flags` keeps."""
    return {key: [encoder_digest(run / eval_dir / "results.json") for run in point_runs]
            for key, point_runs in runs.items()
            if all((run / eval_dir / "results.json").exists() for run in point_runs)}


def point_machines(runs: dict[Any, Sequence[pathlib.Path]], *, eval_dir: str = "eval") -> list[str]:
    """The machines the evaluations of ``runs`` ran on (their ``results.json`` ``machine``), each once,
    in order of first appearance; ``"not recorded"`` stands for evaluations written before it was.

    A table pooling points from several sessions names them all, not only the machine that wrote it.
    """
    seen: dict[str, None] = {}
    for point_runs in runs.values():
        for run in point_runs:
            path = run / eval_dir / "results.json"
            if path.exists():
                seen.setdefault(json.loads(path.read_text()).get("machine") or "not recorded", None)
    return list(seen)


def point_flags(runs: dict[Any, Sequence[pathlib.Path]], *, eval_dir: str = "eval") -> dict[Any, np.ndarray]:
    """:func:`outcomes` of every point whose seeds' runs (``runs[key]``) have all been evaluated
    (``<run>/<eval_dir>/results.json``); points still missing an evaluation are left out.

    Raises:
        ValueError: two points' evaluations start from different layouts: a table compares them on the same ones.
    """
    flags: dict[Any, np.ndarray] = {}
    first: int | None = None
    for key, point_runs in runs.items():
        paths = [run / eval_dir / "results.json" for run in point_runs]
        found = outcomes(paths, first_layout=first)
        if found is not None:
            flags[key] = found
            if first is None:
                first = layout_flags(paths[0])[0]
    return flags


def summarize(flags: np.ndarray) -> dict[str, Any]:
    """An arm's pooled rate, its 95% interval (hierarchical bootstrap; Wilson with one seed), per-seed rates."""
    seeds, episodes = flags.shape
    successes = int(flags.sum())
    if seeds > 1:
        rate, low, high = hierarchical_bootstrap(flags)
        method = ("Wilson over the layouts (every episode agrees)" if successes in (0, flags.size)
                  else "bootstrap over seeds and layouts")
    else:
        rate = successes / episodes
        low, high = wilson_interval(successes, episodes)
        method = "Wilson"
    return {"successes": successes, "episodes": seeds * episodes, "seeds": seeds, "rate": float(rate),
            "ci95": [float(low), float(high)], "interval": method,
            "per_seed": [float(r) for r in flags.mean(axis=1)]}


def difference(flags_a: np.ndarray, flags_b: np.ndarray) -> dict[str, Any]:
    """``rate_a - rate_b`` with its paired bootstrap 95% interval on the layouts both arms ran (the first
    ``E`` of each: both start from one layout), and Newcombe's, which treats every episode as independent.

    ``shared_layouts`` in the result is that ``E``: an arm evaluated on more layouts (a point kept from a
    longer evaluation) is compared on the shared ones only.
    """
    episodes = min(flags_a.shape[1], flags_b.shape[1])
    flags_a, flags_b = flags_a[:, :episodes], flags_b[:, :episodes]
    diff, low, high = paired_difference(flags_a, flags_b)
    _, n_low, n_high = newcombe_difference(int(flags_a.sum()), flags_a.size, int(flags_b.sum()), flags_b.size)
    return {"difference": float(diff), "ci95": [float(low), float(high)], "newcombe_ci95": [n_low, n_high],
            "established": bool(low > 0 or high < 0), "shared_layouts": episodes}


def _shared_seeds(shared: Sequence[bool]) -> str:
    """``all``, ``none`` or the seeds (by position) on which both arms read the same encoder."""
    if all(shared):
        return "all"
    kept = [str(i) for i, same in enumerate(shared) if same]
    return f"seeds {', '.join(kept)} only" if kept else "none"


def _percent(x: float) -> str:
    return f"{100 * x:+.1f}" if x else "0.0"


def write_comparison(results: pathlib.Path, *, title: str, x_name: str, flags: dict[tuple[str, Any], np.ndarray],
                     arms: Sequence[str], xs: Sequence[Any], reference: str, argv: Sequence[str],
                     machine: str, commands: Sequence[str] = (), notes: str = "",
                     encoders: dict[tuple[str, Any], Sequence[str]] | None = None,
                     measured_on: Sequence[str] = ()) -> dict[str, Any]:
    """``table.md`` and ``table.json``: each arm's pooled rate per ``x``, and every arm's difference to ``reference``.

    ``flags[(arm, x)]`` is that point's ``[S, E]`` array; a point missing from it is listed as
    not measured. ``encoders[(arm, x)]``, where given, is each seed's :func:`encoder_digest`: the
    table then shows which base run's latents every seed read, and which compared seeds did not
    share one. ``machine`` is the machine writing the table; ``measured_on``, where given, the
    machines its points' evaluations ran on (:func:`point_machines`). Returns what ``table.json`` holds.
    """
    encoders = encoders or {}
    rows, diffs = [], []
    for x in xs:
        for arm in arms:
            if (arm, x) in flags:
                rows.append({"arm": arm, x_name: x, **summarize(flags[arm, x]),
                             **({"encoders": list(encoders[arm, x])} if (arm, x) in encoders else {})})
        if (reference, x) in flags:
            for arm in arms:
                if arm != reference and (arm, x) in flags:
                    shared = ({"shared_encoder": [a == b for a, b in zip(encoders[reference, x], encoders[arm, x])]}
                              if (reference, x) in encoders and (arm, x) in encoders else {})
                    diffs.append({x_name: x, "arms": f"{reference} - {arm}",
                                  **difference(flags[reference, x], flags[arm, x]), **shared})
    missing = [f"{arm} at {x_name} {x}" for x in xs for arm in arms if (arm, x) not in flags]
    lines = [f"# {title}", "", f"`{shlex.join(argv)}`", "", f"Machine: {machine}.", "",
             *([f"Evaluations measured on (each point's `results.json`): {'; '.join(measured_on)}.", ""]
               if measured_on else []),
             "Each point pools its training seeds, every seed evaluated on the same layouts; intervals are 95%: "
             "a bootstrap over seeds and layouts, the layouts drawn once for all seeds (Wilson's for a single seed, "
             "and for a rate of 0 or 1 over the layouts).", "",
             f"| {x_name} | arm | success | rate | 95% CI | per seed |" + (" encoder per seed |" if encoders else ""),
             "| --- | --- | --- | --- | --- | --- |" + (" --- |" if encoders else "")]
    for r in rows:
        low, high = r["ci95"]
        per_seed = ", ".join(f"{100 * p:.0f}%" for p in r["per_seed"])
        seeds = f"{r['seeds']} seed" + ("s" if r["seeds"] != 1 else "")
        lines.append(f"| {r[x_name]} | {r['arm']} | {r['successes']}/{r['episodes']} ({seeds}) | "
                     f"{r['rate']:.1%} | {low:.1%}–{high:.1%} | {per_seed} |"
                     + (f" {', '.join(r.get('encoders', ['?']))} |" if encoders else ""))
    if encoders:
        lines += ["", "Encoder per seed: the first 8 hex digits of the sha256 of the frozen encoder that seed's policy "
                  "read (its `results.json`); one encoder and the pre-training on its latents make one base run, so a "
                  "point kept from an earlier base run (another session's machine) shows another digest."]
    if diffs:
        lines += ["", f"Differences to `{reference}` in points (paired bootstrap on the shared layouts and the "
                  "seeds; beside it Newcombe's interval, which treats every episode of every seed as independent: it "
                  "ignores both the pairing and the spread between seeds). *Established*: the interval excludes 0."
                  + (" *Same encoder*: the seeds (counted from 0 in the order of the training seeds) on which both arms "
                     "read the same base run's latents."
                     if encoders else ""), "",
                  f"| {x_name} | difference | points | 95% CI | Newcombe 95% CI | established |"
                  + (" same encoder |" if encoders else ""),
                  "| --- | --- | --- | --- | --- | --- |" + (" --- |" if encoders else "")]
        for d in diffs:
            low, high = d["ci95"]
            n_low, n_high = d["newcombe_ci95"]
            lines.append(f"| {d[x_name]} | {d['arms']} | {_percent(d['difference'])} | {_percent(low)} to "
                         f"{_percent(high)} | {_percent(n_low)} to {_percent(n_high)} | "
                         f"{'**yes**' if d['established'] else 'no'} |"
                         + (f" {_shared_seeds(d['shared_encoder'])} |" if "shared_encoder" in d else
                            (" ? |" if encoders else "")))
    table = {"title": title, "command": shlex.join(argv), "machine": machine, "rows": rows, "differences": diffs,
             "not_measured": missing, **({"measured_on": list(measured_on)} if measured_on else {})}
    write_table_files(results, lines, table, notes=notes, missing=missing, commands=commands)
    return table


def plot_comparison(path: pathlib.Path, rows: Sequence[dict[str, Any]], *, x_name: str, arms: Sequence[str],
                    xlabel: str, title: str) -> None:
    """Rate vs ``x`` per arm with the rows' 95% intervals as error bars (nothing to plot: no file)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    present = [a for a in arms if any(r["arm"] == a for r in rows)]
    if not present:
        return
    fig, ax = plt.subplots(figsize=(5.5, 3.6))
    for k, arm in enumerate(present):
        mine = [r for r in rows if r["arm"] == arm]
        xs = [r[x_name] * (1 + 0.03 * (k - (len(present) - 1) / 2)) for r in mine]  # side by side on a log axis
        rates = [r["rate"] for r in mine]
        low = [max(0.0, r["rate"] - r["ci95"][0]) for r in mine]
        high = [max(0.0, r["ci95"][1] - r["rate"]) for r in mine]
        ax.errorbar(xs, rates, yerr=[low, high], marker="o", capsize=3, label=arm)
    ax.set_xscale("log")
    ticks = sorted({r[x_name] for r in rows})
    ax.minorticks_off()  # within one decade a log axis labels its minor ticks (2×10¹ …) beside the counts
    ax.set_xticks(ticks, [str(t) for t in ticks])
    save_rate_figure(fig, ax, path, xlabel=xlabel, title=title, legend=True)


def _evaluation_file(text: str) -> pathlib.Path:
    path = pathlib.Path(text)
    path = path if path.is_file() else path / "results.json"
    if not path.exists():
        raise ValueError(f"--arm: no evaluation at {path}: give an `rpt-torchrl evaluate --out` directory or its "
                         "results.json (a copy kept under results/ will do).")
    return path


def arm_flags(spec: str) -> tuple[str, int, np.ndarray, list[str]]:
    """``NAME=DIR[+DIR...][,DIR[+DIR...]...]`` → ``(name, first layout, [S, E] flags, encoder per seed)``.

    Raises:
        ValueError: ``spec`` lacks ``NAME=``, or its seeds' evaluations start at different layouts.
    """
    name, sep, runs = spec.partition("=")
    if not sep or not name or not runs:
        raise ValueError(f"--arm {spec!r}: write NAME=DIR (DIR,DIR for training seeds; DIR+DIR for consecutive layouts).")
    files = [[_evaluation_file(p) for p in run.split("+")] for run in runs.split(",")]
    seeds = [joined_flags(seed_files) for seed_files in files]
    firsts = {first for first, _ in seeds}
    if len(firsts) > 1:
        raise ValueError(f"--arm {name}: its seeds start at layouts {sorted(firsts)}: evaluate every seed on the same "
                         "--seed.")
    episodes = min(len(flags) for _, flags in seeds)
    encoders = [encoder_digest(seed_files[0]) for seed_files in files]
    return name, firsts.pop(), np.array([f[:episodes] for _, f in seeds], dtype=bool), encoders


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--arm", action="append", required=True, metavar="NAME=DIR",
                        help="an arm's evaluation(s): DIR,DIR training seeds; DIR+DIR consecutive layouts (repeatable)")
    parser.add_argument("--reference", required=True, help="the arm every other arm is compared with")
    parser.add_argument("--results", required=True, help="where table.md and table.json go")
    parser.add_argument("--title", default="Arms compared on shared layouts")
    parser.add_argument("--notes", default="", help="a paragraph after the tables")
    args = parser.parse_args()
    found: dict[tuple[str, int], np.ndarray] = {}
    found_encoders: dict[tuple[str, int], list[str]] = {}
    arms: list[str] = []
    for spec in args.arm:
        name, first, arm, arm_encoders = arm_flags(spec)
        if (name, first) in found:
            parser.error(f"--arm {name} is given twice from layout {first}: give each arm once per set of layouts.")
        found[name, first], found_encoders[name, first] = arm, arm_encoders
        arms += [name] if name not in arms else []
    # arms starting at the same layout are compared on the layouts all of them ran
    flags, encoders, layouts = {}, {}, []
    for first in dict.fromkeys(first for _, first in found):
        episodes = min(arm.shape[1] for (_, f), arm in found.items() if f == first)
        span = f"{first}..{first + episodes - 1}"
        layouts.append(span)
        flags.update({(name, span): arm[:, :episodes] for (name, f), arm in found.items() if f == first})
        encoders.update({(name, span): found_encoders[name, f] for (name, f) in found if f == first})
    if args.reference not in arms:
        parser.error(f"--reference {args.reference!r} is none of the arms {arms}: name one of them.")
    from rpt_torchrl.machine import machine_description

    write_comparison(pathlib.Path(args.results), title=args.title, x_name="layouts", flags=flags, arms=arms,
                     xs=layouts, reference=args.reference, argv=["python", *sys.argv], machine=machine_description(),
                     notes=args.notes, encoders=encoders)
    print((pathlib.Path(args.results) / "table.md").read_text())


if __name__ == "__main__":
    sys.exit(run_script(main))
