"""Learning curves as PNG files (matplotlib, headless)."""

from __future__ import annotations

import os
import pathlib
import re
import textwrap
from collections.abc import Mapping, Sequence

from rpt_torchrl.atomic import save_figure_atomic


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


def short_title(title: str, *, width: int = 60) -> str:
    """``title`` with each absolute path cut to its last part (the run's name), wrapped to ``width`` characters.

    Keyword Args:
        width: the longest line. Defaults to 60 (what fits a 6-inch figure).

    Examples:
        >>> short_title("fine-tuning (/work/runs/small/pretrain, trainable=all)")
        'fine-tuning (pretrain, trainable=all)'
    """
    title = _ABSOLUTE_PATH.sub(lambda m: m.group(0).rstrip("/").rsplit("/", 1)[-1], title)
    return textwrap.fill(title, width=width)


_ABSOLUTE_PATH = re.compile(r"(?<![\w.])/[^\s,;:()\[\]]+")


def curves_figure(
    series: Mapping[str, tuple[Sequence[float], Sequence[float]]],
    *,
    xlabel: str = "step",
    ylabel: str = "loss",
    title: str | None = None,
    log_y: bool = True,
    hlines: Mapping[str, float] | None = None,
):
    """The figure :func:`plot_curves` saves (a ``matplotlib.figure.Figure``, no pyplot state).

    Keyword Args:
        xlabel: the x axis label. Defaults to ``"step"``.
        ylabel: the y axis label. Defaults to ``"loss"``.
        title: shown through :func:`short_title`. Defaults to ``None`` (no title).
        log_y: logarithmic y axis. Defaults to ``True``.
        hlines: labelled horizontal reference lines. Defaults to ``None`` (none).

    Examples:
        >>> fig = curves_figure({"train": ([0, 1], [1.0, 0.5])}, title="pre-training /tmp/runs/pre")
        >>> fig.axes[0].get_title()
        'pre-training pre'
    """
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6, 4), dpi=100)
    ax = fig.subplots()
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
        ax.set_title(short_title(title), fontsize=11)
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    return fig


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

    Keyword Args:
        xlabel, ylabel, title, log_y, hlines: as :func:`curves_figure`.

    Examples:
        >>> import tempfile, pathlib
        >>> p = plot_curves({"train": ([0, 1, 2], [1.0, 0.5, 0.3])}, pathlib.Path(tempfile.mkdtemp()) / "c.png")
        >>> p.exists()
        True
    """
    fig = curves_figure(series, xlabel=xlabel, ylabel=ylabel, title=title, log_y=log_y, hlines=hlines)
    return save_figure_atomic(fig, path)
