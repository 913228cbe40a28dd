"""A job record as its owner reads it (``JobPublic``): the routes and the webhook payloads
build it here, so both say the same (outputs with absolute and signed URLs, metrics, the
webhook delivery log, retention)."""

from __future__ import annotations

import json
import time
from datetime import UTC, datetime, timedelta
from typing import Any
from urllib.parse import urlencode

from fastapi import Request

from api_schema import ArtifactPublic, JobPublic
from api_schema.jobs import (
    OUTPUT_ARTIFACTS,
    JobMetrics,
    OutputPublic,
    RetentionInfo,
    StageProgress,
    WebhookDelivery,
)
from api_schema.store import JobRecord, parse_stream_id
from service.signing import UrlSigner
from service.state import AppState


def base_url(st: AppState, request: Request) -> str:
    """The absolute base URL clients reach this API at (``DM4D_PUBLIC_URL`` if set)."""
    return (st.settings.public_url or str(request.base_url)).rstrip("/")


def next_page_url(st: AppState, request: Request, path: str, cursor: str | None) -> str | None:
    """The absolute URL of the next page of a list: this request's query with ``cursor``."""
    if cursor is None:
        return None
    query = {k: v for k, v in request.query_params.items() if k != "cursor"} | {"cursor": cursor}
    return f"{base_url(st, request)}{path}?{urlencode(query)}"


def output_path(job_id: str, name: str) -> str:
    return f"/v1/jobs/{job_id}/outputs/{name}"


def outputs(
    rec: JobRecord, arts: list[ArtifactPublic], base: str, signer: UrlSigner, ttl_s: int
) -> dict[str, OutputPublic]:
    by_name = {a.name: a for a in arts}
    expires = int(time.time()) + ttl_s
    out = {}
    for name, artifact in OUTPUT_ARTIFACTS.items():
        art = by_name.get(artifact)
        if art is None:
            continue
        url = base + output_path(rec.id, name)
        out[name] = OutputPublic(
            url=url,
            signed_url=f"{url}?sig={signer.sign(rec.id, name, expires)}",
            signed_url_expires_at=datetime.fromtimestamp(expires, UTC),
            size=art.size_bytes,
            sha256=art.sha256,
            media_type=art.media_type,
            artifact=artifact,
        )
    return out


def metrics(rec: JobRecord) -> JobMetrics:
    stages = {s: rec.stage_seconds[s] for s in rec.stages if s in rec.stage_seconds}
    total = (rec.finished_at - rec.created_at).total_seconds() if rec.finished_at else None
    return JobMetrics(
        predict_time=round(sum(stages.values()), 6) if stages else None,
        total_time=total,
        stages=stages,
    )


def retention(st: AppState, rec: JobRecord) -> RetentionInfo:
    s = st.settings
    kept = {
        "inputs": s.retain_inputs_s,
        "intermediates": s.retain_intermediates_s,
        "outputs": s.retain_outputs_s,
    }
    expires: dict[Any, datetime] = {}
    if rec.finished_at is not None:
        for cls, ttl in kept.items():
            if ttl is not None:
                expires[cls] = rec.finished_at + timedelta(seconds=ttl)
    return RetentionInfo.model_validate({"expires_at": expires, "deleted": rec.expired or {}})


def deliveries(raw: dict[str, str]) -> list[WebhookDelivery]:
    items = [WebhookDelivery.model_validate(json.loads(v)) for v in raw.values()]
    return sorted(items, key=lambda d: parse_stream_id(d.event_id) or (0, 0))


def to_public(
    st: AppState,
    rec: JobRecord,
    arts: list[ArtifactPublic],
    last_event_id: str | None,
    base: str,
    signer: UrlSigner,
    log: dict[str, str],
) -> JobPublic:
    sp = (
        StageProgress(step=rec.step, total=rec.total)
        if rec.step is not None and rec.total is not None
        else None
    )
    return JobPublic(
        id=rec.id,
        state=rec.state,
        stage=rec.stage,
        stages=rec.stages,
        progress=min(max(rec.progress, 0.0), 1.0),
        stage_progress=sp,
        attempt=rec.attempt,
        error=rec.error,
        options=rec.options,
        input=rec.input,
        batch=rec.options.batch,
        batch_id=rec.batch_id,
        name=rec.options.name,
        created_at=rec.created_at,
        updated_at=rec.updated_at,
        started_at=rec.started_at,
        finished_at=rec.finished_at,
        cancel_requested=rec.cancel_requested,
        artifacts=arts,
        mask=rec.mask,
        events_url=f"/v1/jobs/{rec.id}/events",
        last_event_id=last_event_id,
        outputs=outputs(rec, arts, base, signer, st.settings.signed_url_ttl_s),
        metrics=metrics(rec),
        webhook_deliveries=deliveries(log),
        retention=retention(st, rec),
    )


async def job_public(st: AppState, rec: JobRecord, base: str) -> JobPublic:
    (view,) = await jobs_public(st, [rec], base)
    return view


async def jobs_public(st: AppState, recs: list[JobRecord], base: str) -> list[JobPublic]:
    ids = [r.id for r in recs]
    arts = await st.store.artifacts_many(ids, [f"/v1/jobs/{i}" for i in ids])
    last = await st.store.last_event_ids(ids)
    logs = await st.store.webhook_logs(ids)
    signer = await st.signer()
    return [
        to_public(st, r, a, e, base, signer, lg)
        for r, a, e, lg in zip(recs, arts, last, logs, strict=True)
    ]
