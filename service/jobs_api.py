"""``/v1/jobs``: create (multipart upload), read, list, cancel, retry, delete (the
artifact routes are ``service.artifacts_api``)."""

from __future__ import annotations

import hashlib
import logging
import shutil
import time
from typing import Annotated

from fastapi import APIRouter, Depends, Header, Query, Request, Response
from fastapi.concurrency import run_in_threadpool

from api_schema import (
    ErrorBody,
    JobList,
    JobOptions,
    JobPublic,
    JobState,
    LogEvent,
    StatusEvent,
)
from api_schema.errors import ERROR_STATUS, ErrorCode
from api_schema.store import JobRecord, encode_fields, is_job_id, new_job_id, utcnow
from service import aggregate, blobs, job_input, queueing, webhooks
from service.auth import Owner
from service.errors import ApiError
from service.probe import probe_upload
from service.state import AppState, app_state
from service.uploads import Upload, receive_upload
from service.views import base_url, job_public, jobs_public, next_page_url

log = logging.getLogger(__name__)
router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

IDEMPOTENCY_TTL_S = 24 * 3600
MAX_LIST_SCAN = 2000  # records examined per list request when filtering by state


def error_responses(*codes: ErrorCode) -> dict[int | str, dict[str, object]]:
    """OpenAPI ``responses`` entries for the listed error codes (grouped by status)."""
    out: dict[int | str, dict[str, object]] = {}
    for code in (ErrorCode.unauthorized, ErrorCode.too_many_auth_failures, *codes):
        status = ERROR_STATUS[code]
        entry = out.setdefault(status, {"model": ErrorBody, "description": ""})
        desc = str(entry["description"])
        entry["description"] = f"{desc}, {code.value}" if desc else code.value
    return out


async def _public(st: AppState, rec: JobRecord, request: Request) -> JobPublic:
    return await job_public(st, rec, base_url(st, request))


async def owned_job(
    job_id: str, owner: Owner, st: Annotated[AppState, Depends(app_state)]
) -> JobRecord:
    """The job if it exists and belongs to ``owner``; 404 otherwise (others' jobs too)."""
    rec = await st.store.get(job_id) if is_job_id(job_id) else None
    if rec is None or rec.owner != owner:
        raise ApiError(ErrorCode.job_not_found, f"no job {job_id!r}", {"job_id": job_id})
    return rec


OwnedJob = Annotated[JobRecord, Depends(owned_job)]
State = Annotated[AppState, Depends(app_state)]

_CREATE_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["video"],
                    "properties": {
                        "video": {
                            "type": "string",
                            "format": "binary",
                            "description": "a video (mp4/mov/webm/gif/...) or a zip of frames",
                        },
                        "options": {
                            "type": "string",
                            "description": "JobOptions as a JSON string",
                            "contentMediaType": "application/json",
                        },
                    },
                }
            }
        },
    }
}


def _request_sha(opts: JobOptions, upload: Upload) -> str:
    """What a create request asks for: its options (as parsed, so ``refine.steps`` and
    ``refine_steps`` are one request) and the upload's bytes."""
    return hashlib.sha256(f"{opts.model_dump_json()}\n{upload.sha256}".encode()).hexdigest()


async def _replay(st: AppState, request: Request, owner: str, job_id: str) -> JobPublic:
    """The job an earlier request with this Idempotency-Key made, if this request asks for
    the same (its body is read to compare); 409 otherwise."""
    s = st.settings
    scratch = s.jobs_dir / ".replay" / new_job_id()
    try:
        upload = await receive_upload(request, scratch / "upload.bin", s.max_upload_bytes, None)
        opts = job_input.parse_options(upload.fields.get("options"), st)
    finally:
        await run_in_threadpool(shutil.rmtree, scratch, True)
    rec = await st.store.get(job_id)
    if rec is None or rec.owner != owner:
        raise ApiError(
            ErrorCode.idempotency_in_progress,
            "a request with this Idempotency-Key is still being processed",
        )
    if rec.request_sha is not None and rec.request_sha != _request_sha(opts, upload):
        raise ApiError(
            ErrorCode.idempotency_conflict,
            "this Idempotency-Key was used for a request with another body (options or "
            "file); use a new key for a new job",
            {"job_id": job_id},
        )
    return await _public(st, rec, request)


