"""The one partial-shard mechanism: every way of building a dataset writes episodes through it.

A dataset being built holds ``partial/``: one shard per finished episode (or attempt), each a
folder renamed into place (:func:`~rpt_torchrl.atomic.atomic_directory`) holding
``attempts.json`` and, if the episode is stored, its steps as a TensorDict memmap. A Ctrl-C or a
kill loses only the episode in flight; a rerun reads the shards back (:func:`read_shards`) and
does only what is missing. At the end :func:`consolidate` writes one ``data-<version>`` memmap
with the episodes in id order; the caller then writes ``meta.json``, last.
``rpt-torchrl collect`` (:mod:`rpt_torchrl.data.collection`) and every import
(:mod:`rpt_torchrl.data.convert`) use these functions.
"""

from __future__ import annotations

import json
import pathlib
import shutil

import torch
from tensordict import TensorDict, TensorDictBase

from rpt_torchrl.atomic import atomic_directory
from rpt_torchrl.errors import DatasetError
from rpt_torchrl.keys import EPISODE_KEY

__all__ = ["consolidate", "next_shard", "prepare_out", "read_shards", "write_shard"]


def _shard_number(shard: pathlib.Path) -> int:
    return int(shard.name.split("-", 1)[1])


def read_shards(partial: pathlib.Path, known: set[int]) -> tuple[list[dict], list[pathlib.Path]]:
    """Records and data folders of the shards a previous run finished, in write order.

    Shards whose episodes ``known`` already holds (``meta.json`` was written, then the run
    was killed before ``partial/`` was removed) are dropped rather than stored twice.

    Examples:
        >>> import pathlib, tempfile
        >>> partial = pathlib.Path(tempfile.mkdtemp())
        >>> write_shard(partial, 0, None, {"episode": 3, "stored": False})
        >>> read_shards(partial, set())
        ([{'episode': 3, 'stored': False}], [])
    """
    records, shards = [], []
    if not partial.exists():
        return records, shards
    for shard in sorted(partial.glob("shard-*"), key=lambda p: (len(p.name), p.name)):
        if shard.name.endswith(".tmp"):
            shutil.rmtree(shard)  # left by a run of an older version killed while writing it
            continue
        shard_records = json.loads((shard / "attempts.json").read_text())
        if any(r["episode"] in known for r in shard_records):
            shutil.rmtree(shard)
            continue
        records.extend(shard_records)
        if (shard / "data" / "meta.json").exists():
            shards.append(shard / "data")
    return records, shards


def next_shard(partial: pathlib.Path) -> int:
    """The index the next shard of ``partial`` gets (one past the largest finished one)."""
    return 1 + max((_shard_number(p) for p in partial.glob("shard-*") if not p.name.endswith(".tmp")), default=-1)


def write_shard(partial: pathlib.Path, index: int, episode: TensorDictBase | None, record: dict) -> None:
    """One episode, whole or not at all: ``attempts.json`` and, if stored, its steps as a memmap."""
    with atomic_directory(partial / f"shard-{index:06d}", replace=True) as tmp:
        if episode is not None:
            episode.memmap(tmp / "data")
        (tmp / "attempts.json").write_text(json.dumps([record]))


def prepare_out(out: pathlib.Path, *, command: str) -> None:
    """Creates the dataset directory ``out``; one-line errors name ``--out`` and ``command``."""
    if out.exists() and not out.is_dir():
        raise DatasetError(f"--out {out} is an existing file, not a dataset directory: "
                           f"pass a directory (a new one, or one `rpt-torchrl {command}` wrote).")
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:  # e.g. a parent is a file
        raise DatasetError(f"--out {out} cannot be created ({err.strerror}): pass a directory path.") from err


def consolidate(out: pathlib.Path, shard_dirs: list[pathlib.Path], *, previous: pathlib.Path | None = None,
                version: int = 0) -> tuple[pathlib.Path, list[int]]:
    """Writes ``out/data-<version>``: the episodes of ``previous`` and ``shard_dirs``, in id order.

    Shards are opened one at a time: a long collection has thousands, of ~20 memory maps each,
    more than a process may hold at once. A ``data-<version>`` left by a run killed between
    its rename and ``meta.json`` is redone.

    Args:
        out: the dataset directory.
        shard_dirs: memmap folders of finished shards (:func:`read_shards`).

    Keyword Args:
        previous: the data folder of an earlier consolidation to keep. Defaults to ``None``.
        version: the new folder's number. Defaults to ``0``.

    Returns:
        ``(data_dir, lengths)``: the new folder and each stored episode's length, in id order.
    """
    sources: list[pathlib.Path | None] = ([None] if previous is not None else []) + list(shard_dirs)
    old = TensorDict.load_memmap(previous) if previous is not None else None

    def load(source):
        return old if source is None else TensorDict.load_memmap(source)

    pieces = []  # (episode id, source, row slice), sorted by id below
    for source in sources:
        values, counts = torch.unique_consecutive(load(source)[EPISODE_KEY], return_counts=True)
        start = 0
        for value, count in zip(values.tolist(), counts.tolist()):
            pieces.append((value, source, slice(start, start + count)))
            start += count
    pieces.sort(key=lambda p: p[0])
    total = sum(p[2].stop - p[2].start for p in pieces)
    data_dir = out / f"data-{version}"
    template = load(sources[0])[0].to_tensordict()
    lengths = []
    with atomic_directory(data_dir, replace=True) as tmp:
        data = template.expand(total).memmap_like(tmp)
        row = 0
        current, opened = object(), None
        for _, source, rows in pieces:
            if source is not current:
                current, opened = source, load(source)
            n = rows.stop - rows.start
            data[row : row + n] = opened[rows]
            row += n
            lengths.append(n)
        data.memmap_(tmp)
        del data, opened
    return data_dir, lengths

