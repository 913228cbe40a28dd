"""The FastAPI app factory."""

from __future__ import annotations

import asyncio
import contextlib
import logging
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

import redis
import redis.asyncio as aioredis
from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import FileResponse, RedirectResponse
from fastapi.staticfiles import StaticFiles
from redis.exceptions import ConnectionError as RedisConnectionError
from redis.exceptions import TimeoutError as RedisTimeoutError
from starlette.requests import Request
from starlette.responses import Response
from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from api_schema.errors import ErrorCode
from api_schema.store import Keys
from service import (
    artifacts_api,
    batches_api,
    events_api,
    jobs_api,
    ops_api,
    outputs_api,
    webhooks_api,
)
from service.auth import KeyRing
from service.disk import private_dir
from service.errors import ApiError, error_response, install_error_handlers
from service.logs import install_log_redaction
from service.maintenance import Maintenance
from service.metrics import Metrics
from service.settings import ServiceSettings
from service.state import AppState
from service.store import JobStore

log = logging.getLogger(__name__)
DASHBOARD_DIR = Path(__file__).parent / "dashboard"


def _package_version() -> str:
    """The installed dm4d distribution's version (pyproject), not a second copy of it."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("dm4d")
    except PackageNotFoundError:  # running from a source tree that is not installed
        return "0+unknown"


VERSION = _package_version()


class _MetricsMiddleware:
    """Counts requests and their latency by route template (pure ASGI, streams intact)."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = {"code": 500}

        async def send_wrapper(message: Message) -> None:
            if message["type"] == "http.response.start":
                status["code"] = int(message["status"])
            await send(message)

        try:
            await self.app(scope, receive, send_wrapper)
        finally:
            route = scope.get("route")
            path = getattr(route, "path", None) or "unmatched"
            self.metrics.observe(scope["method"], path, status["code"], time.perf_counter() - t0)


_METHODS = ("GET", "HEAD", "POST", "PUT", "PATCH", "DELETE")


class _OptionsMiddleware:
    """``OPTIONS <path>`` (not a CORS preflight) answers 204 with ``Allow``: every method
    the routes of that path take."""

    def __init__(self, app: ASGIApp, api: FastAPI) -> None:
        self.app = app
        self.api = api

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        headers = dict(scope.get("headers") or [])
        if (
            scope["type"] != "http"
            or scope["method"] != "OPTIONS"
            or b"access-control-request-method" in headers
        ):
            await self.app(scope, receive, send)
            return
        methods = {
            m
            for m in _METHODS
            if any(
                r.matches({**scope, "method": m})[0] == Match.FULL for r in self.api.router.routes
            )
        }
        if not methods:
            await self.app(scope, receive, send)
            return
        allow = ", ".join(sorted(methods | {"OPTIONS"}))
        await Response(status_code=204, headers={"Allow": allow})(scope, receive, send)


