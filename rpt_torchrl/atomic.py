"""Atomic writes: every file and folder the library leaves on disk appears whole or not at all.

One mechanism for datasets, checkpoints, encoder files, reports, plots and tables: write into a
temporary sibling, flush it to disk, then ``os.replace`` it over the destination. A crash or a
Ctrl-C leaves the old content or the new one, never a truncated file or a half-filled folder.
Files are created with the process's usual mode (``0o666`` less the umask), like ``open``.
"""

from __future__ import annotations

import contextlib
import json
import os
import pathlib
import shutil
import tempfile
from collections.abc import Callable, Iterator
from typing import IO, Any

__all__ = ["atomic_directory", "save_figure_atomic", "save_torch_atomic", "write_atomic", "write_json_atomic",
           "write_text_atomic"]


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_atomic(path: str | os.PathLike, write: Callable[[IO], None], *, binary: bool = False) -> pathlib.Path:
    """Calls ``write(file)`` on a temporary file beside ``path``, fsyncs it, then renames it onto ``path``.

    Examples:
        >>> import pathlib, tempfile
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "note.txt"
        >>> write_atomic(path, lambda f: f.write("hello")).read_text()
        'hello'
    """
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        # mkstemp creates 0600 files; give the final file the mode `open` would have.
        os.fchmod(fd, 0o666 & ~_umask())
        with os.fdopen(fd, "wb" if binary else "w") as f:
            write(f)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def write_text_atomic(path: str | os.PathLike, text: str) -> pathlib.Path:
    """Writes ``text`` atomically (see :func:`write_atomic`)."""
    return write_atomic(path, lambda f: f.write(text))


def write_json_atomic(path: str | os.PathLike, payload: Any) -> pathlib.Path:
    """Writes JSON atomically, indented and with sorted keys (see :func:`write_atomic`)."""
    return write_atomic(path, lambda f: json.dump(payload, f, indent=1, sort_keys=True))


def save_torch_atomic(payload: Any, path: str | os.PathLike) -> pathlib.Path:
    """``torch.save`` atomically: a crash leaves the old checkpoint or the new one."""
    import torch

    return write_atomic(path, lambda f: torch.save(payload, f), binary=True)


def save_figure_atomic(figure: Any, path: str | os.PathLike, **savefig_kwargs: Any) -> pathlib.Path:
    """``figure.savefig`` atomically, in the format named by ``path``'s suffix (PNG by default)."""
    path = pathlib.Path(path)
    fmt = path.suffix.lstrip(".") or "png"
    return write_atomic(path, lambda f: figure.savefig(f, format=fmt, **savefig_kwargs), binary=True)


@contextlib.contextmanager
def atomic_directory(path: str | os.PathLike, *, replace: bool = False) -> Iterator[pathlib.Path]:
    """Yields an empty temporary folder beside ``path``; on success it is renamed to ``path``.

    On an exception (or Ctrl-C) the temporary folder is removed and ``path`` is untouched.

    Keyword Args:
        replace: remove an existing ``path`` just before the rename (``False``: an existing
            ``path`` is an error). Defaults to ``False``.

    Examples:
        >>> import pathlib, tempfile
        >>> dest = pathlib.Path(tempfile.mkdtemp()) / "shard"
        >>> with atomic_directory(dest) as tmp:
        ...     _ = (tmp / "rows.txt").write_text("1 2 3")
        >>> sorted(p.name for p in dest.iterdir())
        ['rows.txt']
    """
    path = pathlib.Path(path)
    if path.exists() and not replace:
        raise FileExistsError(f"{path} already exists.")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    if tmp.exists():  # left by a run that was killed while writing
        shutil.rmtree(tmp)
    tmp.mkdir()
    try:
        yield tmp
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
