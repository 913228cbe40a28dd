"""Retention: the operator's limits on how long a finished job's files stay in the
artifact store (the job folder, or S3 objects: ``api_schema.blobstore``).

``DM4D_RETAIN_INPUTS_S`` (the upload under ``input/``), ``DM4D_RETAIN_INTERMEDIATES_S``
(every other file the stages wrote: checkpoints, stage folders, previews) and
``DM4D_RETAIN_OUTPUTS_S`` (the final results of ``JobPublic.outputs``) count from the
moment the job ended; unset keeps the class forever. The sweeper (run by
``service.maintenance``) finds due jobs in ``Keys.finished`` (terminal jobs by end time,
kept by the state-transition script), deletes the files, drops their artifact entries
and records in the job's ``expired`` what went and when, so the job says what is gone
(``JobPublic.retention.deleted``) and a download of a deleted file answers 410
``artifact_expired``. The record and the event history stay until the job is deleted.
"""

from __future__ import annotations

import json
import logging
import time
from datetime import UTC, datetime

from fastapi.concurrency import run_in_threadpool

from api_schema.blobstore import BlobStore
from api_schema.jobs import OUTPUT_ARTIFACTS, RetentionClass
from api_schema.store import JobRecord
from service.blobs import store_of
from service.state import AppState

log = logging.getLogger(__name__)
OUTPUT_FILES = frozenset(OUTPUT_ARTIFACTS.values())


def retention_limits(st: AppState) -> dict[RetentionClass, int]:
    s = st.settings
    limits: dict[RetentionClass, int | None] = {
        "inputs": s.retain_inputs_s,
        "intermediates": s.retain_intermediates_s,
        "outputs": s.retain_outputs_s,
    }
    return {c: v for c, v in limits.items() if v is not None}


def classify(name: str) -> RetentionClass:
    """The retention class of a path relative to the job folder."""
    if name == "input" or name.startswith("input/"):
        return "inputs"
    return "outputs" if name in OUTPUT_FILES else "intermediates"


def delete_class(blobs: BlobStore, job_id: str, cls: RetentionClass) -> list[str]:
    """Delete the files of one class of a job from the store; their relative names."""
    found = [b.key for b in blobs.list_prefix(f"{job_id}/")]
    doomed = [k for k in found if classify(k.split("/", 1)[1]) == cls]
    blobs.delete(doomed)
    return sorted(k.split("/", 1)[1] for k in doomed)


async def sweep(st: AppState, now: float | None = None) -> dict[str, list[RetentionClass]]:
    """Delete what is due; job id -> the classes deleted now."""
    now = time.time() if now is None else now
    limits = retention_limits(st)
    if not limits:
        return {}
    k = st.store.keys
    due_ids = await st.store.r.zrangebyscore(k.finished(), "-inf", now - min(limits.values()))
    done: dict[str, list[RetentionClass]] = {}
    for job_id in (str(i) for i in due_ids):
        rec = await st.store.get(job_id)
        if rec is None or not rec.state.terminal or rec.finished_at is None:
            await st.store.r.zrem(k.finished(), job_id)
            continue
        classes = await _sweep_job(st, rec, limits, now)
        if classes:
            done[job_id] = classes
    return done


async def _sweep_job(
    st: AppState, rec: JobRecord, limits: dict[RetentionClass, int], now: float
) -> list[RetentionClass]:
    if rec.finished_at is None:
        return []
    ended = rec.finished_at.timestamp()
    expired = dict(rec.expired or {})
    due = [c for c, ttl in limits.items() if c not in expired and ended + ttl <= now]
    k = st.store.keys
    for cls in due:
        gone = await run_in_threadpool(delete_class, store_of(st), rec.id, cls)
        keys = await st.store.r.hkeys(k.artifacts(rec.id))
        names = [str(n) for n in keys if classify(str(n)) == cls]
        if names:
            await st.store.r.hdel(k.artifacts(rec.id), *names)
        expired[cls] = datetime.fromtimestamp(now, UTC)
        log.info("retention: job %s lost its %s (%d files)", rec.id, cls, len(gone))
    if due:
        values = {c: t.isoformat() for c, t in expired.items()}
        await st.store.r.hset(k.job(rec.id), "expired", json.dumps(values))
    if all(c in expired for c in limits):
        await st.store.r.zrem(k.finished(), rec.id)
    return due
