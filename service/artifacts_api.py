"""``/v1/jobs/{id}/artifacts``: list a job's files and download one (HTTP Range)."""

from __future__ import annotations

import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Depends, Header, Request, Response

from api_schema import ArtifactList, ArtifactPublic
from api_schema.errors import ErrorCode
from api_schema.store import JobRecord
from service.blobs import send_blob
from service.errors import ApiError
from service.jobs_api import OwnedJob, State, error_responses
from service.ranges import file_response
from service.state import AppState

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])

ARTIFACT_NAME_RE = re.compile(r"^[A-Za-z0-9_-][A-Za-z0-9._-]*(/[A-Za-z0-9_-][A-Za-z0-9._-]*){0,7}$")
# No file can have a longer name (NAME_MAX), and no artifact a longer path than we allow;
# such names are not found without asking the file system (which would fail ENAMETOOLONG).
MAX_NAME_PART_BYTES = 255
MAX_NAME_BYTES = 1024


@router.get(
    "/{job_id}/artifacts",
    response_model=ArtifactList,
    summary="List the files the job's stages produced",
    responses=error_responses(ErrorCode.job_not_found),
)
async def list_artifacts(rec: OwnedJob, st: State) -> ArtifactList:
    return ArtifactList(items=await st.store.artifacts(rec.id, f"/v1/jobs/{rec.id}"))


def check_artifact_name(name: str) -> None:
    """400 for a name that is not a plain relative path, 404 for one no file can have."""
    if not ARTIFACT_NAME_RE.match(name) or any(p in ("..", ".") for p in name.split("/")):
        raise ApiError(ErrorCode.invalid_artifact_name, "invalid artifact name", {"name": name})
    if len(name) > MAX_NAME_BYTES or max(len(p) for p in name.split("/")) > MAX_NAME_PART_BYTES:
        raise ApiError(  # the pattern admits ASCII only, so characters are bytes
            ErrorCode.artifact_not_found,
            "no artifact has a name this long",
            {"name": name, "max_part_bytes": MAX_NAME_PART_BYTES, "max_bytes": MAX_NAME_BYTES},
        )


def resolve_artifact(jobs_dir: Path, job_id: str, name: str) -> Path:
    """The file of artifact ``name`` inside the job folder. Rejects names that are not
    plain relative paths and any path that resolves outside the folder (symlinks too)."""
    check_artifact_name(name)
    root = (jobs_dir / job_id).resolve()
    path = (root / name).resolve()
    if not path.is_relative_to(root) or path == root:
        raise ApiError(ErrorCode.invalid_artifact_name, "invalid artifact name", {"name": name})
    if not path.is_file():
        raise ApiError(ErrorCode.artifact_not_found, f"no artifact {name!r}", {"name": name})
    return path


DOWNLOAD_RESPONSES: dict[int | str, dict[str, object]] = {
    200: {"content": {"application/octet-stream": {}}, "description": "the file"},
    206: {"content": {"application/octet-stream": {}}, "description": "the requested range"},
    304: {"description": "If-None-Match matched the ETag: the client's copy is current"},
}


@dataclass(frozen=True)
class Conditional:
    """The request headers a download answers to (Range, If-None-Match, If-Range)."""

    method: str
    range: str | None
    if_none_match: str | None
    if_range: str | None

    async def serve(
        self, st: AppState, job_id: str, name: str, art: ArtifactPublic, filename: str
    ) -> Response:
        """Artifact ``name`` of the job from wherever the store keeps it."""
        remote = await send_blob(
            st,
            job_id,
            name,
            art,
            filename,
            method=self.method,
            range_header=self.range,
            if_none_match=self.if_none_match,
            if_range=self.if_range,
        )
        if remote is not None:
            return remote
        return self.send(resolve_artifact(st.settings.jobs_dir, job_id, name), art, filename)

    def send(self, path: Path, art: ArtifactPublic, filename: str) -> Response:
        """The file (or its part, its headers, a 304) for this request."""
        return file_response(
            path,
            self.range,
            method=self.method,
            sha256=art.sha256,
            if_none_match=self.if_none_match,
            if_range=self.if_range,
            filename=filename,
            inline=art.media_type.startswith(("video/", "image/")),
        )


def conditional(
    request: Request,
    range_header: Annotated[str | None, Header(alias="Range")] = None,
    if_none_match: Annotated[str | None, Header()] = None,
    if_range: Annotated[str | None, Header()] = None,
) -> Conditional:
    return Conditional(request.method, range_header, if_none_match, if_range)


Download = Annotated[Conditional, Depends(conditional)]


def gone_or_missing(rec: JobRecord, name: str) -> ApiError:
    """404, or 410 ``artifact_expired`` once the retention sweep deleted files of the job."""
    if rec.expired:
        return ApiError(
            ErrorCode.artifact_expired,
            f"{name!r} is no longer kept (retention)",
            {"name": name, "deleted": sorted(rec.expired)},
        )
    return ApiError(ErrorCode.artifact_not_found, f"no artifact {name!r}", {"name": name})


def download_route(
    api: APIRouter, path: str, summary: str, *codes: ErrorCode
) -> Callable[[Callable[..., Any]], Callable[..., Any]]:
    """GET (documented) and HEAD (the same handler) of a file download."""

    def register(fn: Callable[..., Any]) -> Callable[..., Any]:
        responses = {**DOWNLOAD_RESPONSES, **error_responses(*codes)}
        get = api.get(path, summary=summary, response_class=Response, responses=responses)
        return api.head(path, include_in_schema=False)(get(fn))

    return register


@download_route(
    router,
    "/{job_id}/artifacts/{name:path}",
    "Download an artifact (Range, HEAD, ETag/If-None-Match)",
    ErrorCode.job_not_found,
    ErrorCode.artifact_not_found,
    ErrorCode.invalid_artifact_name,
    ErrorCode.range_not_satisfiable,
    ErrorCode.artifact_expired,
)
async def download_artifact(name: str, rec: OwnedJob, st: State, dl: Download) -> Response:
    art = await st.store.artifact(rec.id, name)
    if art is None:
        check_artifact_name(name)
        raise gone_or_missing(rec, name)
    return await dl.serve(st, rec.id, name, art, f"{rec.id}-{name.replace('/', '-')}")
