"""Job events over websocket, Server-Sent Events and plain JSON pages.

All three read the job's Redis Stream from the client's last id, so a late or
reconnecting client replays what it missed: no gaps, no duplicates (stream ids are
strictly increasing and each read starts strictly after the last delivered id). Live
streams end after the event that put the job in a terminal state.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator, Awaitable, Callable
from typing import Annotated, Protocol

from fastapi import APIRouter, Depends, Header, Query, WebSocket
from fastapi.responses import StreamingResponse
from pydantic import AfterValidator
from starlette.websockets import WebSocketDisconnect

from api_schema import Event, EventList, StatusEvent
from api_schema.errors import ErrorCode
from api_schema.store import (
    STREAM_ID_PART_MAX,
    STREAM_ID_PATTERN,
    is_job_id,
    is_stream_id,
    stream_id_after,
)
from service.auth import OwnerOrToken, auth_failure, websocket_owner
from service.errors import ApiError
from service.jobs_api import error_responses
from service.state import AppState, app_state

log = logging.getLogger(__name__)
router = APIRouter(prefix="/v1/jobs", tags=["events"])
State = Annotated[AppState, Depends(app_state)]
STREAM_ID = STREAM_ID_PATTERN


def _in_redis_range(value: str | None) -> str | None:
    """The pattern admits 20 digits; Redis takes each part only up to 2**64 - 1."""
    if value is not None and not is_stream_id(value):
        raise ValueError(f"each part of an event id must be at most {STREAM_ID_PART_MAX}")
    return value


InRange = AfterValidator(_in_redis_range)

# Websocket close codes (4000-4999 are for applications).
WS_BAD_REQUEST = 4400
WS_UNAUTHORIZED = 4401
WS_NOT_FOUND = 4404
WS_TOO_MANY_AUTH_FAILURES = 4429
BAD_AFTER = f"after must be a stream id like 1700000000000-0 (parts at most {STREAM_ID_PART_MAX})"


class StreamEvent(Protocol):
    """What a live stream sends: a job's or a batch's event."""

    @property
    def id(self) -> str: ...

    @property
    def type(self) -> str: ...

    def model_dump_json(self) -> str: ...


async def ws_open(
    ws: WebSocket, after: str, owned: Callable[[str], Awaitable[bool]], what: str
) -> bool:
    """Accept the socket and check the key, the owner (``owned(owner)``: the ``what`` is
    theirs) and ``after``; False after closing it with 4401/4429, 4404 or 4400."""
    await ws.accept()
    owner = websocket_owner(ws)
    if owner is None:
        err = await auth_failure(ws)
        limited = err.code is ErrorCode.too_many_auth_failures
        await ws.close(WS_TOO_MANY_AUTH_FAILURES if limited else WS_UNAUTHORIZED, err.message)
        return False
    if not await owned(owner):
        await ws.close(WS_NOT_FOUND, f"{what} not found")
        return False
    if not is_stream_id(after):
        await ws.close(WS_BAD_REQUEST, BAD_AFTER)
        return False
    return True


async def ws_send(
    ws: WebSocket, st: AppState, events: AsyncIterator[StreamEvent | None], done: str
) -> None:
    """Send each event as a JSON message until ``events`` ends (then close 1000 with
    ``done``) or the client goes."""

    async def pump() -> None:
        async for ev in events:
            if ev is not None:
                await ws.send_text(ev.model_dump_json())
        await ws.close(1000, done)

    async def watch() -> None:
        while True:
            msg = await ws.receive()
            if msg["type"] == "websocket.disconnect":
                return

    st.metrics.event_clients += 1
    tasks = [asyncio.create_task(pump()), asyncio.create_task(watch())]
    try:
        finished, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for t in pending:
            t.cancel()
        for t in pending:
            with contextlib.suppress(asyncio.CancelledError, WebSocketDisconnect, RuntimeError):
                await t
        for t in finished:
            exc = t.exception()
            if exc is not None and not isinstance(exc, WebSocketDisconnect | RuntimeError):
                log.warning("event websocket (%s) ended with %r", done, exc)
    finally:
        st.metrics.event_clients -= 1


def sse_response(st: AppState, events: AsyncIterator[StreamEvent | None]) -> StreamingResponse:
    """``events`` as Server-Sent Events (``id``, ``event``, ``data``; a comment on idle
    ticks)."""

    async def body() -> AsyncIterator[str]:
        st.metrics.event_clients += 1
        try:
            yield "retry: 2000\n\n"
            async for ev in events:
                if ev is None:
                    yield ": keep-alive\n\n"
                else:
                    yield f"id: {ev.id}\nevent: {ev.type}\ndata: {ev.model_dump_json()}\n\n"
        finally:
            st.metrics.event_clients -= 1

    return StreamingResponse(
        body(),
        media_type="text/event-stream",
        headers={"Cache-Control": "no-cache", "X-Accel-Buffering": "no"},
    )


async def follow(st: AppState, job_id: str, after: str) -> AsyncIterator[Event | None]:
    """Events strictly after ``after``, in order; ``None`` on idle ticks (keep-alives).
    Returns after delivering the event that ended the run, or when the job is deleted."""
    last = after or "0-0"

    async def finished() -> bool:
        rec = await st.store.get(job_id)
        if rec is None:
            return True
        if not rec.state.terminal:
            return False
        tid = rec.terminal_event_id
        return tid is None or not stream_id_after(tid, last)

    if await finished() and not await st.store.events_after(job_id, last, 1):
        return
    block = st.settings.events_block_ms
    while True:
        events = await st.store.read_events(job_id, last, 200, block)
        if not events:
            if await finished():
                return
            yield None
            continue
        for ev in events:
            last = ev.id
            yield ev
            if isinstance(ev, StatusEvent) and ev.state.terminal:
                rec = await st.store.get(job_id)
                if rec is None or (rec.state.terminal and rec.terminal_event_id == ev.id):
                    return


async def _owned(st: AppState, job_id: str, owner: str) -> None:
    rec = await st.store.get(job_id) if is_job_id(job_id) else None
    if rec is None or rec.owner != owner:
        raise ApiError(ErrorCode.job_not_found, f"no job {job_id!r}", {"job_id": job_id})


@router.websocket("/{job_id}/events")
async def events_ws(ws: WebSocket, job_id: str, after: str = "0-0") -> None:
    """Each message is one Event as JSON. Closes with 1000 after the terminal status event;
    4401 (bad key), 4429 (too many failed authentications from this address), 4404
    (unknown job) or 4400 (bad ``after``) on errors."""
    st: AppState = ws.app.state.dm4d

    async def owned(owner: str) -> bool:
        rec = await st.store.get(job_id) if is_job_id(job_id) else None
        return rec is not None and rec.owner == owner

    if await ws_open(ws, after, owned, "job"):
        await ws_send(ws, st, follow(st, job_id, after), "job finished")


@router.get(
    "/{job_id}/events/sse",
    summary="Job events as Server-Sent Events (resume with Last-Event-ID)",
    response_class=StreamingResponse,
    responses={
        200: {
            "content": {"text/event-stream": {}},
            "description": "'id: <event id>', 'event: <type>', 'data: <Event JSON>' per event",
        },
        **error_responses(ErrorCode.job_not_found, ErrorCode.validation_error),
    },
)
async def events_sse(
    job_id: str,
    owner: OwnerOrToken,
    st: State,
    after: Annotated[str | None, Query(pattern=STREAM_ID), InRange] = None,
    last_event_id: Annotated[
        str | None, Header(alias="Last-Event-ID", pattern=STREAM_ID), InRange
    ] = None,
) -> StreamingResponse:
    await _owned(st, job_id, owner)
    return sse_response(st, follow(st, job_id, last_event_id or after or "0-0"))


@router.get(
    "/{job_id}/events/history",
    response_model=EventList,
    summary="A page of the job's events after an id (for polling clients)",
    responses=error_responses(ErrorCode.job_not_found),
)
async def events_history(
    job_id: str,
    owner: OwnerOrToken,
    st: State,
    after: Annotated[str, Query(pattern=STREAM_ID), InRange] = "0-0",
    limit: Annotated[int, Query(ge=1, le=1000)] = 200,
) -> EventList:
    await _owned(st, job_id, owner)
    items = await st.store.events_after(job_id, after, limit)
    rec = await st.store.get(job_id)
    last = items[-1].id if items else None
    terminal = bool(
        rec is not None
        and rec.state.terminal
        and (
            rec.terminal_event_id is None
            or not stream_id_after(rec.terminal_event_id, last or after)
        )
    )
    return EventList(items=items, last_id=last, terminal=terminal)
