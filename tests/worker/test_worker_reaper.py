"""The reaper on fakeredis: abandoned stages are retried through RQ's registry cleanup and
our failure callback; a stage that ignores a cancel is stopped after the grace period."""

from __future__ import annotations

import time
from typing import Any

import pytest
from rq import Queue, Retry
from rq.callbacks import Callback
from rq.job import Job, JobStatus
from rq.registry import StartedJobRegistry
from rq.serializers import JSONSerializer

from api_schema import JobState
from api_schema.store import encode_fields
from worker import store as store_mod
from worker.reaper import Reaper
from worker.settings import WorkerSettings
from worker.store import WorkerStore


@pytest.fixture
def raw(store: WorkerStore) -> Any:
    import fakeredis

    # the same fake server, bytes responses (what RQ needs)
    return fakeredis.FakeRedis(server=store.r.connection_pool.connection_kwargs["server"])


def test_abandoned_stage_is_requeued_then_failed_when_retries_run_out(
    store: WorkerStore,
    settings: WorkerSettings,
    job_factory: Any,
    raw: Any,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(store_mod, "store_for", lambda s: store)  # the callback's store
    import worker.tasks

    monkeypatch.setattr(worker.tasks, "store_for", lambda s: store)
    rec = job_factory()
    store.transition(rec, JobState.running, "*", None)
    q = Queue("dm4d", connection=raw, serializer=JSONSerializer)
    job = q.enqueue_call(
        "worker.tasks.run_stage",
        args=(rec.id, "coarse"),
        job_id="dm4d-x-g1-coarse",
        retry=Retry(max=1),
        on_failure=Callback("worker.tasks.on_stage_failure"),
    )
    reaper = Reaper(settings, conn=raw, store=store)

    def start_and_abandon() -> None:
        q.pop_job_id()  # a worker took it ...
        job.set_status(JobStatus.STARTED)
        reg = StartedJobRegistry(queue=q)
        raw.zadd(reg.key, {f"{job.id}:exec1": time.time() - 1})  # ... and stopped heartbeating

    start_and_abandon()
    reaper.tick()
    job.refresh()
    assert job.get_status() == JobStatus.QUEUED and job.retries_left == 0
    assert q.job_ids == [job.id]
    assert store.get(rec.id).last_failure == "worker_lost"  # type: ignore[union-attr]
    start_and_abandon()
    reaper.tick()
    final = store.get(rec.id)
    assert final is not None and final.state == JobState.failed
    assert final.error is not None and final.error.code == "worker_lost"


def test_ignored_cancel_is_enforced_after_the_grace_period(
    store: WorkerStore, settings: WorkerSettings, job_factory: Any, raw: Any
) -> None:
    rec = job_factory()
    store.transition(rec, JobState.running, "*", None)
    fresh = settings.model_copy(update={"cancel_grace_s": 30.0})
    now = time.time()
    store.r.hset(
        store.keys.job(rec.id),
        mapping=encode_fields({"cancel_requested": True, "cancel_requested_at": now - 10}),
    )
    Reaper(fresh, conn=raw, store=store).tick()
    assert store.get(rec.id).state == JobState.running  # type: ignore[union-attr]  # still in grace
    store.r.hset(store.keys.job(rec.id), "cancel_requested_at", str(now - 60))
    Reaper(fresh, conn=raw, store=store).tick()
    assert store.get(rec.id).state == JobState.canceled  # type: ignore[union-attr]
    assert Job.exists("nope", connection=raw) is False
