"""``/v1/jobs``: create (multipart upload), read, list, cancel, retry, delete (the
artifact routes are ``service.artifacts_api``)."""

from __future__ import annotations

import hashlib
import logging
import shutil
from typing import Annotated

from fastapi import APIRouter, Depends, Header, Query, Request, Response
from fastapi.concurrency import run_in_threadpool

from api_schema import (
    ArtifactPublic,
    ErrorBody,
    InputInfo,
    JobList,
    JobPublic,
    JobState,
    LogEvent,
    StatusEvent,
)
from api_schema.errors import ERROR_STATUS, ErrorCode
from api_schema.jobs import StageProgress
from api_schema.store import JobRecord, encode_fields, is_job_id, new_job_id, utcnow
from service import job_input, queueing
from service.auth import Owner
from service.errors import ApiError
from service.probe import probe_upload
from service.state import AppState, app_state
from service.uploads import receive_upload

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


def to_public(
    rec: JobRecord, artifacts: list[ArtifactPublic], last_event_id: str | None
) -> JobPublic:
    base = f"/v1/jobs/{rec.id}"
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
        name=rec.options.name,
        created_at=rec.created_at,
        updated_at=rec.updated_at,
        started_at=rec.started_at,
        finished_at=rec.finished_at,
        cancel_requested=rec.cancel_requested,
        artifacts=artifacts,
        mask=rec.mask,
        events_url=f"{base}/events",
        last_event_id=last_event_id,
    )


async def _public(st: AppState, rec: JobRecord) -> JobPublic:
    arts = await st.store.artifacts(rec.id, f"/v1/jobs/{rec.id}")
    return to_public(rec, arts, await st.store.last_event_id(rec.id))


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


async def _replay(st: AppState, owner: str, job_id: str) -> JobPublic:
    rec = await st.store.get(job_id)
    if rec is None or rec.owner != owner:
        raise ApiError(
            ErrorCode.idempotency_in_progress,
            "a request with this Idempotency-Key is still being processed",
        )
    return await _public(st, rec)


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
            ErrorCode.too_many_jobs,
        ),
    },
)
async def create_job(
    request: Request,
    response: Response,
    owner: Owner,
    st: State,
    idempotency_key: Annotated[str | None, Header(max_length=200)] = None,
) -> JobPublic:
    s = st.settings
    key_sha = hashlib.sha256(idempotency_key.encode()).hexdigest() if idempotency_key else None
    job_id = new_job_id()
    if key_sha:
        held = await st.store.claim_idempotency(owner, key_sha, job_id, IDEMPOTENCY_TTL_S)
        if held != job_id:
            response.status_code = 200
            response.headers["Idempotent-Replayed"] = "true"
            return await _replay(st, owner, held)
    job_dir = s.jobs_dir / job_id
    receiving = st.uploads.setdefault(owner, set())
    receiving.add(job_id)
    try:
        if await st.store.active_count(owner) >= s.max_active_jobs_per_key:
            raise ApiError(
                ErrorCode.too_many_jobs,
                f"at most {s.max_active_jobs_per_key} queued or running jobs per API key",
                {"limit": s.max_active_jobs_per_key},
            )
        quota = await job_input.owner_quota(st, owner)
        if quota.left <= 0:
            raise quota.error()
        upload = await receive_upload(
            request, job_dir / ".upload" / "upload.bin", s.max_upload_bytes, quota
        )
        opts = job_input.parse_options(upload.fields.get("options"), st)
        if upload.path is None:  # receive_upload raised already; this narrows the type
            raise ApiError(ErrorCode.missing_video, "the request has no 'video' file part")
        limits = job_input.probe_limits(st, opts.preset, upload.size)
        quota = quota.plus(upload.size)
        probe = await run_in_threadpool(probe_upload, upload.path, limits, upload.filename, quota)
        job_input.check_prompt(opts, probe.width, probe.height)
        await run_in_threadpool(
            job_input.place_input, job_dir, upload.path, upload.filename, probe, limits, quota
        )
        shutil.rmtree(job_dir / ".upload", ignore_errors=True)
        now = utcnow()
        rec = JobRecord(
            id=job_id,
            owner=owner,
            stages=job_input.stages_for(opts, st),
            options=opts,
            input=InputInfo(
                filename=upload.filename,
                size_bytes=upload.size,
                kind=probe.kind,
                frames=probe.frames,
                width=probe.width,
                height=probe.height,
                fps=probe.fps,
                codec=probe.codec,
            ),
            created_at=now,
            updated_at=now,
            idempotency_sha=key_sha,
        )
        await st.store.create(
            rec, StatusEvent(job_id=job_id, time=now, state=JobState.queued, progress=0.0)
        )
    except BaseException as exc:  # rejected or broken off: nothing of it stays behind
        if isinstance(exc, ApiError):
            st.metrics.uploads_rejected[exc.code.value] += 1
        if key_sha:
            await st.store.release_idempotency(owner, key_sha, job_id)
        await run_in_threadpool(shutil.rmtree, job_dir, True)
        raise
    finally:  # from here on the job's folder counts as one of the owner's jobs
        receiving.discard(job_id)
        if not receiving:
            st.uploads.pop(owner, None)
    await _enqueue(st, rec)
    st.metrics.jobs_created += 1
    response.headers["Location"] = f"/v1/jobs/{job_id}"
    fresh = await st.store.get(job_id)
    return await _public(st, fresh or rec)


