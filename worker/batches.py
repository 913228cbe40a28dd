"""Batches on the worker side: the aggregate run, and starting it when the last item ends.

``aggregate(batch_id)`` (RQ task ``api_schema.chain.AGGREGATE_TASK``) reads each item's
``evaluate/metrics.json`` (from the artifact store when it is remote, as ``worker.sync``
does), calls the report writer (``DM4D_REPORT_WRITER``, default
``worker.report:write_report``, imported when the run starts) into
``<data>/batches/<id>/``, uploads the files to the batch store when it is remote, and
commits the batch (``AGGREGATE_COMMIT_LUA``: once; the batch ends ``completed``, or stays
``canceled``) with its final event.

Exactly once: a run is enqueued only by whoever wins ``AGGREGATE_CLAIM_LUA`` (every item
terminal, no report, the guard empty or naming a lost run), a run holds the batch's lease
while it works, and the commit is refused when a report exists. ``after_item_terminal``
is called wherever this worker ends an item's job; the API's maintenance loop re-claims a
batch whose run was lost (its worker was killed) or never enqueued.
"""

from __future__ import annotations

import importlib
import json
import logging
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import redis
from rq import Queue
from rq.serializers import JSONSerializer

from api_schema.batches import (
    AGGREGATE_COMMIT_LUA,
    BatchRecord,
    BatchState,
    BatchStatusEvent,
    aggregate_claim_args,
    encode_batch_event,
    summarize,
)
from api_schema.blobstore import BlobStore, check_key
from api_schema.chain import (
    aggregate_call,
    batch_queue_name,
    queue_name,
)
from api_schema.store import EVENTS_MAXLEN, JobRecord, utcnow
from worker.lease import Lease, LeaseBusy
from worker.settings import WorkerSettings
from worker.store import WorkerStore, store_for

log = logging.getLogger(__name__)
METRICS_FILE = "evaluate/metrics.json"
REPORT_FILES = {"json": "report.json", "html": "report.html", "csv": "report.csv"}


def aggregate(batch_id: str) -> dict[str, Any]:
    """RQ entry point."""
    settings = WorkerSettings()
    return Aggregator(settings, store_for(settings)).run(batch_id)


def get_batch(store: WorkerStore, batch_id: str) -> BatchRecord | None:
    raw: Any = store.r.hgetall(store.keys.batch(batch_id))
    return BatchRecord.from_hash(raw) if raw else None


def claim(store: WorkerStore, batch_id: str, expected: str = "") -> str | None:
    """Win the batch's next aggregate run (``AGGREGATE_CLAIM_LUA``); its RQ id or None."""
    res = store.r.eval(*aggregate_claim_args(store.keys, batch_id, expected))
    return str(res) if res else None


def enqueue_aggregate(
    conn: redis.Redis, settings: WorkerSettings, batch_id: str, rq_id: str
) -> None:
    """Enqueue a claimed aggregate run on the cpu batch queue."""
    q = Queue(
        batch_queue_name(queue_name(settings.queue, "cpu")),
        connection=conn,
        serializer=JSONSerializer,
    )
    q.enqueue_call(**aggregate_call(batch_id, rq_id))


def after_item_terminal(
    store: WorkerStore, settings: WorkerSettings, rec: JobRecord, conn: redis.Redis | None = None
) -> None:
    """An item's job just ended: if it was its batch's last, enqueue the aggregate run.
    Never raises (the maintenance loop catches what a failure here leaves)."""
    if not rec.batch_id:
        return
    try:
        rq_id = claim(store, rec.batch_id)
        if rq_id is None:
            return
        enqueue_aggregate(
            conn or redis.Redis.from_url(settings.redis_url), settings, rec.batch_id, rq_id
        )
        log.info("batch %s: every item ended; aggregate %s enqueued", rec.batch_id, rq_id)
    except (redis.RedisError, OSError) as exc:
        log.warning("batch %s: could not enqueue the aggregate: %s", rec.batch_id, exc)