def create_app(settings: ServiceSettings | None = None) -> FastAPI:
    """Build the API. Redis clients are opened lazily (no I/O here) and closed at shutdown."""
    settings = settings or ServiceSettings()
    install_log_redaction()  # ?access_token= must not reach the access log
    keys = settings.parsed_keys()
    metrics = Metrics()
    r = aioredis.Redis.from_url(settings.redis_url, decode_responses=True)
    # Blocking XREAD readers must not hit redis-py's default socket timeout.
    rb = aioredis.Redis.from_url(
        settings.redis_url, decode_responses=True, socket_timeout=None, max_connections=10_000
    )
    rq_conn = redis.Redis.from_url(settings.redis_url)
    state = AppState(
        settings=settings,
        store=JobStore(r, rb, Keys(settings.key_prefix)),
        rq=rq_conn,
        metrics=metrics,
        keyring=KeyRing(keys),
    )

    @asynccontextmanager
    async def lifespan(served: FastAPI) -> AsyncIterator[None]:
        private_dir(settings.jobs_dir)
        log.info(
            "dm4d API: %d API key(s), mode %s, data in %s",
            len(keys),
            settings.mode,
            settings.data_dir,
        )
        maintenance = Maintenance(state) if settings.maintenance else None
        served.state.maintenance = maintenance  # an embedder (tests' LiveApi) may stop it
        task = asyncio.create_task(maintenance.run()) if maintenance else None
        try:
            yield
        finally:
            if task is not None and maintenance is not None:
                task.cancel()
                with contextlib.suppress(asyncio.CancelledError):
                    await task
                await maintenance.close()
            await r.aclose()
            await rb.aclose()
            rq_conn.close()

    app = FastAPI(
        title="dm4d",
        version=VERSION,
        summary="Monocular video to animated 3D asset (mesh + surface-bound Gaussians)",
        description=(
            "Upload a video, follow the job's events, download the OpenUSD result. "
            "Every error body is `{code, message, detail}`; see docs/service.md."
        ),
        lifespan=lifespan,
    )
    app.state.dm4d = state
    app.state.keyring = state.keyring
    install_error_handlers(app)

    @app.exception_handler(RedisConnectionError)
    async def _redis_down(_: Request, exc: Exception) -> Any:
        return error_response(
            ApiError(ErrorCode.not_ready, "redis is not reachable", {"error": str(exc)})
        )

    @app.exception_handler(RedisTimeoutError)
    async def _redis_slow(_: Request, exc: Exception) -> Any:
        return error_response(ApiError(ErrorCode.not_ready, "redis timed out", {"error": str(exc)}))

    app.include_router(jobs_api.router)
    app.include_router(artifacts_api.router)
    app.include_router(outputs_api.router)
    app.include_router(webhooks_api.router)
    app.include_router(events_api.router)
    app.include_router(batches_api.router)
    app.include_router(ops_api.router)
    if settings.dashboard and DASHBOARD_DIR.is_dir():
        app.mount("/dashboard/static", StaticFiles(directory=DASHBOARD_DIR), name="dashboard")

        @app.get("/", include_in_schema=False)
        async def root() -> RedirectResponse:
            return RedirectResponse("/dashboard")

        @app.get("/dashboard", include_in_schema=False)
        @app.get("/dashboard/jobs/{job_id}", include_in_schema=False)  # the page's router
        async def dashboard() -> FileResponse:
            return FileResponse(DASHBOARD_DIR / "index.html", media_type="text/html")

        @app.get("/favicon.ico", include_in_schema=False)
        async def favicon() -> FileResponse:
            return FileResponse(DASHBOARD_DIR / "favicon.svg", media_type="image/svg+xml")

    app.add_middleware(_OptionsMiddleware, api=app)
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(settings.cors_origins),
            allow_methods=["GET", "HEAD", "POST", "DELETE"],
            allow_headers=[
                "Authorization",
                "Content-Type",
                "Idempotency-Key",
                "Last-Event-ID",
                "Range",
                "If-None-Match",
                "Prefer",
            ],
            expose_headers=[
                "Location",
                "Content-Range",
                "Idempotent-Replayed",
                "ETag",
                "Content-Disposition",
                "Retry-After",
                "Preference-Applied",
            ],
        )
    app.add_middleware(_MetricsMiddleware, metrics=metrics)
    _document_errors_as_error_body(app)
    return app


def _document_errors_as_error_body(app: FastAPI) -> None:
    """FastAPI documents request-validation failures with its own HTTPValidationError
    schema; ours are ErrorBody (code ``validation_error``), so say that instead."""
    from fastapi.openapi.utils import get_openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema:
            return app.openapi_schema
        spec = get_openapi(
            title=app.title,
            version=app.version,
            summary=app.summary,
            description=app.description,
            routes=app.routes,
        )
        ref = {"$ref": "#/components/schemas/ErrorBody"}
        for ops in spec.get("paths", {}).values():
            for op in ops.values():
                resp = op.get("responses", {}).get("422")
                if resp is None:
                    continue
                desc = resp.get("description", "")
                if desc == "Validation Error":
                    desc = ErrorCode.validation_error.value
                elif ErrorCode.validation_error.value not in desc:
                    desc = f"{ErrorCode.validation_error.value}, {desc}"
                op["responses"]["422"] = {
                    "description": desc,
                    "content": {"application/json": {"schema": ref}},
                }
        schemas = spec.get("components", {}).get("schemas", {})
        for name in ("HTTPValidationError", "ValidationError"):
            schemas.pop(name, None)
        app.openapi_schema = spec
        return spec

    app.openapi = openapi  # type: ignore[method-assign]
