"""Operational endpoints: liveness, readiness (Redis ping; under ``dm4d serve`` also the
supervisor's restart counts), Prometheus metrics, workers."""

from __future__ import annotations

import logging
from typing import Annotated

from fastapi import APIRouter, Depends
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import PlainTextResponse
from redis.exceptions import RedisError

from api_schema import WorkerList
from api_schema.errors import ErrorCode
from api_schema.jobs import Health, Readiness
from service import queueing, supervisor
from service.auth import Owner
from service.errors import ApiError
from service.jobs_api import error_responses
from service.state import AppState, app_state

log = logging.getLogger(__name__)
router = APIRouter(tags=["operations"])
State = Annotated[AppState, Depends(app_state)]


@router.get("/healthz", response_model=Health, summary="Liveness: the process answers")
async def healthz() -> Health:
    return Health(status="ok")


@router.get(
    "/readyz",
    response_model=Readiness,
    summary="Readiness: Redis answers a ping (and, under dm4d serve, what was restarted)",
    responses={503: error_responses(ErrorCode.not_ready)[503]},
)
async def readyz(st: State) -> Readiness:
    try:
        ms = await st.store.ping_ms()
    except (RedisError, OSError) as exc:
        # the error's text can name the socket path or host: logged, never answered
        log.warning("readyz: redis is not reachable: %s", exc)
        raise ApiError(
            ErrorCode.not_ready, "redis is not reachable", {"error": type(exc).__name__}
        ) from None
    restarts, processes = supervisor.read_summary()  # (None, None) unless under dm4d serve
    return Readiness(status="ready", redis_ms=ms, restarts=restarts, processes=processes)


@router.get(
    "/metrics",
    response_class=PlainTextResponse,
    summary="Prometheus metrics (text format 0.0.4)",
    responses={200: {"content": {"text/plain": {}}, "description": "metrics"}},
)
async def metrics(st: State) -> PlainTextResponse:
    try:
        states = await st.store.state_counts()
        queues = await run_in_threadpool(queueing.queue_report, st.rq, st.settings)
        workers = len(await run_in_threadpool(queueing.list_workers, st.rq, st.settings))
    except (RedisError, OSError):
        states, queues, workers = {}, None, None
    qlen = sum(d for d, _, _ in queues.values()) if queues is not None else None
    return PlainTextResponse(
        st.metrics.render(states, qlen, workers, queues), media_type="text/plain; version=0.0.4"
    )


@router.get(
    "/v1/workers",
    response_model=WorkerList,
    summary="RQ workers serving the stage queue, with their heartbeats (and your jobs they run)",
    responses=error_responses(),
)
async def workers(owner: Owner, st: State) -> WorkerList:
    items = await run_in_threadpool(queueing.list_workers, st.rq, st.settings)
    busy = [w.current_job for w in items if w.current_job]
    mine = {r.id for r in await st.store.get_many(busy) if r is not None and r.owner == owner}
    # another key's job id is not shown (ids are not to leak across keys)
    return WorkerList(
        items=[
            w if w.current_job in mine else w.model_copy(update={"current_job": None})
            for w in items
        ]
    )
