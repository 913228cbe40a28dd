"""Error bodies and the documented error codes.

Every error the API returns, and every job failure, is ``{code, message, detail}``:
``code`` is a stable machine-readable string from ``ErrorCode``, ``message`` is for
people, ``detail`` carries structured context (validation errors, limits, sizes).
"""

from __future__ import annotations

from enum import Enum
from typing import Any

from pydantic import BaseModel, ConfigDict, Field


class ErrorCode(str, Enum):  # noqa: UP042 - str mixin, as RQ and FastAPI do
    """Stable error codes. ``ERROR_STATUS`` gives the HTTP status of each API error."""

    # request shape
    invalid_request = "invalid_request"
    validation_error = "validation_error"
    invalid_options = "invalid_options"
    unsupported_media_type = "unsupported_media_type"
    missing_video = "missing_video"
    # auth / lookup
    unauthorized = "unauthorized"
    not_found = "not_found"
    job_not_found = "job_not_found"
    artifact_not_found = "artifact_not_found"
    invalid_artifact_name = "invalid_artifact_name"
    method_not_allowed = "method_not_allowed"
    output_not_found = "output_not_found"
    batch_not_found = "batch_not_found"
    report_not_found = "report_not_found"
    artifact_expired = "artifact_expired"
    invalid_signature = "invalid_signature"
    signature_expired = "signature_expired"
    # upload content
    upload_too_large = "upload_too_large"
    archive_too_large = "archive_too_large"
    archive_too_many_members = "archive_too_many_members"
    disk_quota_exceeded = "disk_quota_exceeded"
    empty_upload = "empty_upload"
    not_a_video = "not_a_video"
    truncated_video = "truncated_video"
    video_too_long = "video_too_long"
    frame_too_large = "frame_too_large"
    prompt_outside_frame = "prompt_outside_frame"
    webhook_not_allowed = "webhook_not_allowed"
    guidance_unavailable = "guidance_unavailable"
    invalid_dataset = "invalid_dataset"
    batch_too_large = "batch_too_large"
    # state conflicts and limits
    job_not_cancelable = "job_not_cancelable"
    job_not_retryable = "job_not_retryable"
    job_active = "job_active"
    batch_active = "batch_active"
    part_of_batch = "part_of_batch"
    idempotency_in_progress = "idempotency_in_progress"
    idempotency_conflict = "idempotency_conflict"
    too_many_jobs = "too_many_jobs"
    too_many_auth_failures = "too_many_auth_failures"
    range_not_satisfiable = "range_not_satisfiable"
    # server side
    internal_error = "internal_error"
    not_ready = "not_ready"
    no_capable_worker = "no_capable_worker"
    # job failures (JobPublic.error.code; never an HTTP status)
    stage_failed = "stage_failed"
    stage_unavailable = "stage_unavailable"
    stage_timeout = "stage_timeout"
    worker_lost = "worker_lost"
    invalid_input = "invalid_input"


ERROR_STATUS: dict[ErrorCode, int] = {
    ErrorCode.invalid_request: 400,
    ErrorCode.invalid_artifact_name: 400,
    ErrorCode.unauthorized: 401,
    ErrorCode.not_found: 404,
    ErrorCode.job_not_found: 404,
    ErrorCode.artifact_not_found: 404,
    ErrorCode.output_not_found: 404,
    ErrorCode.batch_not_found: 404,
    ErrorCode.report_not_found: 404,
    ErrorCode.artifact_expired: 410,
    ErrorCode.invalid_signature: 403,
    ErrorCode.signature_expired: 403,
    ErrorCode.method_not_allowed: 405,
    ErrorCode.job_not_cancelable: 409,
    ErrorCode.job_not_retryable: 409,
    ErrorCode.job_active: 409,
    ErrorCode.batch_active: 409,
    ErrorCode.part_of_batch: 409,
    ErrorCode.idempotency_in_progress: 409,
    ErrorCode.idempotency_conflict: 409,
    ErrorCode.upload_too_large: 413,
    ErrorCode.archive_too_large: 413,
    ErrorCode.archive_too_many_members: 413,
    ErrorCode.disk_quota_exceeded: 413,
    ErrorCode.batch_too_large: 413,
    ErrorCode.unsupported_media_type: 415,
    ErrorCode.not_a_video: 415,
    ErrorCode.range_not_satisfiable: 416,
    ErrorCode.validation_error: 422,
    ErrorCode.invalid_options: 422,
    ErrorCode.missing_video: 422,
    ErrorCode.empty_upload: 422,
    ErrorCode.truncated_video: 422,
    ErrorCode.video_too_long: 422,
    ErrorCode.frame_too_large: 422,
    ErrorCode.prompt_outside_frame: 422,
    ErrorCode.webhook_not_allowed: 422,
    ErrorCode.guidance_unavailable: 422,
    ErrorCode.invalid_dataset: 422,
    ErrorCode.too_many_jobs: 429,
    ErrorCode.too_many_auth_failures: 429,
    ErrorCode.internal_error: 500,
    ErrorCode.not_ready: 503,
    ErrorCode.no_capable_worker: 503,
}


class ErrorBody(BaseModel):
    """The body of every error response, and the ``error`` of a failed job."""

    model_config = ConfigDict(extra="forbid")

    code: str = Field(description="stable machine-readable code (see ErrorCode)")
    message: str = Field(description="human-readable explanation")
    detail: Any = Field(default=None, description="structured context; shape depends on the code")


# Kept as an alias: the job record's error and the HTTP error body are one model.
ErrorInfo = ErrorBody