class Aggregator:
    def __init__(self, settings: WorkerSettings, store: WorkerStore) -> None:
        self.settings = settings
        self.store = store

    @property
    def jobs_blobs(self) -> BlobStore:
        return self.settings.open_store(self.settings.jobs_dir)

    @property
    def batch_blobs(self) -> BlobStore:
        return self.settings.open_store(self.settings.batches_dir)

    def run(self, batch_id: str) -> dict[str, Any]:
        rec = get_batch(self.store, batch_id)
        if rec is None:
            return {"skipped": "deleted"}
        if rec.report:
            return {"skipped": "done"}
        lease = Lease(self.store, batch_id, self.settings.lease_ttl_s)
        try:
            lease.acquire(wait_s=2 * self.settings.lease_ttl_s)
        except LeaseBusy:
            return {"skipped": "another aggregate run holds the batch"}
        try:
            return self._run(batch_id)
        finally:
            lease.release()

    def _run(self, batch_id: str) -> dict[str, Any]:
        rec = get_batch(self.store, batch_id)  # again, under the lease
        if rec is None:
            return {"skipped": "deleted"}
        if rec.report:
            return {"skipped": "done"}
        items: list[dict[str, Any]] = []
        for it in rec.items:
            job = self.store.get(it.job_id)
            items.append(
                {
                    "item": it.item,
                    "variant": it.variant,
                    "job_id": it.job_id,
                    "state": job.state.value if job else "deleted",
                    "error": (job.error.message if job and job.error else None),
                    "metrics": self._metrics(it.job_id),
                }
            )
        now = utcnow()
        batch = {
            "id": rec.id,
            "name": rec.name,
            "layout": rec.layout,
            "vary": rec.vary,
            "options": rec.options,
            "created_at": rec.created_at.isoformat(),
            "finished_at": now.isoformat(),
        }
        out_dir = self.settings.batches_dir / rec.id
        out_dir.mkdir(parents=True, exist_ok=True)
        write_report = load_report_writer(self.settings.report_writer)
        write_report(batch, items, out_dir, self._thumb)
        blobs = self.batch_blobs
        report = {}
        for fmt, name in REPORT_FILES.items():
            if not (out_dir / name).is_file():
                raise FileNotFoundError(f"the report writer wrote no {name}")
            if blobs.remote:
                blobs.put_file(f"{rec.id}/{name}", out_dir / name)
            report[fmt] = name
        summary = summarize(items)
        event = BatchStatusEvent(
            batch_id=rec.id,
            time=now,
            state=BatchState.completed,
            final=True,
            aggregate=summary,
            report=report,
        )
        k = self.store.keys
        eid = self.store.r.eval(
            AGGREGATE_COMMIT_LUA,
            3,
            k.batch(rec.id),
            k.batch_events(rec.id),
            k.open_batches(),
            json.dumps(report),
            json.dumps(summary),
            now.isoformat(),
            encode_batch_event(event)[1],
            str(EVENTS_MAXLEN),
            rec.id,
        )
        if not eid:
            if get_batch(self.store, rec.id) is None:  # deleted meanwhile: leave nothing
                shutil.rmtree(out_dir, ignore_errors=True)
            return {"skipped": "committed by another run"}
        log.info("batch %s: report written (%d items)", rec.id, len(items))
        return {"report": report, "items": len(items)}

    def _local(self, job_id: str, rel: str) -> Path | None:
        """The job's file ``rel`` on this disk (downloaded from a remote store), or None."""
        check_key(rel)
        path = self.settings.jobs_dir / job_id / rel
        blobs = self.jobs_blobs
        if blobs.remote:
            info = blobs.stat(f"{job_id}/{rel}")
            if info is None:
                return None
            blobs.get_file(f"{job_id}/{rel}", path)
        return path if path.is_file() else None

    def _metrics(self, job_id: str) -> dict[str, Any] | None:
        try:
            path = self._local(job_id, METRICS_FILE)
            if path is None:
                return None
            data = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            log.warning("job %s: unreadable %s: %s", job_id, METRICS_FILE, exc)
            return None
        return data if isinstance(data, dict) else None

    def _thumb(self, job_id: str, rel: str) -> bytes | None:
        try:
            path = self._local(job_id, rel)
            return path.read_bytes() if path is not None else None
        except (OSError, ValueError):
            return None


def load_report_writer(spec: str) -> Callable[..., Any]:
    """The ``module:function`` that writes a batch's report files."""
    module, _, attr = spec.partition(":")
    fn: Callable[..., Any] = getattr(importlib.import_module(module), attr)
    return fn
