"""Enqueue and cancel the RQ chain of a job (synchronous; call from a thread).

One RQ job per stage, chained with ``depends_on``, JSON serializer, an explicit
``job_timeout`` per stage and ``Retry(max, interval=[...])``. The function is named by
its dotted path, so the service never imports the worker (or torch).
"""

from __future__ import annotations

import logging
from datetime import UTC, datetime

import redis
from rq import Queue, Retry, Worker
from rq.callbacks import Callback
from rq.job import Job
from rq.serializers import JSONSerializer

from api_schema import WorkerPublic
from api_schema.chain import cancel_pending as cancel_pending  # re-export
from api_schema.chain import job_id_of, rq_job_id
from service.settings import ServiceSettings

log = logging.getLogger(__name__)

TASK = "worker.tasks.run_stage"
FAILURE_CALLBACK = "worker.tasks.on_stage_failure"
RESULT_TTL_S = 7 * 24 * 3600


def enqueue_chain(
    conn: redis.Redis, settings: ServiceSettings, job_id: str, stages: list[str], generation: int
) -> list[str]:
    q = Queue(settings.queue, connection=conn, serializer=JSONSerializer)
    prev: Job | None = None
    ids: list[str] = []
    for stage in stages:
        job = q.enqueue_call(
            TASK,
            args=(job_id, stage),
            timeout=settings.stage_timeout(stage),
            result_ttl=RESULT_TTL_S,
            failure_ttl=RESULT_TTL_S,
            description=f"dm4d job {job_id} stage {stage}",
            depends_on=prev,
            job_id=rq_job_id(job_id, generation, stage),
            retry=Retry(max=settings.retry_max, interval=list(settings.retry_intervals)),
            on_failure=Callback(FAILURE_CALLBACK),
        )
        ids.append(job.id)
        prev = job
    return ids


def queue_length(conn: redis.Redis, settings: ServiceSettings) -> int:
    return int(Queue(settings.queue, connection=conn, serializer=JSONSerializer).count)


def list_workers(conn: redis.Redis, settings: ServiceSettings) -> list[WorkerPublic]:
    q = Queue(settings.queue, connection=conn, serializer=JSONSerializer)
    out = []
    for w in Worker.all(connection=conn, queue=q):
        current = w.get_current_job_id()
        out.append(
            WorkerPublic(
                name=w.name,
                state=str(w.get_state()),
                hostname=w.hostname,
                pid=w.pid,
                queues=w.queue_names(),
                current_job=job_id_of(current) if current else None,
                last_heartbeat=_aware(w.last_heartbeat),
                birth=_aware(w.birth_date),
                successful_jobs=int(w.successful_job_count or 0),
                failed_jobs=int(w.failed_job_count or 0),
            )
        )
    return sorted(out, key=lambda w: w.name)


def _aware(t: datetime | None) -> datetime | None:
    if t is None:
        return None
    return t if t.tzinfo else t.replace(tzinfo=UTC)
