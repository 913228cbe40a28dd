"""Job folders on disk: created owner-only, and measured for the per-key disk quota.

Whatever the process umask, every folder the service creates under the data folder is
mode 700 and every file 600: ``mkdir(mode=)`` and ``open(..., mode)`` are masked by the
umask, so each new folder and file is also ``chmod``-ed explicitly. Existing folders (an
operator's data folder) are left as they are.

The quota counts the bytes (file sizes, links not followed) in every job folder a key
has — queued, running, succeeded, failed or canceled — plus the uploads this process is
still receiving for it; only deleting jobs frees room.
"""

from __future__ import annotations

import os
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import IO

from api_schema.errors import ErrorCode
from api_schema.store import is_job_id
from service.errors import ApiError

DIR_MODE = 0o700
FILE_MODE = 0o600


def private_dir(path: Path) -> Path:
    """``mkdir -p path`` where every level created here is mode 700 (existing levels keep
    their mode)."""
    missing: list[Path] = []
    p = path
    while not p.exists():
        missing.append(p)
        if p.parent == p:
            break
        p = p.parent
    for d in reversed(missing):
        try:
            d.mkdir(mode=DIR_MODE)
        except FileExistsError:  # made meanwhile by a concurrent request
            continue
        os.chmod(d, DIR_MODE)
    return path


def private_file(path: Path) -> IO[bytes]:
    """A new file, mode 600, opened for writing; fails if ``path`` exists (a link too)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC, FILE_MODE)
    try:
        os.fchmod(fd, FILE_MODE)
        return os.fdopen(fd, "wb")
    except BaseException:
        os.close(fd)
        raise


def write_json_atomic(path: Path, data: object) -> None:
    """The service's one atomic writer: ``data`` as JSON at ``path`` (mode 600), written to
    a temporary sibling, fsync'd and renamed over it, so a reader sees the old file or the
    new one, never a part (also after a crash)."""
    import json

    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, FILE_MODE)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=1, sort_keys=True)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def tree_bytes(path: Path) -> int:
    """Sum of the sizes of the files under ``path`` (links are not followed; 0 when
    ``path`` does not exist)."""
    total = 0
    stack = [str(path)]
    while stack:
        try:
            with os.scandir(stack.pop()) as entries:
                for entry in entries:
                    try:
                        if entry.is_dir(follow_symlinks=False):
                            stack.append(entry.path)
                        else:
                            total += entry.stat(follow_symlinks=False).st_size
                    except FileNotFoundError:  # removed while we walk
                        continue
        except (FileNotFoundError, NotADirectoryError):
            continue
    return total


def folders_bytes(jobs_dir: Path, job_ids: Iterable[str]) -> int:
    """What the job folders of ``job_ids`` hold on disk."""
    return sum(tree_bytes(jobs_dir / jid) for jid in set(job_ids) if is_job_id(jid))


@dataclass(frozen=True)
class Quota:
    """A key's disk quota and what its job folders hold."""

    max_bytes: int
    used_bytes: int

    @property
    def left(self) -> int:
        return max(0, self.max_bytes - self.used_bytes)

    def plus(self, added: int) -> Quota:
        """The quota once ``added`` more bytes are on disk."""
        return Quota(self.max_bytes, self.used_bytes + added)

    def error(self) -> ApiError:
        return ApiError(
            ErrorCode.disk_quota_exceeded,
            f"this API key's job folders would hold more than its disk quota of "
            f"{self.max_bytes} bytes (they hold {self.used_bytes}; delete jobs to make room)",
            {"used_bytes": self.used_bytes, "max_bytes": self.max_bytes},
        )
