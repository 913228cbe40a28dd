"""Starting a batch's aggregate run from the API side (the worker side is
``worker.batches``): after an item is canceled here, and from the maintenance loop, which
re-claims the run of a batch whose every item ended but whose run was lost (its worker was
killed) or never enqueued. The claim (``AGGREGATE_CLAIM_LUA``) makes sure one run at a time
is enqueued; the run's commit makes sure one report is written."""

from __future__ import annotations

import logging
import time
from typing import Any

from fastapi.concurrency import run_in_threadpool

from api_schema.batches import (
    MAX_AGGREGATE_TRIES,
    BatchRecord,
    BatchState,
    BatchStatusEvent,
    aggregate_claim_args,
    encode_batch_event,
)
from api_schema.errors import ErrorBody, ErrorCode
from api_schema.store import EVENTS_MAXLEN, utcnow
from service import queueing
from service.state import AppState

log = logging.getLogger(__name__)
# an enqueue that has not reached RQ this long after its claim was lost (its API died)
LOST_CLAIM_S = 15.0


async def get_batch(st: AppState, batch_id: str) -> BatchRecord | None:
    raw: Any = await st.store.r.hgetall(st.store.keys.batch(batch_id))  # type: ignore[misc]
    return BatchRecord.from_hash(raw) if raw else None


async def trigger(st: AppState, batch_id: str, expected: str = "") -> str | None:
    """Claim and enqueue the batch's next aggregate run; its RQ id, or None when the claim
    is refused (items still active, a report exists, another run holds the guard)."""
    args = aggregate_claim_args(st.store.keys, batch_id, expected)
    res = await st.store.r.eval(*args)  # type: ignore[misc]
    if not res:
        return None
    rq_id = str(res)
    await run_in_threadpool(queueing.enqueue_aggregate, st.rq, st.settings, batch_id, rq_id)
    log.info("batch %s: aggregate %s enqueued", batch_id, rq_id)
    return rq_id


async def give_up(st: AppState, rec: BatchRecord, why: str) -> None:
    """End a batch whose aggregate failed ``MAX_AGGREGATE_TRIES`` times: no report, the
    error, the final event."""
    k = st.store.keys
    now = utcnow()
    err = ErrorBody(code=ErrorCode.internal_error.value, message=why)
    state = BatchState.canceled if rec.state == BatchState.canceled else BatchState.completed
    ev = BatchStatusEvent(batch_id=rec.id, time=now, state=state, final=True, error=err)
    etype, edata = encode_batch_event(ev)
    eid = await st.store.r.xadd(
        k.batch_events(rec.id), {"type": etype, "data": edata}, maxlen=EVENTS_MAXLEN
    )
    await st.store.r.hset(
        k.batch(rec.id),
        mapping={
            "state": state.value,
            "finished_at": now.isoformat(),
            "error": err.model_dump_json(),
            "terminal_event_id": str(eid),
        },
    )
    await st.store.r.srem(k.open_batches(), rec.id)  # type: ignore[misc]
    log.error("batch %s: %s", rec.id, why)


async def check_open(st: AppState) -> None:
    """One pass over the batches without a report (the maintenance loop)."""
    k = st.store.keys
    for batch_id in [str(b) for b in await st.store.r.smembers(k.open_batches())]:  # type: ignore[misc]
        rec = await get_batch(st, batch_id)
        if rec is None or rec.report:
            await st.store.r.srem(k.open_batches(), batch_id)  # type: ignore[misc]
            continue
        if await st.store.r.scard(k.batch_active(batch_id)):  # type: ignore[misc]
            continue
        guard = await st.store.r.get(k.batch_aggregate(batch_id))
        if guard is None:
            await trigger(st, batch_id)
            continue
        status = await run_in_threadpool(queueing.rq_status, st.rq, str(guard))
        if status in queueing.PENDING:
            continue
        if status is None and time.time() - (rec.aggregate_claimed_at or 0.0) < LOST_CLAIM_S:
            continue  # claimed a moment ago; its enqueue is on its way
        if rec.aggregate_tries >= MAX_AGGREGATE_TRIES:
            await give_up(st, rec, f"the report could not be written ({rec.aggregate_tries} tries)")
            continue
        log.warning(
            "batch %s: aggregate %s ended %s without a report; again", batch_id, guard, status
        )
        await trigger(st, batch_id, str(guard))
