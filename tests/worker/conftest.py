"""Worker unit-test fixtures: a fakeredis store (with Lua, via lupa), a job record with
an input in a temporary data folder, and stub-stage settings."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from dm4d_stub_runner import SPEC

from api_schema import InputInfo, JobOptions, JobState, StatusEvent
from api_schema.store import JobRecord, Keys, encode_event, new_job_id, utcnow
from worker.settings import WorkerSettings
from worker.store import WorkerStore


@pytest.fixture
def store() -> Iterator[WorkerStore]:
    fakeredis = pytest.importorskip("fakeredis")
    pytest.importorskip("lupa")
    r = fakeredis.FakeRedis(decode_responses=True)
    yield WorkerStore(r, Keys())
    r.flushall()


@pytest.fixture
def settings(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> WorkerSettings:
    monkeypatch.setenv("DM4D_STUB_STEPS", "3")
    monkeypatch.setenv("DM4D_STUB_STEP_S", "0")
    return WorkerSettings(
        data_dir=tmp_path / "data",
        stage_runner=SPEC,
        progress_interval_s=0.0,
        stop_poll_s=0.0,
        lease_ttl_s=1.0,
    )


def make_job(
    store: WorkerStore, settings: WorkerSettings, stages: list[str] | None = None, **options: object
) -> JobRecord:
    jid = new_job_id()
    now = utcnow()
    rec = JobRecord(
        id=jid,
        owner="alice",
        stages=stages or ["preprocess", "coarse", "refine", "tracks", "dynamic", "export"],
        options=JobOptions(**options),  # type: ignore[arg-type]
        input=InputInfo(
            filename="clip.mp4", size_bytes=3, kind="video", frames=4, width=8, height=8
        ),
        created_at=now,
        updated_at=now,
    )
    k = store.keys
    store.r.hset(k.job(jid), mapping=rec.to_hash())  # type: ignore[arg-type]
    store.r.sadd(k.active(), jid)
    store.r.sadd(k.owner_active("alice"), jid)
    store.r.hincrby(k.stats(), JobState.queued.value, 1)
    etype, data = encode_event(StatusEvent(job_id=jid, time=now, state=JobState.queued))
    store.r.xadd(k.events(jid), {"type": etype, "data": data})
    inp = settings.jobs_dir / jid / "input"
    inp.mkdir(parents=True)
    (inp / "clip.mp4").write_bytes(b"abc")
    return rec


@pytest.fixture
def job_factory(store: WorkerStore, settings: WorkerSettings):  # type: ignore[no-untyped-def]
    def make(**kw: object) -> JobRecord:
        return make_job(store, settings, **kw)  # type: ignore[arg-type]

    return make