def _prefer_wait(header: str | None, cap: int) -> int | None:
    """Seconds of ``Prefer: wait=N`` (RFC 7240), capped; None without it."""
    for pref in (header or "").split(","):
        name, _, value = pref.strip().partition("=")
        if name.strip().lower() == "wait" and value.strip().isdigit():
            return min(int(value.strip()), cap)
    return None


async def _wait_terminal(st: AppState, job_id: str, seconds: float) -> None:
    """Return when the job is in a terminal state or ``seconds`` have passed."""
    deadline = time.monotonic() + seconds
    last = await st.store.last_event_id(job_id) or "0-0"
    while (left := deadline - time.monotonic()) > 0:
        rec = await st.store.get(job_id)
        if rec is None or rec.state.terminal:
            return
        block = max(1, min(int(left * 1000), st.settings.events_block_ms))
        events = await st.store.read_events(job_id, last, 100, block)
        if events:
            last = events[-1].id


def too_many_jobs(st: AppState) -> ApiError:
    s = st.settings
    return ApiError(
        ErrorCode.too_many_jobs,
        f"at most {s.max_active_jobs_per_key} queued or running jobs per API key",
        {"limit": s.max_active_jobs_per_key, "retry_after_s": s.too_many_jobs_retry_after_s},
        headers={"Retry-After": str(s.too_many_jobs_retry_after_s)},
    )


