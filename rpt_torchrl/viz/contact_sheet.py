"""A grid of camera frames: one row per camera, one column per sampled time step."""

from __future__ import annotations

import os
import pathlib
from collections.abc import Mapping

import numpy as np

from rpt_torchrl.atomic import write_atomic


def contact_sheet(frames: Mapping[str, np.ndarray], *, columns: int = 8, gap: int = 2) -> np.ndarray:
    """Lays out ``{camera: uint8 [T, H, W, 3]}`` as one image, cameras as rows.

    ``columns`` time steps are taken evenly from the first to the last frame.
    """
    if not frames:
        raise ValueError("frames is empty: pass at least one camera's [T, H, W, 3] frames.")
    lengths = {name: len(v) for name, v in frames.items()}
    if len(set(lengths.values())) != 1:
        raise ValueError(f"every camera needs the same number of frames; got {lengths}.")
    steps = next(iter(lengths.values()))
    picks = np.unique(np.linspace(0, steps - 1, min(columns, steps)).round().astype(int))
    rows = []
    for video in frames.values():
        video = np.asarray(video)
        h, w = video.shape[1:3]
        row = np.full((h, len(picks) * (w + gap) - gap, 3), 255, np.uint8)
        for j, t in enumerate(picks):
            row[:, j * (w + gap) : j * (w + gap) + w] = video[t]
        rows.append(row)
    width = max(r.shape[1] for r in rows)
    sheet = np.full((sum(r.shape[0] for r in rows) + gap * (len(rows) - 1), width, 3), 255, np.uint8)
    y = 0
    for r in rows:
        sheet[y : y + r.shape[0], : r.shape[1]] = r
        y += r.shape[0] + gap
    return sheet


def save_png(image: np.ndarray, path: str | os.PathLike) -> pathlib.Path:
    """Writes a uint8 RGB image as PNG, atomically, with the usual file mode (see :mod:`rpt_torchrl.atomic`).

    Examples:
        >>> import tempfile, pathlib
        >>> save_png(np.zeros((4, 4, 3), np.uint8), pathlib.Path(tempfile.mkdtemp()) / "a.png").stat().st_size > 0
        True
    """
    from PIL import Image

    return write_atomic(path, lambda f: Image.fromarray(np.asarray(image, np.uint8)).save(f, format="PNG"),
                        binary=True)
