"""PLAN.md's last secondary figure: RPT's gain minus scratch's gain, paired on the 400 shared layouts.

Every one of the four evaluations (two arms, before and after) ran once on layouts 1 000 000 … 1 000 399.
(after_rpt − before_rpt) − (after_scratch − before_scratch) is the difference of the per-layout sums
after_rpt + before_scratch and before_rpt + after_scratch, so ``rpt_torchrl.stats.paired_difference``,
which draws the layouts once for both of its arms, gives its paired bootstrap interval.

    python results/rl_finetune/self_imitation_300/pick/gain_difference.py
"""

import json
import pathlib

import numpy as np

from rpt_torchrl.stats import paired_difference

POINTS = pathlib.Path(__file__).parent / "points"


def outcomes(arm: str, stage: str) -> np.ndarray:
    records = json.loads((POINTS / arm / f"{stage}.json").read_text())["per_episode"]
    return np.array([r["success"] for r in sorted(records, key=lambda r: r["seed"])], dtype=float)


def main(resamples: int = 10_000) -> None:
    rpt = {stage: outcomes("rpt", stage) for stage in ("before", "after")}
    scratch = {stage: outcomes("scratch", stage) for stage in ("before", "after")}
    for arm, runs in (("rpt", rpt), ("scratch", scratch)):
        print(f"{arm} gain: {100 * (runs['after'] - runs['before']).mean():+.1f} points")
    contrast, low, high = paired_difference([rpt["after"] + scratch["before"]], [rpt["before"] + scratch["after"]],
                                            resamples=resamples)
    print(f"rpt gain - scratch gain: {100 * contrast:+.1f} points, paired 95% {100 * low:+.1f} to {100 * high:+.1f}"
          f" ({rpt['after'].size} layouts, {resamples} resamples)")

if __name__ == "__main__":
    main()
