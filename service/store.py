"""Async access to the job records and event streams in Redis (layout: api_schema.store).

Two clients: ``r`` for ordinary commands (redis-py's default socket timeout is kept
short on purpose) and ``rb`` for blocking ``XREAD`` readers, created with
``socket_timeout=None`` so a long block is never mistaken for a dead connection.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Any

import redis.asyncio as aioredis
from pydantic import BaseModel

from api_schema import ArtifactPublic, Event, JobState
from api_schema.store import (
    AUTH_FAIL_LUA,
    EVENTS_MAXLEN,
    STREAM_ID_MAX,
    TRANSITION_LUA,
    JobRecord,
    Keys,
    decode_event,
    encode_event,
    parse_stream_id,
    transition_argv,
)


@dataclass
class CreateResult:
    record: JobRecord
    created: bool


class JobStore:
    def __init__(self, r: aioredis.Redis, rb: aioredis.Redis, keys: Keys) -> None:
        self.r = r
        self.rb = rb
        self.keys = keys
        self._transition = r.register_script(TRANSITION_LUA)
        self._auth_fail = r.register_script(AUTH_FAIL_LUA)

    # -- records -----------------------------------------------------------------------
    async def get(self, job_id: str) -> JobRecord | None:
        raw: Any = await self.r.hgetall(self.keys.job(job_id))
        return JobRecord.from_hash(raw) if raw else None

    async def get_many(self, job_ids: list[str]) -> list[JobRecord | None]:
        if not job_ids:
            return []
        async with self.r.pipeline(transaction=False) as pipe:
            for jid in job_ids:
                pipe.hgetall(self.keys.job(jid))
            raws: list[Any] = await pipe.execute()
        return [JobRecord.from_hash(raw) if raw else None for raw in raws]

    async def claim_idempotency(self, owner: str, key_sha: str, job_id: str, ttl_s: int) -> str:
        """Reserve ``key_sha`` for ``job_id``; returns the job id that holds it."""
        key = self.keys.idempotency(owner, key_sha)
        if await self.r.set(key, job_id, nx=True, ex=ttl_s):
            return job_id
        held = await self.r.get(key)
        return str(held) if held else job_id

    async def release_idempotency(self, owner: str, key_sha: str, job_id: str) -> None:
        key = self.keys.idempotency(owner, key_sha)
        if await self.r.get(key) == job_id:
            await self.r.delete(key)

    async def count_auth_failure(self, address: str, window_s: int) -> tuple[int, int]:
        """Count one failed authentication of ``address``: (failures in the current
        window, seconds until it ends)."""
        n, ttl = await self._auth_fail(keys=[self.keys.auth_failures(address)], args=[window_s])
        return int(n), max(1, int(ttl))

    async def active_count(self, owner: str) -> int:
        return int(await self.r.scard(self.keys.owner_active(owner)))

    async def owner_job_ids(self, owner: str) -> list[str]:
        """Every job id of an owner, whatever its state."""
        return [str(i) for i in await self.r.zrange(self.keys.owner_jobs(owner), 0, -1)]

    async def create(self, record: JobRecord, first_event: BaseModel) -> str:
        """Store a new queued job, index it and add its first event; returns the event id."""
        k = self.keys
        etype, edata = encode_event(first_event)
        async with self.r.pipeline(transaction=True) as pipe:
            pipe.hset(k.job(record.id), mapping=record.to_hash())  # type: ignore[arg-type]
            pipe.zadd(k.owner_jobs(record.owner), {record.id: 0})
            if record.batch:
                pipe.zadd(k.owner_batch(record.owner, record.batch), {record.id: 0})
            if record.batch_id:
                pipe.zadd(k.batch_jobs(record.batch_id), {record.id: 0})
                pipe.sadd(k.batch_active(record.batch_id), record.id)
            pipe.sadd(k.owner_active(record.owner), record.id)
            pipe.sadd(k.active(), record.id)
            pipe.hincrby(k.stats(), record.state.value, 1)
            if record.options.webhook:
                pipe.sadd(k.webhook_jobs(), record.id)
            pipe.xadd(
                k.events(record.id),
                {"type": etype, "data": edata},
                maxlen=EVENTS_MAXLEN,
                approximate=True,
            )
            res = await pipe.execute()
        return str(res[-1])

    async def set_fields(self, job_id: str, fields: dict[str, str]) -> None:
        await self.r.hset(self.keys.job(job_id), mapping=fields)  # type: ignore[arg-type]

    async def transition(
        self,
        record: JobRecord,
        new_state: JobState | None,
        allowed: str,
        event: BaseModel | None,
        fields: dict[str, str] | None = None,
    ) -> str | None:
        """Atomic conditional update (see TRANSITION_LUA); None when refused."""
        res = await self._transition(
            keys=self.keys.transition_keys(record.id, record.owner, record.batch_id),
            args=transition_argv(new_state, allowed, event, fields),
        )
        return None if res is None else str(res)

    async def delete(self, record: JobRecord) -> None:
        k = self.keys
        async with self.r.pipeline(transaction=True) as pipe:
            pipe.delete(k.job(record.id), k.events(record.id), k.artifacts(record.id))
            pipe.delete(k.webhook_log(record.id), k.webhook_cursor(record.id))
            pipe.srem(k.webhook_jobs(), record.id)
            pipe.zrem(k.finished(), record.id)
            pipe.zrem(k.owner_jobs(record.owner), record.id)
            if record.batch:
                pipe.zrem(k.owner_batch(record.owner, record.batch), record.id)
            if record.batch_id:
                pipe.zrem(k.batch_jobs(record.batch_id), record.id)
                pipe.srem(k.batch_active(record.batch_id), record.id)
            pipe.srem(k.owner_active(record.owner), record.id)
            pipe.srem(k.active(), record.id)
            pipe.hincrby(k.stats(), record.state.value, -1)
            await pipe.execute()
        if record.idempotency_sha:  # a new request with the key makes a new job
            await self.release_idempotency(record.owner, record.idempotency_sha, record.id)

    async def page(
        self,
        owner: str,
        batch: str | None,
        cursor: str | None,
        count: int,
        batch_id: str | None = None,
    ) -> list[str]:
        """Job ids of an owner (with the label ``batch``, or the items of batch
        ``batch_id``: the caller checks the owner), newest first, strictly older than
        ``cursor``."""
        if batch_id:
            key = self.keys.batch_jobs(batch_id)
        elif batch:
            key = self.keys.owner_batch(owner, batch)
        else:
            key = self.keys.owner_jobs(owner)
        top = f"({cursor}" if cursor else "+"
        ids = await self.r.zrevrangebylex(key, top, "-", start=0, num=count)
        return [str(i) for i in ids]

    async def state_counts(self) -> dict[str, int]:
        raw: Any = await self.r.hgetall(self.keys.stats())
        return {k: int(v) for k, v in raw.items()}

    # -- artifacts ----------------------------------------------------------------------
    async def artifacts(self, job_id: str, base_url: str) -> list[ArtifactPublic]:
        raw: Any = await self.r.hgetall(self.keys.artifacts(job_id))
        return _artifacts(raw, base_url)

    async def artifacts_many(
        self, job_ids: list[str], base_urls: list[str]
    ) -> list[list[ArtifactPublic]]:
        if not job_ids:
            return []
        async with self.r.pipeline(transaction=False) as pipe:
            for jid in job_ids:
                pipe.hgetall(self.keys.artifacts(jid))
            raws = await pipe.execute()
        return [_artifacts(raw, url) for raw, url in zip(raws, base_urls, strict=True)]

    async def has_artifact(self, job_id: str, name: str) -> bool:
        return bool(await self.r.hexists(self.keys.artifacts(job_id), name))

    async def artifact(self, job_id: str, name: str) -> ArtifactPublic | None:
        raw = await self.r.hget(self.keys.artifacts(job_id), name)
        if raw is None:
            return None
        return _artifacts({name: raw}, f"/v1/jobs/{job_id}")[0]

    async def webhook_logs(self, job_ids: list[str]) -> list[dict[str, str]]:
        """The webhook delivery log (delivery id -> WebhookDelivery JSON) of each job."""
        if not job_ids:
            return []
        async with self.r.pipeline(transaction=False) as pipe:
            for jid in job_ids:
                pipe.hgetall(self.keys.webhook_log(jid))
            return list(await pipe.execute())

    # -- events -------------------------------------------------------------------------
    async def events_after(self, job_id: str, after: str, count: int) -> list[Event]:
        if parse_stream_id(after) == parse_stream_id(STREAM_ID_MAX):
            return []  # nothing follows the largest id (Redis refuses an empty interval)
        start = f"({after}" if after not in ("", "0", "0-0") else "-"
        entries: Any = await self.r.xrange(self.keys.events(job_id), start, "+", count=count)
        return [decode_event(str(eid), fields) for eid, fields in entries]

    async def read_events(self, job_id: str, after: str, count: int, block_ms: int) -> list[Event]:
        """Blocking read of events strictly after ``after`` (``0-0`` = from the start)."""
        res: Any = await self.rb.xread(
            {self.keys.events(job_id): after}, count=count, block=block_ms
        )
        out: list[Event] = []
        for _stream, entries in res or []:
            out.extend(decode_event(str(eid), fields) for eid, fields in entries)
        return out

    async def last_event_id(self, job_id: str) -> str | None:
        entries: Any = await self.r.xrevrange(self.keys.events(job_id), "+", "-", count=1)
        return str(entries[0][0]) if entries else None

    async def last_event_ids(self, job_ids: list[str]) -> list[str | None]:
        if not job_ids:
            return []
        async with self.r.pipeline(transaction=False) as pipe:
            for jid in job_ids:
                pipe.xrevrange(self.keys.events(jid), "+", "-", count=1)
            res = await pipe.execute()
        return [str(e[0][0]) if e else None for e in res]

    async def ping_ms(self) -> float:
        t0 = time.perf_counter()
        await self.r.ping()
        return (time.perf_counter() - t0) * 1000.0


def _artifacts(raw: dict[Any, Any], base_url: str) -> list[ArtifactPublic]:
    out = []
    for name in sorted(raw):
        data = json.loads(raw[name])
        data["url"] = f"{base_url}/artifacts/{name}"
        out.append(ArtifactPublic.model_validate(data))
    return out
