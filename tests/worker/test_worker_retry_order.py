"""A retried stage goes to the front of the queue (real redis-server, RQ's own retry
paths): abandoned by a dead worker (the reaper's registry cleanup; immediate and
scheduled retries), raised in the work-horse, requeued after a warm shutdown. Each case
queues two other jobs' stages first and checks the queue order afterwards."""

from __future__ import annotations

import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import redis
from rq import Queue
from rq.job import Job, JobStatus
from rq.registry import StartedJobRegistry
from rq.serializers import JSONSerializer

from service.embedded import RedisServer, find_redis_server, free_port
from service.queueing import enqueue_chain, stage_retry
from service.settings import ServiceSettings
from worker.reaper import Reaper
from worker.rq_glue import make_worker
from worker.settings import WorkerSettings
from worker.tasks import REQUEUE

pytestmark = pytest.mark.redis
STAGES = ["preprocess", "coarse"]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RedisServer]:
    if find_redis_server() is None:
        pytest.skip("needs a redis-server binary")
    srv = RedisServer(tmp_path_factory.mktemp("redis"), port=free_port()).start()
    yield srv
    srv.stop()


@pytest.fixture
def conn(server: RedisServer, monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Iterator[Any]:
    r = redis.Redis.from_url(server.url)
    r.flushall()
    # the failure callback (worker.tasks.on_stage_failure) reads its settings from here
    monkeypatch.setenv("REDIS_URL", server.url)
    monkeypatch.setenv("DM4D_DATA_DIR", str(tmp_path / "data"))
    yield r
    r.close()


def service_settings(url: str, intervals: list[int]) -> ServiceSettings:
    return ServiceSettings(
        mode="development",
        redis_url=url,
        api_keys=["alice:alice-secret-key-000001"],
        retry_max=3,
        retry_intervals=intervals,
    )


def chains(conn: Any, settings: ServiceSettings) -> tuple[Queue, list[str]]:
    """Job A's first stage, then B's and C's: the queue is [A, B, C]."""
    q = Queue(settings.queue, connection=conn, serializer=JSONSerializer)
    firsts = [enqueue_chain(conn, settings, jid, STAGES, 1)[0] for jid in ("aaa", "bbb", "ccc")]
    assert q.job_ids == firsts
    return q, firsts


def abandon(conn: Any, q: Queue, rq_id: str) -> None:
    """A worker took the stage and died: started, and its execution stopped heartbeating."""
    assert q.pop_job_id() == rq_id
    Job.fetch(rq_id, connection=conn, serializer=JSONSerializer).set_status(JobStatus.STARTED)
    conn.zadd(StartedJobRegistry(queue=q).key, {f"{rq_id}:exec1": time.time() - 1})


def test_stage_retry_policy_asks_for_the_front() -> None:
    settings = ServiceSettings(mode="development", api_keys=["alice:alice-secret-key-000001"])
    assert stage_retry(settings).enqueue_at_front is True
    assert REQUEUE.enqueue_at_front is True  # a warm shutdown's requeue, too


@pytest.mark.parametrize("interval", [0, 1])
def test_abandoned_stage_is_retried_before_other_jobs(
    conn: Any, server: RedisServer, tmp_path: Path, interval: int
) -> None:
    settings = service_settings(server.url, [interval])
    q, (a, b, c) = chains(conn, settings)
    abandon(conn, q, a)
    assert q.job_ids == [b, c]
    reaper = Reaper(WorkerSettings(redis_url=server.url, data_dir=tmp_path / "data"), conn=conn)
    reaper.tick()  # StartedJobRegistry.cleanup(): retries the stage (or schedules it)
    if interval:
        assert q.job_ids == [b, c]  # scheduled, not yet due
        time.sleep(interval + 0.1)
        reaper.tick()  # the reaper's scheduler enqueues it when due
    assert q.job_ids == [a, b, c], "the retried stage went behind the other jobs"
    job = Job.fetch(a, connection=conn, serializer=JSONSerializer)
    assert job.get_status() == JobStatus.QUEUED and job.retries_left == 2


def test_stage_that_raised_in_the_horse_is_retried_first(
    conn: Any, server: RedisServer, tmp_path: Path
) -> None:
    settings = service_settings(server.url, [0])
    q = Queue(settings.queue, connection=conn, serializer=JSONSerializer)
    # a stage whose function raises (operator.truediv(1, 0)); then two other jobs' stages
    failing = q.enqueue_call("operator.truediv", args=(1, 0), retry=stage_retry(settings))
    others = [enqueue_chain(conn, settings, jid, STAGES, 1)[0] for jid in ("bbb", "ccc")]
    w = make_worker(WorkerSettings(redis_url=server.url, data_dir=tmp_path / "data"), conn)
    w.work(burst=True, max_jobs=1)  # forks a horse, which raises; RQ retries the job
    assert q.job_ids == [failing.id, *others]
    failing.refresh()
    assert failing.retries_left == 2