@router.post(
    "",
    status_code=201,
    response_model=JobPublic,
    summary="Create a job from an uploaded video",
    openapi_extra=_CREATE_BODY,
    responses={
        200: {"model": JobPublic, "description": "replayed: the job made earlier with this key"},
        **error_responses(
            ErrorCode.invalid_request,
            ErrorCode.idempotency_in_progress,
            ErrorCode.idempotency_conflict,
            ErrorCode.upload_too_large,
            ErrorCode.archive_too_large,
            ErrorCode.archive_too_many_members,
            ErrorCode.disk_quota_exceeded,
            ErrorCode.unsupported_media_type,
            ErrorCode.not_a_video,
            ErrorCode.invalid_options,
            ErrorCode.missing_video,
            ErrorCode.empty_upload,
            ErrorCode.truncated_video,
            ErrorCode.video_too_long,
            ErrorCode.frame_too_large,
            ErrorCode.prompt_outside_frame,
            ErrorCode.webhook_not_allowed,
            ErrorCode.guidance_unavailable,
            ErrorCode.too_many_jobs,
            ErrorCode.no_capable_worker,
        ),
    },
)
async def create_job(
    request: Request,
    response: Response,
    owner: Owner,
    st: State,
    idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
    prefer: Annotated[
        str | None,
        Header(
            max_length=200,
            description="'wait=N': answer when the job has ended or after N seconds "
            "(at most DM4D_MAX_PREFER_WAIT_S)",
        ),
    ] = None,
) -> JobPublic:
    s = st.settings
    key_sha = hashlib.sha256(idempotency_key.encode()).hexdigest() if idempotency_key else None
    job_id = new_job_id()
    if key_sha:
        held = await st.store.claim_idempotency(owner, key_sha, job_id, IDEMPOTENCY_TTL_S)
        if held != job_id:
            response.status_code = 200
            response.headers["Idempotent-Replayed"] = "true"
            return await _replay(st, request, owner, held)
    job_dir = s.jobs_dir / job_id
    receiving = st.uploads.setdefault(owner, set())
    receiving.add(job_id)
    try:
        if await st.store.active_count(owner) >= s.max_active_jobs_per_key:
            raise too_many_jobs(st)
        quota = await job_input.owner_quota(st, owner)
        if quota.left <= 0:
            raise quota.error()
        upload = await receive_upload(
            request, job_dir / ".upload" / "upload.bin", s.max_upload_bytes, quota
        )
        opts = job_input.parse_options(upload.fields.get("options"), st)
        if upload.path is None:  # receive_upload raised already; this narrows the type
            raise ApiError(ErrorCode.missing_video, "the request has no 'video' file part")
        await job_input.check_capable_worker(st, opts)
        if opts.webhook:
            await webhooks.check_webhook(opts.webhook, st)
        limits = job_input.probe_limits(st, opts.preset, upload.size)
        quota = quota.plus(upload.size)
        probe = await run_in_threadpool(probe_upload, upload.path, limits, upload.filename, quota)
        job_input.check_prompt(opts, probe.width, probe.height)
        await run_in_threadpool(
            job_input.place_input, job_dir, upload.path, upload.filename, probe, limits, quota
        )
        shutil.rmtree(job_dir / ".upload", ignore_errors=True)
        await run_in_threadpool(blobs.publish_job_dir, blobs.store_of(st), job_dir)
        now = utcnow()
        rec = JobRecord(
            id=job_id,
            owner=owner,
            stages=job_input.stages_for(opts, st),
            options=opts,
            input=probe.input_info(upload.filename, upload.size),
            created_at=now,
            updated_at=now,
            idempotency_sha=key_sha,
            request_sha=_request_sha(opts, upload),
            public_base=base_url(st, request),
        )
        await st.store.create(
            rec, StatusEvent(job_id=job_id, time=now, state=JobState.queued, progress=0.0)
        )
    except BaseException as exc:  # rejected or broken off: nothing of it stays behind
        if isinstance(exc, ApiError):
            st.metrics.uploads_rejected[exc.code.value] += 1
        if key_sha:
            await st.store.release_idempotency(owner, key_sha, job_id)
        await run_in_threadpool(blobs.delete_job_files, st, job_id)
        raise
    finally:  # from here on the job's folder counts as one of the owner's jobs
        receiving.discard(job_id)
        if not receiving:
            st.uploads.pop(owner, None)
    await _enqueue(st, rec)
    st.metrics.jobs_created += 1
    response.headers["Location"] = f"/v1/jobs/{job_id}"
    wait = _prefer_wait(prefer, s.max_prefer_wait_s)
    if wait is not None:
        await _wait_terminal(st, job_id, wait)
        response.headers["Preference-Applied"] = f"wait={wait}"
    fresh = await st.store.get(job_id)
    return await _public(st, fresh or rec, request)


async def enqueue(st: AppState, rec: JobRecord) -> None:
    """Enqueue the job's chain (a batch item's on the batch queues); a job that cannot be
    queued is ``failed`` and the error is ApiError ``internal_error``."""
    await _enqueue(st, rec)


async def _enqueue(st: AppState, rec: JobRecord) -> None:
    try:
        ids = await run_in_threadpool(
            queueing.enqueue_chain,
            st.rq,
            st.settings,
            rec.id,
            rec.stages,
            rec.generation,
            rec.options.preset,
            rec.options.stage_models(),
            rec.batch_id is not None,
        )
    except Exception as exc:
        log.exception("enqueue failed for job %s", rec.id)
        err = ErrorBody(code=ErrorCode.internal_error.value, message=f"could not enqueue: {exc}")
        now = utcnow()
        await st.store.transition(
            rec,
            JobState.failed,
            "*",
            StatusEvent(job_id=rec.id, time=now, state=JobState.failed, error=err),
            encode_fields(
                {"error": err.model_dump(mode="json"), "updated_at": now, "finished_at": now}
            ),
        )
        raise ApiError(ErrorCode.internal_error, "the job could not be queued") from exc
    await st.store.set_fields(rec.id, encode_fields({"rq_ids": ids}))


