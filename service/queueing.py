"""Enqueue and cancel the RQ chain of a job (synchronous; call from a thread).

One RQ job per stage, chained with ``depends_on``, JSON serializer, an explicit
``job_timeout`` per stage and ``Retry(max, interval=[...], enqueue_at_front=True)``: a
retried stage (its worker died, it raised, the worker shut down) goes to the front of the
queue, so it resumes before the stages of jobs that have not started. The function is
named by its dotted path, so the service never imports the worker (or torch).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from datetime import UTC, datetime
from typing import Any

import redis
from rq import Queue, Retry, Worker
from rq.callbacks import Callback
from rq.job import Job
from rq.serializers import JSONSerializer

from api_schema import WorkerPublic
from api_schema.chain import (
    CAPABILITIES,
    RESULT_TTL_S,
    Capability,
    aggregate_call,
    batch_queue_name,
    job_id_of,
    model_queue_name,
    queue_name,
    rq_job_id,
)
from api_schema.chain import cancel_pending as cancel_pending  # re-export
from service.settings import ServiceSettings

log = logging.getLogger(__name__)

TASK = "worker.tasks.run_stage"
FAILURE_CALLBACK = "worker.tasks.on_stage_failure"


def stage_retry(settings: ServiceSettings) -> Retry:
    """The retry policy of every stage: retried stages go to the front of the queue."""
    return Retry(
        max=settings.retry_max, interval=list(settings.retry_intervals), enqueue_at_front=True
    )


def _queue(
    conn: redis.Redis,
    settings: ServiceSettings,
    cap: str,
    model: str | None = None,
    batch: bool = False,
) -> Queue:
    name = model_queue_name(settings.queue, model) if model else queue_name(settings.queue, cap)
    if batch:
        name = batch_queue_name(name)
    return Queue(name, connection=conn, serializer=JSONSerializer)


def _all_queues(conn: redis.Redis, settings: ServiceSettings) -> list[tuple[str, Queue]]:
    """(label, queue) of every capability and model queue and of their batch twins."""
    out: list[tuple[str, Queue]] = []
    for batch in (False, True):
        tail = "-batch" if batch else ""
        out += [(f"{c}{tail}", _queue(conn, settings, c, batch=batch)) for c in CAPABILITIES]
        out += [
            (f"gpu-{m}{tail}", _queue(conn, settings, "gpu", m, batch))
            for m in settings.model_names
        ]
    return out


def enqueue_chain(
    conn: redis.Redis,
    settings: ServiceSettings,
    job_id: str,
    stages: list[str],
    generation: int,
    preset: str = "preview",
    models: Mapping[str, str] | None = None,
    batch: bool = False,
) -> list[str]:
    """Each stage goes to the queue of its capability (``ServiceSettings.capability``), a
    stage in ``models`` (stage -> guidance model, ``JobOptions.stage_models``) to the queue
    of its model (``<queue>-gpu-<model>``: GPU workers holding it); ``depends_on`` chains
    them across queues. A batch item's stages go to the ``-batch`` twins of those queues
    (``api_schema.chain.batch_queue_name``), which workers serve last."""
    prev: Job | None = None
    ids: list[str] = []
    for stage in stages:
        model = (models or {}).get(stage)
        q = _queue(conn, settings, settings.capability(preset, stage), model, batch)
        job = q.enqueue_call(
            TASK,
            args=(job_id, stage),
            timeout=settings.stage_timeout(stage),
            result_ttl=RESULT_TTL_S,
            failure_ttl=RESULT_TTL_S,
            description=f"dm4d job {job_id} stage {stage}",
            depends_on=prev,
            job_id=rq_job_id(job_id, generation, stage),
            retry=stage_retry(settings),
            on_failure=Callback(FAILURE_CALLBACK),
        )
        ids.append(job.id)
        prev = job
    return ids


def queue_report(
    conn: redis.Redis, settings: ServiceSettings, scan: int = 1000
) -> dict[str, tuple[int, float | None, int]]:
    """Per capability queue, per registered guidance model's queue (``gpu-<model>``) and
    per batch twin of each (``cpu-batch``, ``gpu-batch``, ``gpu-<model>-batch``):
    (stages waiting, seconds the oldest of them has waited, live workers serving it), for
    autoscalers. The age is over the first ``scan`` waiting stages (retries go to the
    front, so the oldest is not always the first)."""
    now = datetime.now(UTC)
    out: dict[str, tuple[int, float | None, int]] = {}
    for label, q in _all_queues(conn, settings):
        ids = q.get_job_ids(0, scan - 1)
        times = [
            _aware(j.enqueued_at)
            for j in Job.fetch_many(ids, connection=conn, serializer=JSONSerializer)
            if j is not None and j.enqueued_at is not None
        ]
        oldest = min((t for t in times if t is not None), default=None)
        age = (now - oldest).total_seconds() if oldest else None
        out[label] = (int(q.count), age, len(Worker.all(connection=conn, queue=q)))
    return out


def serving_workers(
    conn: redis.Redis, settings: ServiceSettings, cap: Capability, model: str | None = None
) -> int:
    """Live workers that take work from the queue of ``cap`` (of guidance ``model``: the
    GPU workers that hold it)."""
    return len(Worker.all(connection=conn, queue=_queue(conn, settings, cap, model)))


def list_workers(conn: redis.Redis, settings: ServiceSettings) -> list[WorkerPublic]:
    found: dict[str, Any] = {}
    for _, q in _all_queues(conn, settings):
        for w in Worker.all(connection=conn, queue=q):
            found.setdefault(w.name, w)
    out = []
    for w in found.values():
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


def forget_worker(conn: redis.Redis, name: str) -> None:
    """Unregister a worker that died without doing so (``dm4d serve`` restarts it under a
    new name), so ``/v1/workers`` does not list it until its key expires."""
    w = Worker.find_by_key(Worker.redis_worker_namespace_prefix + name, connection=conn)
    if w is not None:
        w.register_death()


def release_scheduler_lock(conn: redis.Redis, queue: str, models: Sequence[str] = ()) -> None:
    """Drop the RQ scheduler locks of the capability queues of ``queue``, of the queues of
    guidance ``models`` and of the batch twins of all: a reaper killed with SIGKILL leaves
    them for a minute, and the restarted reaper would not enqueue scheduled retries until
    then. Only for a deployment with one reaper (``dm4d serve``), restarting it."""
    from rq.scheduler import RQScheduler

    names = [queue_name(queue, c) for c in CAPABILITIES]
    names += [model_queue_name(queue, m) for m in models]
    names += [batch_queue_name(n) for n in names]
    conn.delete(*(RQScheduler.get_locking_key(n) for n in names))


PENDING = ("queued", "deferred", "scheduled", "started")


def enqueue_aggregate(
    conn: redis.Redis, settings: ServiceSettings, batch_id: str, rq_id: str
) -> None:
    """Enqueue a batch's aggregate run (``worker.batches.aggregate``) under ``rq_id`` on
    the cpu batch queue; the caller won its claim (``AGGREGATE_CLAIM_LUA``)."""
    _queue(conn, settings, "cpu", batch=True).enqueue_call(**aggregate_call(batch_id, rq_id))


def rq_status(conn: redis.Redis, rq_id: str) -> str | None:
    """The RQ status of a job (queued, started, finished, failed, ...); None if unknown."""
    from rq.exceptions import NoSuchJobError

    try:
        job = Job.fetch(rq_id, connection=conn, serializer=JSONSerializer)
    except NoSuchJobError:
        return None
    status = job.get_status(refresh=False)
    return None if status is None else str(status.value)


def _aware(t: datetime | None) -> datetime | None:
    if t is None:
        return None
    return t if t.tzinfo else t.replace(tzinfo=UTC)
