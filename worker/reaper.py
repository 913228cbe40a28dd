"""The reaper: one small process beside the workers (``dm4d worker --reaper``).

Every ``reaper_interval_s`` it

- calls ``StartedJobRegistry.cleanup()``: a stage whose worker stopped heartbeating is
  retried (RQ ``Retry``) or failed, and our failure callback records which;
- does the RQ scheduler's work (stage retries with an interval are *scheduled*, and only
  a scheduler enqueues them when due);
- enforces cancels: a stage that ignored its job's cancel flag for ``cancel_grace_s`` is
  killed (RQ stop-job command) and the job is marked ``canceled``.
"""

from __future__ import annotations

import logging
import threading
import time

import redis
from rq import Queue
from rq.command import send_stop_job_command
from rq.exceptions import InvalidJobOperation, NoSuchJobError
from rq.job import Job, JobStatus
from rq.registry import StartedJobRegistry
from rq.scheduler import RQScheduler

from api_schema import JobState
from worker.rq_glue import JSONRetrySerializer, cancel_pending
from worker.settings import WorkerSettings
from worker.store import WorkerStore, store_for

log = logging.getLogger(__name__)


class Reaper:
    def __init__(
        self,
        settings: WorkerSettings,
        conn: redis.Redis | None = None,
        store: WorkerStore | None = None,
    ) -> None:
        self.settings = settings
        self.conn = conn or redis.Redis.from_url(settings.redis_url)
        self.store: WorkerStore = store or store_for(settings)
        self.queues = [
            Queue(name, connection=self.conn, serializer=JSONRetrySerializer)
            for name in settings.reaped_queues
        ]
        self.registries = [StartedJobRegistry(queue=q) for q in self.queues]
        self.scheduler = RQScheduler(
            settings.reaped_queues, connection=self.conn, serializer=JSONRetrySerializer
        )
        self.ticks = 0

    def tick(self) -> None:
        for registry in self.registries:
            registry.cleanup()
        for q in self.queues:
            # RQ leaves a next stage "ready" (not queued) when its enqueue loses a race
            # (workers ending stages of one queue at once: "changed while enqueueing;
            # skipping for now") until a worker's 10-minute maintenance; enqueue it now
            q.ready_job_registry.cleanup()
        if not self.scheduler.acquired_locks or self.ticks % 10 == 0:
            self.scheduler.acquire_locks()
        if self.scheduler.acquired_locks:
            self.scheduler.enqueue_scheduled_jobs()
        self._enforce_cancels()
        self.ticks += 1

    def _enforce_cancels(self) -> None:
        now = time.time()
        for job_id in self.store.r.smembers(self.store.keys.active()):  # type: ignore[union-attr]
            rec = self.store.get(str(job_id))
            if rec is None or not rec.cancel_requested or rec.cancel_requested_at is None:
                continue
            if now - rec.cancel_requested_at < self.settings.cancel_grace_s:
                continue
            for rid in rec.rq_ids:
                try:
                    job = Job.fetch(rid, connection=self.conn, serializer=JSONRetrySerializer)
                    if job.get_status() == JobStatus.STARTED:
                        send_stop_job_command(self.conn, rid, serializer=JSONRetrySerializer)
                except (NoSuchJobError, InvalidJobOperation):
                    continue
            cancel_pending(self.conn, rec.rq_ids, self.settings)
            if self.store.finish(rec, JobState.canceled, rec.stage):
                log.warning(
                    "job %s ignored its cancel for %.0f s; stopped",
                    rec.id,
                    now - rec.cancel_requested_at,
                )

    def run(self, stop: threading.Event) -> None:
        log.info(
            "reaper on queues %s every %.1f s",
            ",".join(self.settings.reaped_queues),
            self.settings.reaper_interval_s,
        )
        while not stop.is_set():
            t0 = time.monotonic()
            try:
                self.tick()
            except (redis.RedisError, OSError) as exc:
                log.warning("reaper tick failed: %s", exc)
            stop.wait(max(0.0, self.settings.reaper_interval_s - (time.monotonic() - t0)))
        if self.scheduler.acquired_locks:
            self.scheduler.release_locks()