@router.get(
    "", response_model=JobList, summary="List your jobs, newest first", responses=error_responses()
)
async def list_jobs(
    request: Request,
    owner: Owner,
    st: State,
    state: JobState | None = None,
    batch: Annotated[str | None, Query(pattern=r"^[A-Za-z0-9._-]{1,64}$")] = None,
    batch_id: Annotated[
        str | None, Query(pattern=r"^[0-9a-f]{23}$", description="items of this batch")
    ] = None,
    cursor: Annotated[str | None, Query(pattern=r"^[0-9a-f]{23}$")] = None,
    limit: Annotated[int, Query(ge=1, le=100)] = 20,
) -> JobList:
    found: list[JobRecord] = []
    pos = cursor
    scanned = 0
    chunk = max(limit * 2, 50)
    while len(found) < limit and scanned < MAX_LIST_SCAN:
        ids = await st.store.page(owner, batch, pos, chunk, batch_id)
        if not ids:
            break
        for jid, rec in zip(ids, await st.store.get_many(ids), strict=True):
            pos = jid
            scanned += 1
            if (
                rec is not None
                and rec.owner == owner
                and (state is None or rec.state == state)
                and (batch is None or rec.batch == batch)
            ):
                found.append(rec)
                if len(found) == limit:
                    break
    items = await jobs_public(st, found, base_url(st, request))
    more = pos is not None and bool(await st.store.page(owner, batch, pos, 1, batch_id))
    next_cursor = pos if more else None
    next_url = next_page_url(st, request, "/v1/jobs", next_cursor)
    return JobList(items=items, next_cursor=next_cursor, next=next_url)


@router.get(
    "/{job_id}",
    response_model=JobPublic,
    summary="Get one job",
    responses=error_responses(ErrorCode.job_not_found),
)
async def get_job(request: Request, rec: OwnedJob, st: State) -> JobPublic:
    return await _public(st, rec, request)


@router.post(
    "/{job_id}/cancel",
    response_model=JobPublic,
    summary="Cancel a job (a running stage stops at its next step)",
    responses={
        202: {"model": JobPublic, "description": "cancel requested; the running stage is stopping"},
        **error_responses(ErrorCode.job_not_found, ErrorCode.job_not_cancelable),
    },
)
async def cancel_job(request: Request, rec: OwnedJob, st: State, response: Response) -> JobPublic:
    if rec.state == JobState.canceled:
        return await _public(st, rec, request)
    if rec.state.terminal:
        raise ApiError(
            ErrorCode.job_not_cancelable,
            f"the job already {rec.state.value}",
            {"state": rec.state.value},
        )
    running = await request_cancel(st, [rec])
    if running:
        response.status_code = 202
    elif rec.batch_id:  # it may have been its batch's last item
        await aggregate.trigger(st, rec.batch_id)
    fresh = await st.store.get(rec.id)
    return await _public(st, fresh or rec, request)


async def request_cancel(st: AppState, recs: list[JobRecord]) -> set[str]:
    """Cancel jobs that are not terminal: the flag first (a stage about to start sees it),
    then their RQ jobs that have not started; a job with nothing running is ``canceled``
    at once. The ids of the jobs whose running stage is still stopping."""
    now = utcnow()
    live = [r for r in recs if not r.state.terminal]
    for rec in live:
        await st.store.transition(
            rec,
            None,
            "*",
            LogEvent(job_id=rec.id, time=now, stage=rec.stage, message="cancel requested"),
            encode_fields({"cancel_requested": True, "cancel_requested_at": now.timestamp()}),
        )

    def cancel_all() -> list[list[str]]:
        return [queueing.cancel_pending(st.rq, rec.rq_ids) for rec in live]

    still = await run_in_threadpool(cancel_all)
    running: set[str] = set()
    for rec, busy in zip(live, still, strict=True):
        if busy:
            running.add(rec.id)
            continue
        await st.store.transition(
            rec,
            JobState.canceled,
            "*",
            StatusEvent(
                job_id=rec.id,
                time=now,
                state=JobState.canceled,
                stage=rec.stage,
                progress=rec.progress,
            ),
            encode_fields({"updated_at": now, "finished_at": now}),
        )
    return running


