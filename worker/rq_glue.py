"""RQ specifics: the worker class, the serializer, cancelling the rest of a chain.

``Dm4dWorker`` differs from ``rq.Worker`` in three ways:

- a started stage's registry entry expires ``heartbeat_s + heartbeat_grace_s`` after its
  last heartbeat (stock RQ adds 60 s), so the reaper's ``StartedJobRegistry.cleanup()``
  sees a dead worker's stage within seconds;
- the work-horse asks the kernel to SIGKILL it when the worker process dies
  (``prctl(PR_SET_PDEATHSIG)``): RQ puts the horse in its own process group, so killing
  the worker's group would otherwise leave it running beside the retry;
- a warm shutdown (first SIGTERM/SIGINT) is forwarded to the horse, which stops at the
  next step, checkpoints and returns ``rq.Retry`` so the stage is requeued;
- it rides out a Redis restart: stock RQ's work loop quits on a connection error that
  reaches it outside the idle dequeue (a heartbeat while a horse runs, the bookkeeping
  after the horse), so a worker that was busy when Redis died exited. Here those errors
  are logged and the worker waits for Redis with exponential backoff (up to
  ``redis_retry_max_s`` between tries) and carries on. A stage whose horse died of the
  outage stays ``started`` in RQ; once its execution stops heartbeating the reaper
  requeues it (front of the queue) and it resumes from its checkpoint.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import time
from collections.abc import Callable
from typing import Any

import redis
from rq import Queue, Retry, Worker
from rq.job import Job

from api_schema import chain
from api_schema.procs import load_prctl, set_parent_death_signal
from worker.settings import WorkerSettings
from worker.signals import request_shutdown

log = logging.getLogger(__name__)

# what a lost or restarting Redis raises (redis-py's TimeoutError is no ConnectionError)
REDIS_DOWN = (redis.ConnectionError, redis.TimeoutError)


class WorkHorseKilled(Exception):
    """The work-horse died while its worker lived (e.g. the OOM killer)."""


def _encode(obj: Any) -> Any:
    if isinstance(obj, Retry):
        return {"__rq_retry__": {"max": obj.max, "intervals": list(obj.intervals)}}
    raise TypeError(f"cannot serialize {type(obj).__name__}")


class JSONRetrySerializer:
    """rq's JSON serializer plus ``rq.Retry`` return values (a requeue after shutdown).
    Plain JSON on the wire, so jobs enqueued with ``rq.serializers.JSONSerializer`` by the
    service load unchanged."""

    @staticmethod
    def dumps(obj: Any) -> bytes:
        return json.dumps(obj, default=_encode).encode("utf-8")

    @staticmethod
    def loads(data: bytes) -> Any:
        return json.loads(data.decode("utf-8"))


def die_with_parent(expected_parent: int) -> None:
    """SIGKILL this process when its parent dies (Linux); exit now if it already has."""
    problem = set_parent_death_signal(signal.SIGKILL)
    if problem and sys.platform.startswith("linux"):
        log.warning("%s", problem)
    if os.getppid() != expected_parent:  # the parent died before prctl took effect
        os._exit(1)


class Dm4dWorker(Worker):
    heartbeat_grace_s = 4
    # longest wait between two reconnect attempts (also caps RQ's idle dequeue backoff)
    redis_retry_max_s = 5.0
    max_connection_wait_time = 5.0
    # on_horse_killed(job, ret_val), after rq's own handling; make_worker sets it per
    # instance (worker.tasks.record_killed_horse), so this module never imports the tasks
    on_horse_killed: Callable[[Job, Any], None] | None = None

    def get_heartbeat_ttl(self, job: Job, working_time: float = 0.0) -> int:
        return int(self.job_monitoring_interval + self.heartbeat_grace_s)

    def setup_work_horse_signals(self) -> None:
        super().setup_work_horse_signals()
        die_with_parent(self._parent_pid)
        signal.signal(signal.SIGTERM, request_shutdown)

    def fork_work_horse(self, job: Job, queue: Queue) -> None:
        self._parent_pid = os.getpid()
        super().fork_work_horse(job, queue)

    def subscribe(self) -> None:
        # As rq's, but the pubsub thread wakes every second instead of every 60 s: rq's
        # unsubscribe() joins that thread without a timeout, and with redis-py 8 an
        # unsubscribed thread sleeps its full period first, so shutdown could hang 60 s.
        self.pubsub = self.connection.pubsub()
        self.pubsub.subscribe(**{self.pubsub_channel_name: self.handle_payload})
        self.pubsub_thread = self.pubsub.run_in_thread(  # type: ignore[assignment]
            sleep_time=1.0, daemon=True, exception_handler=self._pubsub_exception_handler
        )

    def handle_warm_shutdown_request(self) -> None:
        super().handle_warm_shutdown_request()
        if self.horse_pid:
            try:
                os.kill(self.horse_pid, signal.SIGTERM)
            except ProcessLookupError:
                pass

    # -- riding out a Redis restart ---------------------------------------------------
    _redis_lost_at: float | None = None

    def _lost_redis(self, what: str, exc: BaseException) -> None:
        """Log the first failure of an outage as a warning, the rest at debug level."""
        if self._redis_lost_at is None:
            self._redis_lost_at = time.monotonic()
            log.warning("worker %s lost Redis (%s: %s); reconnecting", self.name, what, exc)
        else:
            log.debug("worker %s: %s failed again: %s", self.name, what, exc)

    def _redis_back(self) -> None:
        """After an outage: register again if the worker's key is gone (an outage longer
        than its TTL, or a Redis that lost its data), then say how long it took."""
        if self._redis_lost_at is None:
            return
        if not self.connection.exists(self.key):
            self.register_birth()
        log.warning(
            "worker %s: Redis is back after %.1f s",
            self.name,
            time.monotonic() - self._redis_lost_at,
        )
        self._redis_lost_at = None

    def wait_for_redis(self, what: str, exc: BaseException) -> None:
        """Block until Redis answers again (exponential backoff from 0.1 s up to
        ``redis_retry_max_s``), or until a shutdown was requested."""
        self._lost_redis(what, exc)
        delay = 0.1
        while not self._stop_requested:
            time.sleep(delay)
            try:
                self.connection.ping()
                self._redis_back()
                return
            except REDIS_DOWN:
                delay = min(delay * 2, self.redis_retry_max_s)

    def execute_job(self, job: Job, queue: Queue) -> None:
        try:
            super().execute_job(job, queue)
        except REDIS_DOWN as exc:
            # From the bookkeeping before the fork or after the horse ended (heartbeats
            # while it runs are caught below). A horse still running here would run
            # beside the next job: stop it; the reaper requeues its stage.
            if self.horse_pid:
                log.warning("worker %s: stopping the horse of %s", self.name, job.id)
                self.kill_horse(signal.SIGKILL)
                self.wait_for_horse()
                self._horse_pid = 0
            self.wait_for_redis(f"running {job.id}", exc)

    def maintain_heartbeats(self, job: Job, execution: Any) -> None:
        try:
            super().maintain_heartbeats(job, execution)
        except REDIS_DOWN as exc:  # keep monitoring the horse; the next period retries
            self._lost_redis(f"heartbeat of {job.id}", exc)

    def heartbeat(self, timeout: int | None = None, pipeline: Any = None) -> None:
        if pipeline is not None:  # queued on a pipeline: it fails (or not) at execute()
            super().heartbeat(timeout, pipeline=pipeline)
            return
        try:
            self._redis_back()
            super().heartbeat(timeout)
        except REDIS_DOWN as exc:
            self._lost_redis("heartbeat", exc)

    def check_for_suspension(self, burst: bool) -> None:
        try:
            super().check_for_suspension(burst)
        except REDIS_DOWN as exc:
            self.wait_for_redis("suspension check", exc)

    def run_maintenance_tasks(self) -> None:
        try:
            super().run_maintenance_tasks()
        except REDIS_DOWN as exc:  # retried on the next loop; the dequeue backs off
            self._lost_redis("maintenance", exc)

    def set_shutdown_requested_date(self) -> None:
        try:  # runs in the signal handler: a shutdown during an outage must still work
            super().set_shutdown_requested_date()
        except REDIS_DOWN as exc:
            self._lost_redis("recording the shutdown request", exc)

    def teardown(self) -> None:
        try:
            super().teardown()
        except REDIS_DOWN as exc:  # the registration expires by its TTL instead
            log.warning("worker %s: could not unregister: %s", self.name, exc)

    def handle_work_horse_killed(self, job: Job, retpid: Any, ret_val: Any, rusage: Any) -> None:
        super().handle_work_horse_killed(job, retpid, ret_val, rusage)
        if self.on_horse_killed is None:
            return
        try:
            self.on_horse_killed(job, ret_val)
        except Exception:
            log.exception("recording the killed horse of %s failed", job.id)


def wait_for_redis(conn: redis.Redis, max_delay_s: float) -> None:
    """Block until ``conn`` answers a ping (exponential backoff from 0.1 s up to
    ``max_delay_s``): a worker started while Redis is down waits instead of exiting."""
    delay, t0, warned = 0.1, time.monotonic(), False
    while True:
        try:
            conn.ping()
        except REDIS_DOWN as exc:
            if not warned:
                log.warning("Redis is not answering (%s); waiting for it", exc)
                warned = True
            time.sleep(delay)
            delay = min(delay * 2, max_delay_s)
            continue
        if warned:
            log.warning("Redis answered after %.1f s", time.monotonic() - t0)
        return


def make_worker(
    settings: WorkerSettings,
    conn: redis.Redis,
    name: str | None = None,
    on_horse_killed: Callable[[Job, Any], None] | None = None,
) -> Dm4dWorker:
    load_prctl()  # resolved before the forks: each work-horse only calls it
    Dm4dWorker.heartbeat_grace_s = settings.heartbeat_grace_s
    Dm4dWorker.redis_retry_max_s = settings.redis_retry_max_s
    Dm4dWorker.max_connection_wait_time = settings.redis_retry_max_s
    worker = Dm4dWorker(
        settings.listen_queues,  # normal queues first: batches wait behind single jobs
        name=name,
        connection=conn,
        serializer=JSONRetrySerializer,
        worker_ttl=settings.worker_ttl,
        job_monitoring_interval=settings.heartbeat_s,
    )
    worker.on_horse_killed = on_horse_killed  # an instance attribute: not bound to the worker
    return worker


def cancel_pending(conn: redis.Redis | None, rq_ids: list[str], settings: WorkerSettings) -> None:
    """Cancel the chain's RQ jobs that have not started (``api_schema.chain``), on ``conn``
    or a connection to ``settings.redis_url``."""
    if conn is None:
        conn = redis.Redis.from_url(settings.redis_url)
    chain.cancel_pending(conn, rq_ids)
