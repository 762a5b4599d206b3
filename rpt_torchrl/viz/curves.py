"""Learning curves as PNG files (matplotlib, headless)."""

from __future__ import annotations

import os
import pathlib
import tempfile
from collections.abc import Mapping, Sequence


def smoothed(points: Sequence[Sequence[float]], *, max_points: int = 200) -> tuple[list[float], list[float]]:
    """``[(step, value), ...]`` averaged over consecutive bins down to at most ``max_points`` points.

    Examples:
        >>> smoothed([(0, 1.0), (1, 3.0), (2, 5.0), (3, 7.0)], max_points=2)
        ([0, 2], [2.0, 6.0])
    """
    every = max(1, -(-len(points) // max_points))
    xs, ys = [], []
    for i in range(0, len(points), every):
        part = points[i:i + every]
        xs.append(part[0][0])
        ys.append(sum(v for _, v in part) / len(part))
    return xs, ys


def plot_curves(
    series: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    path: str | os.PathLike,
    *,
    xlabel: str = "step",
    ylabel: str = "loss",
    title: str | None = None,
    log_y: bool = True,
    hlines: Mapping[str, float] | None = None,
) -> pathlib.Path:
    """Plots named ``(x, y)`` series (and labelled horizontal reference lines) into a PNG, atomically.

    Examples:
        >>> import tempfile, pathlib
        >>> p = plot_curves({"train": ([0, 1, 2], [1.0, 0.5, 0.3])}, pathlib.Path(tempfile.mkdtemp()) / "c.png")
        >>> p.exists()
        True
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    for name, (x, y) in series.items():
        if len(x):
            ax.plot(list(x), list(y), label=name, marker="o" if len(x) < 30 else None, markersize=3)
    for name, value in (hlines or {}).items():
        ax.axhline(value, linestyle="--", color="gray", linewidth=1)
        ax.annotate(name, (0.01, value), xycoords=("axes fraction", "data"), fontsize=8, color="gray",
                    va="bottom")
    if log_y:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if title:
        ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fd, tmp = tempfile.mkstemp(dir=path.parent, suffix=".png.tmp")
    os.close(fd)
    try:
        fig.savefig(tmp, format="png")
        os.replace(tmp, path)
    finally:
        plt.close(fig)
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path