async def _enqueue(st: AppState, rec: JobRecord) -> None:
    try:
        ids = await run_in_threadpool(
            queueing.enqueue_chain, st.rq, st.settings, rec.id, rec.stages, rec.generation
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
    owner: Owner,
    st: State,
    state: JobState | None = None,
    batch: Annotated[str | None, Query(pattern=r"^[A-Za-z0-9._-]{1,64}$")] = None,
    cursor: Annotated[str | None, Query(pattern=r"^[0-9a-f]{23}$")] = None,
    limit: Annotated[int, Query(ge=1, le=100)] = 20,
) -> JobList:
    found: list[JobRecord] = []
    pos = cursor
    scanned = 0
    chunk = max(limit * 2, 50)
    while len(found) < limit and scanned < MAX_LIST_SCAN:
        ids = await st.store.page(owner, batch, pos, chunk)
        if not ids:
            break
        for jid, rec in zip(ids, await st.store.get_many(ids), strict=True):
            pos = jid
            scanned += 1
            if rec is not None and (state is None or rec.state == state):
                found.append(rec)
                if len(found) == limit:
                    break
    bases = [f"/v1/jobs/{r.id}" for r in found]
    arts = await st.store.artifacts_many([r.id for r in found], bases)
    last = await st.store.last_event_ids([r.id for r in found])
    items = [to_public(r, a, e) for r, a, e in zip(found, arts, last, strict=True)]
    more = pos is not None and bool(await st.store.page(owner, batch, pos, 1))
    next_cursor = pos if more else None
    return JobList(items=items, next_cursor=next_cursor)


@router.get(
    "/{job_id}",
    response_model=JobPublic,
    summary="Get one job",
    responses=error_responses(ErrorCode.job_not_found),
)
async def get_job(rec: OwnedJob, st: State) -> JobPublic:
    return await _public(st, rec)


@router.post(
    "/{job_id}/cancel",
    response_model=JobPublic,
    summary="Cancel a job (a running stage stops at its next step)",
    responses={
        202: {"model": JobPublic, "description": "cancel requested; the running stage is stopping"},
        **error_responses(ErrorCode.job_not_found, ErrorCode.job_not_cancelable),
    },
)
async def cancel_job(rec: OwnedJob, st: State, response: Response) -> JobPublic:
    if rec.state == JobState.canceled:
        return await _public(st, rec)
    if rec.state.terminal:
        raise ApiError(
            ErrorCode.job_not_cancelable,
            f"the job already {rec.state.value}",
            {"state": rec.state.value},
        )
    now = utcnow()
    await st.store.transition(
        rec,
        None,
        "*",
        LogEvent(job_id=rec.id, time=now, stage=rec.stage, message="cancel requested"),
        encode_fields({"cancel_requested": True, "cancel_requested_at": now.timestamp()}),
    )
    running = await run_in_threadpool(queueing.cancel_pending, st.rq, rec.rq_ids)
    if not running:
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
    else:
        response.status_code = 202
    fresh = await st.store.get(rec.id)
    return await _public(st, fresh or rec)


@router.post(
    "/{job_id}/retry",
    response_model=JobPublic,
    summary="Run a failed or canceled job again (finished stages are not recomputed)",
    responses=error_responses(
        ErrorCode.job_not_found,
        ErrorCode.job_not_retryable,
        ErrorCode.too_many_jobs,
        ErrorCode.disk_quota_exceeded,
    ),
)
async def retry_job(rec: OwnedJob, st: State) -> JobPublic:
    if rec.state not in (JobState.failed, JobState.canceled):
        raise ApiError(
            ErrorCode.job_not_retryable,
            f"only failed or canceled jobs can be retried; this one is {rec.state.value}",
            {"state": rec.state.value},
        )
    if await st.store.active_count(rec.owner) >= st.settings.max_active_jobs_per_key:
        raise ApiError(
            ErrorCode.too_many_jobs,
            f"at most {st.settings.max_active_jobs_per_key} queued or running jobs per API key",
        )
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
    await _enqueue(st, fresh)
    return await _public(st, (await st.store.get(rec.id)) or fresh)


@router.delete(
    "/{job_id}",
    status_code=204,
    summary="Delete a finished job, its events and its files",
    responses=error_responses(ErrorCode.job_not_found, ErrorCode.job_active),
)
async def delete_job(rec: OwnedJob, st: State) -> Response:
    if not rec.state.terminal:
        raise ApiError(
            ErrorCode.job_active, "cancel the job before deleting it", {"state": rec.state.value}
        )
    await st.store.delete(rec)
    await run_in_threadpool(shutil.rmtree, st.settings.jobs_dir / rec.id, True)
    return Response(status_code=204)
