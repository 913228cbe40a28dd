"""Atomic file writes for the whole pipeline: one helper, fsync'd, stdlib only.

A result file is written to ``<stem>.partial<suffix>`` next to it (the suffix is kept so
libraries that pick a format from the name, USD, PyAV, NumPy, still do), flushed to disk,
renamed over the target with ``os.replace`` and the folder entry synced. A reader never
sees half a file, and a process killed mid-write leaves the previous file untouched (plus
at most the ``.partial`` file, which the next write replaces and artifact listings skip).

This module sits outside the layers (like ``pipeline.config``): it imports nothing of
ours, so every layer, and the worker, may use it.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import IO, Any


def partial_path(path: str | os.PathLike) -> Path:
    """``<stem>.partial<suffix>`` beside ``path`` (``result.usdc`` -> ``result.partial.usdc``)."""
    p = Path(path)
    return p.with_name(f"{p.stem}.partial{p.suffix}")


def _fsync_dir(folder: Path) -> None:
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:  # some filesystems do not open folders; the rename is still atomic
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def fsync_file(path: str | os.PathLike) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


@contextmanager
def atomic_path(path: str | os.PathLike, *, keep_on_error: bool = False) -> Iterator[Path]:
    """Yield the partial path to write ``path`` through; on a clean exit fsync it and
    rename it over ``path``. On an error the partial file is removed, unless
    ``keep_on_error`` (kept for inspection, e.g. a USD that failed validation)."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = partial_path(target)
    tmp.unlink(missing_ok=True)  # a stale one from a killed writer
    try:
        yield tmp
        fsync_file(tmp)
        os.replace(tmp, target)
    except BaseException:
        if not keep_on_error:
            tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(target.parent)


def atomic_write(path: str | os.PathLike, write: Callable[[IO[bytes]], Any]) -> Path:
    """``write(fh)`` into the partial file (binary), then the atomic rename; returns ``path``."""
    target = Path(path)
    with atomic_path(target) as tmp, open(tmp, "wb") as fh:
        write(fh)
        fh.flush()
    return target


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    return atomic_write(path, lambda fh: fh.write(data))


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    return atomic_write_bytes(path, text.encode("utf-8"))