@router.post(
    "/{job_id}/retry",
    response_model=JobPublic,
    summary="Run a failed or canceled job again (finished stages are not recomputed)",
    responses=error_responses(
        ErrorCode.job_not_found,
        ErrorCode.job_not_retryable,
        ErrorCode.part_of_batch,
        ErrorCode.too_many_jobs,
        ErrorCode.disk_quota_exceeded,
        ErrorCode.invalid_options,
        ErrorCode.guidance_unavailable,
    ),
)
async def retry_job(request: Request, rec: OwnedJob, st: State) -> JobPublic:
    if rec.batch_id:
        raise ApiError(
            ErrorCode.part_of_batch,
            "an item of a batch is not retried on its own; create a new batch",
            {"batch_id": rec.batch_id},
        )
    if rec.state not in (JobState.failed, JobState.canceled):
        raise ApiError(
            ErrorCode.job_not_retryable,
            f"only failed or canceled jobs can be retried; this one is {rec.state.value}",
            {"state": rec.state.value},
        )
    if rec.expired and ("inputs" in rec.expired or "intermediates" in rec.expired):
        raise ApiError(
            ErrorCode.job_not_retryable,
            "the job's files were deleted (retention); create a new job",
            {"deleted": sorted(rec.expired)},
        )
    job_input.check_guidance(rec.options, st.settings.model_names)  # still registered?
    if await st.store.active_count(rec.owner) >= st.settings.max_active_jobs_per_key:
        raise too_many_jobs(st)
    quota = await job_input.owner_quota(st, rec.owner)
    if quota.left <= 0:  # its stages will write more
        raise quota.error()
    now = utcnow()
    gen = rec.generation + 1
    ok = await st.store.transition(
        rec,
        JobState.queued,
        "failed,canceled",
        StatusEvent(
            job_id=rec.id, time=now, state=JobState.queued, stage=rec.stage, progress=rec.progress
        ),
        encode_fields(
            {
                "generation": gen,
                "error": None,
                "cancel_requested": False,
                "cancel_requested_at": None,
                "terminal_event_id": None,
                "finished_at": None,
                "last_failure": "user_retry",
                "updated_at": now,
            }
        ),
    )
    if ok is None:
        raise ApiError(ErrorCode.job_not_retryable, "the job changed state; try again")
    fresh = await st.store.get(rec.id)
    if fresh is None:  # deleted between the transition and now: no 500 from an assert
        raise ApiError(ErrorCode.job_not_found, f"no job {rec.id!r}", {"job_id": rec.id})
    if fresh.options.webhook:  # the new run's events are sent too
        await st.store.r.sadd(st.store.keys.webhook_jobs(), rec.id)
    await _enqueue(st, fresh)
    return await _public(st, (await st.store.get(rec.id)) or fresh, request)


@router.delete(
    "/{job_id}",
    status_code=204,
    summary="Delete a finished job, its events and its files",
    responses=error_responses(
        ErrorCode.job_not_found, ErrorCode.job_active, ErrorCode.part_of_batch
    ),
)
async def delete_job(rec: OwnedJob, st: State) -> Response:
    if rec.batch_id:
        raise ApiError(
            ErrorCode.part_of_batch,
            "an item of a batch is deleted with its batch (DELETE /v1/batches/{id})",
            {"batch_id": rec.batch_id},
        )
    if not rec.state.terminal:
        raise ApiError(
            ErrorCode.job_active, "cancel the job before deleting it", {"state": rec.state.value}
        )
    await st.store.delete(rec)
    await run_in_threadpool(blobs.delete_job_files, st, rec.id)
    return Response(status_code=204)
