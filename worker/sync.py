"""A job folder on this worker's disk as a cache of the artifact store.

With a remote store (``DM4D_ARTIFACT_STORE=s3://...``) workers share no disk: before a
stage runs, :meth:`JobSync.pull` downloads what it reads (the input, the folders of the
job's earlier stages) and what it resumes from (its own folder: a checkpoint another
worker uploaded) into ``<data_dir>/jobs/<id>``; while it runs, :class:`CheckpointUploader`
uploads each new checkpoint, so the stage resumes on another host if this one dies; once
it is done, :meth:`JobSync.push_stage` uploads its folder (with sha256s) and removes what
the stage no longer has (its checkpoint). ``.dm4d-sync.json`` in the job folder records the
ETag of each file as last exchanged, so a file already current is not downloaded again.

With the local folder store the job folder *is* the store: every method does nothing.
"""

from __future__ import annotations

import json
import logging
import os
import threading
from collections.abc import Callable
from pathlib import Path

from api_schema.blobstore import BlobStore

log = logging.getLogger(__name__)
SYNC_STATE = ".dm4d-sync.json"
CHECKPOINT_NAMES = frozenset({"checkpoint.pt", "checkpoint.json"})
LOCAL_ONLY = ("stub-trace", "config.json", "input.json")  # per-worker caches and traces


def _local_only(rel: str) -> bool:
    name = rel.rsplit("/", 1)[-1]
    hidden = any(part.startswith(".") for part in rel.split("/"))
    return hidden or ".partial" in name or rel.split("/", 1)[0] in LOCAL_ONLY


class JobSync:
    def __init__(self, blobs: BlobStore, job_id: str, job_dir: Path) -> None:
        self.blobs = blobs
        self.job_id = job_id
        self.job_dir = job_dir
        self._lock = threading.Lock()
        self._state: dict[str, str] | None = None

    @property
    def active(self) -> bool:
        return self.blobs.remote

    # -- the ETag record --------------------------------------------------------------
    def _etags(self) -> dict[str, str]:
        if self._state is None:
            try:
                self._state = dict(json.loads((self.job_dir / SYNC_STATE).read_text()))
            except (OSError, ValueError):
                self._state = {}
        return self._state

    def _record(self, rel: str, etag: str | None) -> None:
        with self._lock:
            state = self._etags()
            if etag is None:
                state.pop(rel, None)
            else:
                state[rel] = etag
            tmp = self.job_dir / f"{SYNC_STATE}.partial"
            tmp.write_text(json.dumps(state, sort_keys=True))
            os.replace(tmp, self.job_dir / SYNC_STATE)

    # -- transfers --------------------------------------------------------------------
    def pull(self, folders: list[str]) -> int:
        """Download the objects under ``input/`` and ``folders`` that this folder lacks or
        has in another version; the number downloaded."""
        if not self.active:
            return 0
        self.job_dir.mkdir(parents=True, exist_ok=True)
        n = 0
        for folder in ["input", *folders]:
            for blob in self.blobs.list_prefix(f"{self.job_id}/{folder}/"):
                rel = blob.key.split("/", 1)[1]
                dest = self.job_dir / rel
                if dest.is_file() and self._etags().get(rel) == blob.etag:
                    continue
                self.blobs.get_file(blob.key, dest)
                self._record(rel, blob.etag)
                n += 1
        return n

    def push_file(self, rel: str, sha256: str | None = None) -> None:
        if not self.active:
            return
        info = self.blobs.put_file(f"{self.job_id}/{rel}", self.job_dir / rel, sha256)
        self._record(rel, info.etag)

    def push_stage(self, stage: str) -> int:
        """Upload the stage's folder and drop objects of it that are gone here; the number
        uploaded."""
        if not self.active:
            return 0
        stage_dir = self.job_dir / stage
        local = {
            p.relative_to(self.job_dir).as_posix()
            for p in stage_dir.rglob("*")
            if p.is_file() and not p.is_symlink()
        }
        local = {rel for rel in local if not _local_only(rel)}
        for rel in sorted(local):
            self.push_file(rel)
        stale = [
            b.key
            for b in self.blobs.list_prefix(f"{self.job_id}/{stage}/")
            if b.key.split("/", 1)[1] not in local
        ]
        self.blobs.delete(stale)
        for key in stale:
            self._record(key.split("/", 1)[1], None)
        return len(local)


class CheckpointUploader:
    """Uploads a running stage's checkpoint files whenever they change (polled every
    ``interval_s``; each is written atomically, so an open file is one whole version).
    ``allowed()`` false (the lease is lost: another worker owns the stage) stops uploads."""

    def __init__(
        self, sync: JobSync, stage: str, interval_s: float, allowed: Callable[[], bool]
    ) -> None:
        self.sync = sync
        self.stage = stage
        self.interval_s = interval_s
        self.allowed = allowed
        self._seen: dict[str, tuple[int, int]] = {}
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.uploads = 0

    def __enter__(self) -> CheckpointUploader:
        if self.sync.active:
            self._thread = threading.Thread(target=self._run, name="ckpt-upload", daemon=True)
            self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join()

    def flush(self) -> None:
        """Upload what changed since the last look (also after the thread stopped)."""
        stage_dir = self.sync.job_dir / self.stage
        for name in sorted(CHECKPOINT_NAMES):
            path = stage_dir / name
            try:
                st = path.stat()
            except FileNotFoundError:
                continue
            sig = (st.st_mtime_ns, st.st_size)
            if self._seen.get(name) == sig or not self.allowed():
                continue
            try:
                self.sync.push_file(f"{self.stage}/{name}")
            except FileNotFoundError:  # the stage finished and removed it meanwhile
                continue
            self._seen[name] = sig
            self.uploads += 1
            log.info("uploaded %s/%s of job %s", self.stage, name, self.sync.job_id)

    def _run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                self.flush()
            except OSError as exc:  # the next look tries again; the stage goes on
                log.warning("checkpoint upload failed: %s", exc)
