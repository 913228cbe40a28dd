"""RQ specifics: the worker class, the serializer, cancelling the rest of a chain.

``Dm4dWorker`` differs from ``rq.Worker`` in three ways:

- a started stage's registry entry expires ``heartbeat_s + heartbeat_grace_s`` after its
  last heartbeat (stock RQ adds 60 s), so the reaper's ``StartedJobRegistry.cleanup()``
  sees a dead worker's stage within seconds;
- the work-horse asks the kernel to SIGKILL it when the worker process dies
  (``prctl(PR_SET_PDEATHSIG)``): RQ puts the horse in its own process group, so killing
  the worker's group would otherwise leave it running beside the retry;
- a warm shutdown (first SIGTERM/SIGINT) is forwarded to the horse, which stops at the
  next step, checkpoints and returns ``rq.Retry`` so the stage is requeued.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
from collections.abc import Callable
from typing import Any

import redis
from rq import Queue, Retry, Worker
from rq.job import Job

from api_schema import chain
from api_schema.procs import set_parent_death_signal
from worker.settings import WorkerSettings
from worker.signals import request_shutdown

log = logging.getLogger(__name__)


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

    def handle_work_horse_killed(self, job: Job, retpid: Any, ret_val: Any, rusage: Any) -> None:
        super().handle_work_horse_killed(job, retpid, ret_val, rusage)
        if self.on_horse_killed is None:
            return
        try:
            self.on_horse_killed(job, ret_val)
        except Exception:
            log.exception("recording the killed horse of %s failed", job.id)


def make_worker(
    settings: WorkerSettings,
    conn: redis.Redis,
    name: str | None = None,
    on_horse_killed: Callable[[Job, Any], None] | None = None,
) -> Dm4dWorker:
    Dm4dWorker.heartbeat_grace_s = settings.heartbeat_grace_s
    worker = Dm4dWorker(
        [settings.queue],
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
