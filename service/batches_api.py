"""``/v1/batches``: create (multipart: a dataset zip and a spec), read, list, cancel,
delete, events (websocket and SSE, like a job's) and the report downloads. The work is
``service.batches``; the items are ordinary jobs (``GET /v1/jobs?batch_id=``)."""

from __future__ import annotations

import logging
import shutil
from collections.abc import AsyncIterator
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, Query, Request, Response, WebSocket
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, StreamingResponse

from api_schema.batches import BatchList, BatchPublic, BatchRecord, BatchStatusEvent, ReportFormat
from api_schema.errors import ErrorCode
from api_schema.store import is_job_id, new_job_id, stream_id_after
from service import aggregate, batches, blobs, job_input, jobs_api, webhooks
from service.auth import Owner, OwnerOrToken
from service.errors import ApiError
from service.events_api import STREAM_ID, InRange, sse_response, ws_open, ws_send
from service.jobs_api import error_responses, too_many_jobs
from service.state import AppState, app_state
from service.uploads import receive_upload
from service.views import base_url, next_page_url

log = logging.getLogger(__name__)
router = APIRouter(prefix="/v1/batches", tags=["batches"])
State = Annotated[AppState, Depends(app_state)]
BATCH_ID = r"^[0-9a-f]{23}$"


async def owned_batch(batch_id: str, owner: Owner, st: State) -> BatchRecord:
    """The batch if it exists and belongs to ``owner``; 404 otherwise."""
    rec = await batches.BatchStore(st).get(batch_id) if is_job_id(batch_id) else None
    if rec is None or rec.owner != owner:
        raise ApiError(ErrorCode.batch_not_found, f"no batch {batch_id!r}", {"batch_id": batch_id})
    return rec


OwnedBatch = Annotated[BatchRecord, Depends(owned_batch)]

_CREATE_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["dataset"],
                    "properties": {
                        "dataset": {
                            "type": "string",
                            "format": "binary",
                            "description": "a zip of a dataset (consistent4d, synth or videos "
                            "layout; docs/datasets.md)",
                        },
                        "spec": {
                            "type": "string",
                            "description": "BatchSpec as a JSON string: {options, vary, name}",
                            "contentMediaType": "application/json",
                        },
                    },
                }
            }
        },
    }
}


@router.post(
    "",
    status_code=201,
    response_model=BatchPublic,
    summary="Create a batch: a dataset x the variants of an option grid, one job per item",
    openapi_extra=_CREATE_BODY,
    responses=error_responses(
        ErrorCode.invalid_request,
        ErrorCode.upload_too_large,
        ErrorCode.archive_too_large,
        ErrorCode.archive_too_many_members,
        ErrorCode.disk_quota_exceeded,
        ErrorCode.batch_too_large,
        ErrorCode.unsupported_media_type,
        ErrorCode.invalid_options,
        ErrorCode.invalid_dataset,
        ErrorCode.webhook_not_allowed,
        ErrorCode.guidance_unavailable,
        ErrorCode.too_many_jobs,
        ErrorCode.no_capable_worker,
    ),
)
async def create_batch(
    request: Request, response: Response, owner: Owner, st: State
) -> BatchPublic:
    s = st.settings
    batch_id = new_job_id()
    folder = s.batches_dir / batch_id
    placed: list[str] = []
    public = base_url(st, request)
    try:
        quota = await job_input.owner_quota(st, owner)
        if quota.left <= 0:
            raise quota.error()
        upload = await receive_upload(
            request,
            folder / ".upload" / "dataset.zip",
            s.max_upload_bytes,
            quota,
            file_fields=("dataset",),
            form="a 'dataset' zip file part and a 'spec' JSON field",
            missing=ApiError(ErrorCode.invalid_dataset, "the request has no 'dataset' file part"),
        )
        plan = batches.parse_spec(upload.fields.get("spec"), st)
        first = plan.options[0]
        await job_input.check_capable_worker(st, first)
        hooks = {o.webhook for o in plan.options if o.webhook}
        for hook in hooks:
            await webhooks.check_webhook(hook, st)
        if upload.path is None:  # receive_upload raised already; this narrows the type
            raise ApiError(ErrorCode.invalid_dataset, "the request has no 'dataset' file part")
        left = quota.plus(upload.size).left
        unpack = min(s.max_unpacked_bytes, int(s.max_unpack_ratio * upload.size), left)
        dataset = await run_in_threadpool(
            batches.open_dataset, upload.path, folder / ".upload" / "dataset", st, unpack
        )
        n = len(dataset.items) * len(plan.variants)
        if n > s.max_batch_items:
            raise ApiError(
                ErrorCode.batch_too_large,
                f"the batch would have {n} items ({len(dataset.items)} dataset items x "
                f"{len(plan.variants)} variants); at most {s.max_batch_items}",
                {"items": n, "max_items": s.max_batch_items},
            )
        active = await st.store.active_count(owner)
        if active + n > s.max_active_jobs_per_key:
            limit = too_many_jobs(st)
            raise ApiError(
                ErrorCode.too_many_jobs,
                f"the batch's {n} items and this key's {active} queued or running jobs exceed "
                f"the limit of {s.max_active_jobs_per_key} per API key (every item counts)",
                {**limit.detail, "items": n, "active": active},
                headers=limit.headers,
            )
        recs = await batches.make_items(
            st, owner, batch_id, plan, dataset, quota.plus(upload.size), placed, public
        )
        await batches.store_items(st, recs)
        rec = batches.batch_record(batch_id, owner, plan, dataset.layout, recs, public)
        await batches.BatchStore(st).create(rec)
    except BaseException as exc:
        if isinstance(exc, ApiError):
            st.metrics.uploads_rejected[exc.code.value] += 1
        for job_id in placed:
            job = await st.store.get(job_id)
            if job is not None:
                await st.store.delete(job)
            await run_in_threadpool(blobs.delete_job_files, st, job_id)
        await run_in_threadpool(shutil.rmtree, folder, True)
        raise
    finally:
        receiving = st.uploads.get(owner, set())
        receiving.difference_update(placed)
        if not receiving:
            st.uploads.pop(owner, None)
    await run_in_threadpool(shutil.rmtree, folder / ".upload", True)
    for job in recs:
        try:
            await jobs_api.enqueue(st, job)
        except ApiError:  # that item is failed; the others run
            continue
    st.metrics.jobs_created += len(recs)
    await aggregate.trigger(st, batch_id)  # every item failed to enqueue: report now
    response.headers["Location"] = f"/v1/batches/{batch_id}"
    return await batches.batch_public(st, rec, public)


