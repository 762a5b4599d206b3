"""The trajectory dataset on disk: layout, ``meta.json``, statistics and atomic writes.

A dataset directory holds::

    meta.json          written last, atomically: its presence means the dataset is complete
    data-<k>/          a TensorDict memmap, one row per step, episodes contiguous
    partial/           only while collecting or importing: finished episodes in atomically renamed shards

Opening anything else fails with :class:`DatasetError`, which says what is wrong.
"""

from __future__ import annotations

import json
import os
import pathlib
from typing import Any

import torch

from rpt_torchrl.atomic import write_atomic, write_json_atomic  # noqa: F401  -- re-exported
from rpt_torchrl.errors import DatasetError  # noqa: F401  -- re-exported

FORMAT_VERSION = 1
META_FILE = "meta.json"
DEFAULT_IMAGE_SIZE = 128
"""Camera image side (pixels) of a dataset whose collection or import does not name one (a ``policy``
collection takes the policy's)."""


def statistics(tensor: torch.Tensor) -> dict[str, list[float]]:
    """Per-dimension mean / std / min / max of ``[N, D]`` data, as JSON-ready lists."""
    x = tensor.reshape(-1, tensor.shape[-1]).double()
    return {
        "mean": x.mean(0).tolist(),
        "std": x.std(0, unbiased=False).tolist(),
        "min": x.min(0).values.tolist(),
        "max": x.max(0).values.tolist(),
    }


def read_meta(path: str | os.PathLike) -> dict[str, Any]:
    """Reads and checks ``meta.json`` of a finished dataset directory."""
    path = pathlib.Path(path)
    if not path.is_dir():
        raise DatasetError(f"{path} is not a directory: pass the directory a collection wrote (it holds {META_FILE}).")
    meta_path = path / META_FILE
    if not meta_path.exists():
        hint = (
            " It has a partial/ folder: a collection or an import was interrupted; rerun the same "
            "`rpt-torchrl collect` or `rpt-torchrl import` command to finish it."
            if (path / "partial").exists()
            else " Collect one with `rpt-torchrl collect --out DIR`."
        )
        raise DatasetError(f"{path} is not an rpt_torchrl dataset: {META_FILE} is missing.{hint}")
    try:
        meta = json.loads(meta_path.read_text())
    except json.JSONDecodeError as err:
        raise DatasetError(f"{meta_path} is not valid JSON ({err}); the dataset is damaged, collect it again.") from err
    version = meta.get("format_version")
    if version != FORMAT_VERSION:
        raise DatasetError(
            f"{path} has format_version={version!r}, this rpt_torchrl reads version {FORMAT_VERSION}: "
            "collect it again with this version, or install the rpt_torchrl that wrote it."
        )
    for field in ("data_dir", "task", "num_episodes", "num_steps", "statistics"):
        if field not in meta:
            raise DatasetError(f"{meta_path} lacks the field {field!r}; the dataset is damaged, collect it again.")
    data_dir = path / meta["data_dir"]
    if not (data_dir / "meta.json").exists():
        raise DatasetError(
            f"{path}: the data folder {meta['data_dir']!r} named in {META_FILE} is missing or incomplete; "
            "collect the dataset again."
        )
    return meta
