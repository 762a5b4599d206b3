"""Episode videos: the cameras side by side, as an animated GIF (no ffmpeg needed)."""

from __future__ import annotations

import os
import pathlib
from collections.abc import Mapping

import numpy as np

from rpt_torchrl.atomic import write_atomic
from rpt_torchrl.keys import CONTROL_HZ


def side_by_side(frames: Mapping[str, np.ndarray], *, gap: int = 2) -> np.ndarray:
    """``{camera: [T, H, W, 3]}`` → ``[T, H, n·W + gaps, 3]`` uint8, cameras in the given order."""
    arrays = [np.asarray(v, np.uint8) for v in frames.values()]
    steps, height = arrays[0].shape[:2]
    spacer = np.full((steps, height, gap, 3), 255, np.uint8)
    parts = []
    for i, a in enumerate(arrays):
        parts += ([spacer] if i else []) + [a]
    return np.concatenate(parts, axis=2)


def save_gif(video: np.ndarray, path: str | os.PathLike, *, fps: int = CONTROL_HZ, scale: int = 2) -> pathlib.Path:
    """Writes ``[T, H, W, 3]`` uint8 frames as a looping GIF, atomically; ``scale`` enlarges small renders.

    Examples:
        >>> import tempfile, pathlib
        >>> p = save_gif(np.zeros((3, 8, 8, 3), np.uint8), pathlib.Path(tempfile.mkdtemp()) / "v.gif")
        >>> p.stat().st_size > 0
        True
    """
    from PIL import Image

    frames = [Image.fromarray(f).resize((f.shape[1] * scale, f.shape[0] * scale), Image.NEAREST) for f in video]
    return write_atomic(path, lambda f: frames[0].save(f, format="GIF", save_all=True, append_images=frames[1:],
                                                       duration=int(1000 / fps), loop=0), binary=True)