@router.get(
    "",
    response_model=BatchList,
    summary="List your batches, newest first",
    responses=error_responses(),
)
async def list_batches(
    request: Request,
    owner: Owner,
    st: State,
    cursor: Annotated[str | None, Query(pattern=BATCH_ID)] = None,
    limit: Annotated[int, Query(ge=1, le=100)] = 20,
) -> BatchList:
    bs = batches.BatchStore(st)
    ids = await bs.page(owner, cursor, limit + 1)
    more = len(ids) > limit
    ids = ids[:limit]
    base = base_url(st, request)
    items = []
    for bid in ids:
        rec = await bs.get(bid)
        if rec is not None:
            items.append(await batches.batch_public(st, rec, base))
    next_cursor = ids[-1] if more and ids else None
    next_url = next_page_url(st, request, "/v1/batches", next_cursor)
    return BatchList(items=items, next_cursor=next_cursor, next=next_url)


@router.get(
    "/{batch_id}",
    response_model=BatchPublic,
    summary="Get one batch: per-item state, and the aggregate once the report is written",
    responses=error_responses(ErrorCode.batch_not_found),
)
async def get_batch(request: Request, rec: OwnedBatch, st: State) -> BatchPublic:
    return await batches.batch_public(st, rec, base_url(st, request))


@router.post(
    "/{batch_id}/cancel",
    response_model=BatchPublic,
    summary="Cancel a batch: its pending items are canceled, finished ones kept",
    responses=error_responses(ErrorCode.batch_not_found, ErrorCode.job_not_cancelable),
)
async def cancel_batch(request: Request, rec: OwnedBatch, st: State) -> BatchPublic:
    if not rec.cancel_requested:
        if rec.report is not None or rec.finished_at is not None:
            raise ApiError(
                ErrorCode.job_not_cancelable,
                f"the batch already {rec.state.value}",
                {"state": rec.state.value},
            )
        await batches.cancel(st, rec)
    fresh = await batches.BatchStore(st).get(rec.id)
    return await batches.batch_public(st, fresh or rec, base_url(st, request))


@router.delete(
    "/{batch_id}",
    status_code=204,
    summary="Delete a finished batch, its item jobs and their files, and its report",
    responses=error_responses(ErrorCode.batch_not_found, ErrorCode.batch_active),
)
async def delete_batch(rec: OwnedBatch, st: State) -> Response:
    active = await st.store.r.scard(st.store.keys.batch_active(rec.id))  # type: ignore[misc]
    if active:
        raise ApiError(
            ErrorCode.batch_active,
            f"{active} item(s) of the batch have not ended; cancel the batch first",
            {"active": int(active)},
        )
    await batches.delete(st, rec)
    return Response(status_code=204)


