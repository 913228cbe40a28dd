"""Synchronous job-record and event access for the worker and reaper (layout:
api_schema.store)."""

from __future__ import annotations

import json
import os

import redis
from pydantic import BaseModel

from api_schema import ArtifactPublic, ErrorBody, JobState, StatusEvent
from api_schema.store import (
    LEASE_LUA,
    TRANSITION_LUA,
    JobRecord,
    Keys,
    encode_fields,
    stage_attempt_field,
    transition_argv,
    utcnow,
)
from worker.settings import WorkerSettings


class WorkerStore:
    def __init__(self, r: redis.Redis, keys: Keys) -> None:
        self.r = r
        self.keys = keys
        self._transition = r.register_script(TRANSITION_LUA)
        self._lease = r.register_script(LEASE_LUA)

    def get(self, job_id: str) -> JobRecord | None:
        raw = self.r.hgetall(self.keys.job(job_id))
        return JobRecord.from_hash(raw) if raw else None  # type: ignore[arg-type]

    def transition(
        self,
        rec: JobRecord,
        new_state: JobState | None,
        allowed: str,
        event: BaseModel | None,
        fields: dict[str, object] | None = None,
    ) -> str | None:
        res = self._transition(
            keys=self.keys.transition_keys(rec.id, rec.owner, rec.batch_id),
            args=transition_argv(new_state, allowed, event, encode_fields(fields or {})),
        )
        return None if res is None else str(res)

    def emit(
        self, rec: JobRecord, event: BaseModel, fields: dict[str, object] | None = None
    ) -> str | None:
        """Add an event (and update fields) unless the job no longer exists."""
        return self.transition(rec, None, "any", event, fields)

    def incr_attempt(self, job_id: str, stage: str) -> int:
        return int(self.r.hincrby(self.keys.job(job_id), stage_attempt_field(stage), 1))

    def cancel_requested(self, job_id: str) -> bool:
        return self.r.hget(self.keys.job(job_id), "cancel_requested") == "1"

    def add_artifact(self, job_id: str, art: ArtifactPublic) -> None:
        data = art.model_dump(mode="json", exclude={"url"})
        self.r.hset(self.keys.artifacts(job_id), art.name, json.dumps(data))

    def finish(
        self,
        rec: JobRecord,
        state: JobState,
        stage: str | None,
        error: ErrorBody | None = None,
        progress: float | None = None,
    ) -> str | None:
        """Terminal transition (once: refused when already terminal)."""
        now = utcnow()
        prog = rec.progress if progress is None else progress
        fields: dict[str, object] = {"updated_at": now, "finished_at": now, "progress": prog}
        if error is not None:
            fields["error"] = error.model_dump(mode="json")
        ev = StatusEvent(
            job_id=rec.id, time=now, state=state, stage=stage, progress=prog, error=error
        )
        return self.transition(rec, state, "*", ev, fields)

    def lease(self, job_id: str, token: str, ttl_ms: int, mode: str) -> bool:
        return bool(self._lease(keys=[self.keys.lease(job_id)], args=[token, ttl_ms, mode]))


_STORES: dict[tuple[int, str], WorkerStore] = {}


def store_for(settings: WorkerSettings) -> WorkerStore:
    """One store per process (a forked work-horse makes its own connection pool)."""
    key = (os.getpid(), settings.redis_url)
    if key not in _STORES:
        r = redis.Redis.from_url(settings.redis_url, decode_responses=True)
        _STORES[key] = WorkerStore(r, Keys(settings.key_prefix))
    return _STORES[key]
