"""``/v1/jobs/{id}/outputs/{name}``: a final result by its stable name (``usdc``,
``preview_mp4``, ...), with the API key or with a signed URL's ``?sig=`` and no header
(``service.signing``), so a browser's ``<video>``/``<model-viewer>`` or a shared link can
fetch it. Range, HEAD and ETag/If-None-Match as for artifacts."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Path, Query, Request, Response
from fastapi.security import HTTPAuthorizationCredentials

from api_schema.errors import ErrorCode
from api_schema.jobs import OUTPUT_ARTIFACTS, OUTPUT_NAME_PATTERN
from api_schema.store import JobRecord, is_job_id
from service.artifacts_api import Download, download_route, gone_or_missing
from service.auth import auth_failure, bearer_scheme
from service.errors import ApiError
from service.jobs_api import State

router = APIRouter(prefix="/v1/jobs", tags=["jobs"])


def _no_job(job_id: str) -> ApiError:
    return ApiError(ErrorCode.job_not_found, f"no job {job_id!r}", {"job_id": job_id})


async def output_job(
    request: Request,
    st: State,
    creds: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)],
    job_id: str,
    name: Annotated[str, Path(pattern=OUTPUT_NAME_PATTERN)],
    sig: Annotated[str | None, Query(max_length=200)] = None,
) -> JobRecord:
    """The job, if the signature opens this output of it or the key owns it."""
    if sig is not None:
        (await st.signer()).verify(sig, job_id, name)
        rec = await st.store.get(job_id) if is_job_id(job_id) else None
        if rec is None:
            raise _no_job(job_id)
        return rec
    owner = st.keyring.owner_of(creds.credentials if creds else None)
    if owner is None:
        raise await auth_failure(request)
    rec = await st.store.get(job_id) if is_job_id(job_id) else None
    if rec is None or rec.owner != owner:
        raise _no_job(job_id)
    return rec


@download_route(
    router,
    "/{job_id}/outputs/{name}",
    "Download a final result by name, with the key or a signed URL (?sig=)",
    ErrorCode.job_not_found,
    ErrorCode.output_not_found,
    ErrorCode.invalid_signature,
    ErrorCode.signature_expired,
    ErrorCode.range_not_satisfiable,
    ErrorCode.artifact_expired,
)
async def download_output(
    name: str, rec: Annotated[JobRecord, Depends(output_job)], st: State, dl: Download
) -> Response:
    artifact = OUTPUT_ARTIFACTS.get(name)
    if artifact is None:
        raise ApiError(
            ErrorCode.output_not_found,
            f"no output is called {name!r}",
            {"name": name, "names": sorted(OUTPUT_ARTIFACTS)},
        )
    art = await st.store.artifact(rec.id, artifact)
    if art is None:
        if rec.expired and "outputs" in rec.expired:
            raise gone_or_missing(rec, name)
        raise ApiError(
            ErrorCode.output_not_found, f"the job has no {name!r} output (yet)", {"name": name}
        )
    filename = f"dm4d-{rec.id}-{artifact.rsplit('/', 1)[-1]}"
    return await dl.serve(st, rec.id, artifact, art, filename)