@router.get(
    "/{batch_id}/report.{fmt}",
    summary="The batch's report: report.json, report.html (self-contained) or report.csv",
    response_class=Response,
    responses={
        200: {
            "content": {"application/json": {}, "text/html": {}, "text/csv": {}},
            "description": "the report file",
        },
        **error_responses(ErrorCode.batch_not_found, ErrorCode.report_not_found),
    },
)
async def report(rec: OwnedBatch, fmt: ReportFormat, st: State) -> Response:
    if not rec.report or fmt not in rec.report:
        raise ApiError(
            ErrorCode.report_not_found,
            "the batch has no report yet (it is written when the last item ends)",
            {"state": rec.state.value},
        )
    name = rec.report[fmt]
    media = batches.REPORT_MEDIA[fmt]
    headers = {"Content-Disposition": f'inline; filename="{rec.id}-{name}"'}
    if fmt == "html":  # a unique origin: the page's scripts never reach this API's origin
        headers["Content-Security-Policy"] = (
            "sandbox allow-scripts; default-src 'none'; img-src data:; "
            "style-src 'unsafe-inline'; script-src 'unsafe-inline'"
        )
    store = st.settings.open_store(st.settings.batches_dir)
    if store.remote:
        key = f"{rec.id}/{name}"
        if await run_in_threadpool(store.stat, key) is None:
            raise ApiError(ErrorCode.report_not_found, "the report file is missing", None)
        return StreamingResponse(store.read(key), media_type=media, headers=headers)
    path = st.settings.batches_dir / rec.id / name
    if not path.is_file():
        raise ApiError(ErrorCode.report_not_found, "the report file is missing", None)
    return FileResponse(path, media_type=media, headers=headers)


# -- events ------------------------------------------------------------------------------
async def follow(st: AppState, batch_id: str, after: str) -> AsyncIterator[Any]:
    """Batch events strictly after ``after``, in order; ``None`` on idle ticks. Returns
    after the final ``batch_status`` event (the report is written), or when the batch is
    deleted."""
    bs = batches.BatchStore(st)
    last = after or "0-0"

    async def finished() -> bool:
        rec = await bs.get(batch_id)
        if rec is None:
            return True
        tid = rec.terminal_event_id
        return tid is not None and not stream_id_after(tid, last)

    if await finished() and not await bs.events_after(batch_id, last, 1):
        return
    while True:
        events = await bs.read_events(batch_id, last, 200, st.settings.events_block_ms)
        if not events:
            if await finished():
                return
            yield None
            continue
        for ev in events:
            last = ev.id
            yield ev
            if isinstance(ev, BatchStatusEvent) and ev.final:
                return


@router.websocket("/{batch_id}/events")
async def events_ws(ws: WebSocket, batch_id: str, after: str = "0-0") -> None:
    """Each message is one batch event as JSON (``item``: an item's job changed state;
    ``batch_status``). Closes with 1000 after the final one; 4401, 4429, 4404, 4400 as a
    job's events socket."""
    st: AppState = ws.app.state.dm4d

    async def owned(owner: str) -> bool:
        rec = await batches.BatchStore(st).get(batch_id) if is_job_id(batch_id) else None
        return rec is not None and rec.owner == owner

    if await ws_open(ws, after, owned, "batch"):
        await ws_send(ws, st, follow(st, batch_id, after), "batch finished")


@router.get(
    "/{batch_id}/events/sse",
    summary="Batch events as Server-Sent Events (resume with Last-Event-ID)",
    response_class=StreamingResponse,
    responses={
        200: {
            "content": {"text/event-stream": {}},
            "description": "'id: <event id>', 'event: <type>', 'data: <event JSON>' per event",
        },
        **error_responses(ErrorCode.batch_not_found, ErrorCode.validation_error),
    },
)
async def events_sse(
    batch_id: str,
    owner: OwnerOrToken,
    st: State,
    after: Annotated[str | None, Query(pattern=STREAM_ID), InRange] = None,
    last_event_id: Annotated[
        str | None, Header(alias="Last-Event-ID", pattern=STREAM_ID), InRange
    ] = None,
) -> StreamingResponse:
    await owned_batch(batch_id, owner, st)
    return sse_response(st, follow(st, batch_id, last_event_id or after or "0-0"))
