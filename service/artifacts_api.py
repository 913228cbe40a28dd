"""``/v1/jobs/{id}/artifacts``: list a job's files and download one (HTTP Range)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Annotated

from fastapi import APIRouter, Header, Response

from api_schema import ArtifactList
from api_schema.errors import ErrorCode
from service.errors import ApiError
from service.jobs_api import OwnedJob, State, error_responses
from service.ranges import file_response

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


def resolve_artifact(jobs_dir: Path, job_id: str, name: str) -> Path:
    """The file of artifact ``name`` inside the job folder. Rejects names that are not
    plain relative paths and any path that resolves outside the folder (symlinks too)."""
    if not ARTIFACT_NAME_RE.match(name) or any(p in ("..", ".") for p in name.split("/")):
        raise ApiError(ErrorCode.invalid_artifact_name, "invalid artifact name", {"name": name})
    if len(name) > MAX_NAME_BYTES or max(len(p) for p in name.split("/")) > MAX_NAME_PART_BYTES:
        raise ApiError(  # the pattern admits ASCII only, so characters are bytes
            ErrorCode.artifact_not_found,
            "no artifact has a name this long",
            {"name": name, "max_part_bytes": MAX_NAME_PART_BYTES, "max_bytes": MAX_NAME_BYTES},
        )
    root = (jobs_dir / job_id).resolve()
    path = (root / name).resolve()
    if not path.is_relative_to(root) or path == root:
        raise ApiError(ErrorCode.invalid_artifact_name, "invalid artifact name", {"name": name})
    if not path.is_file():
        raise ApiError(ErrorCode.artifact_not_found, f"no artifact {name!r}", {"name": name})
    return path


@router.get(
    "/{job_id}/artifacts/{name:path}",
    summary="Download an artifact (supports HTTP Range requests)",
    response_class=Response,
    responses={
        200: {"content": {"application/octet-stream": {}}, "description": "the file"},
        206: {"content": {"application/octet-stream": {}}, "description": "the requested range"},
        **error_responses(
            ErrorCode.job_not_found,
            ErrorCode.artifact_not_found,
            ErrorCode.invalid_artifact_name,
            ErrorCode.range_not_satisfiable,
        ),
    },
)
async def download_artifact(
    name: str,
    rec: OwnedJob,
    st: State,
    range_header: Annotated[str | None, Header(alias="Range")] = None,
) -> Response:
    path = resolve_artifact(st.settings.jobs_dir, rec.id, name)
    if not await st.store.has_artifact(rec.id, name):
        raise ApiError(ErrorCode.artifact_not_found, f"no artifact {name!r}", {"name": name})
    return file_response(path, range_header)
