"""PLAN.md's last secondary figure: RPT's gain minus scratch's gain, paired on the 400 shared layouts.

Every one of the four evaluations (two arms, before and after) ran once on layouts 1 000 000 … 1 000 399,
so each bootstrap resample draws the layouts once for all four (the pairing rpt_torchrl.stats uses for
two arms, extended to a difference of two paired differences).

    python results/rl_finetune/self_imitation_300/pick/gain_difference.py
"""

import json
import pathlib

import numpy as np

POINTS = pathlib.Path(__file__).parent / "points"


def outcomes(arm: str, stage: str) -> np.ndarray:
    records = json.loads((POINTS / arm / f"{stage}.json").read_text())["per_episode"]
    return np.array([r["success"] for r in sorted(records, key=lambda r: r["seed"])], dtype=float)


def main(resamples: int = 10_000, seed: int = 0) -> None:
    gains = {arm: outcomes(arm, "after") - outcomes(arm, "before") for arm in ("rpt", "scratch")}
    contrast = gains["rpt"] - gains["scratch"]
    layouts = np.random.default_rng(seed).integers(0, contrast.size, size=(resamples, contrast.size))
    low, high = np.quantile(contrast[layouts].mean(axis=1), [0.025, 0.975])
    for arm, gain in gains.items():
        print(f"{arm} gain: {100 * gain.mean():+.1f} points")
    print(f"rpt gain - scratch gain: {100 * contrast.mean():+.1f} points, paired 95% {100 * low:+.1f} to {100 * high:+.1f}"
          f" ({contrast.size} layouts, {resamples} resamples)")


if __name__ == "__main__":
    main()
