"""The API's side of the artifact store (``api_schema.blobstore``): publishing an upload,
serving a download, deleting a job's files, measuring what an owner stores.

With the local folder store (the embedded default) the job folder under
``<data_dir>/jobs`` is the store and these do what the API always did. With a remote one
the API keeps no job files: an upload is received and probed in a scratch folder, then
streamed to the store (multipart) and removed; a download streams from the store
(ranged GETs, flat memory) or, with ``DM4D_DOWNLOAD_REDIRECT``, answers 307 with a
presigned URL.
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator
from pathlib import Path

from fastapi.concurrency import run_in_threadpool
from fastapi.responses import RedirectResponse, Response

from api_schema import ArtifactPublic
from api_schema.blobstore import BlobStore
from api_schema.errors import ErrorCode
from api_schema.jobs import artifact_media_type as media_type
from api_schema.store import is_job_id
from service.disk import folders_bytes
from service.errors import ApiError
from service.ranges import conditional_headers, safe_disposition
from service.state import AppState


def store_of(st: AppState) -> BlobStore:
    return st.settings.open_store(st.settings.jobs_dir)


def publish_job_dir(blobs: BlobStore, job_dir: Path) -> None:
    """Upload every file of a new job's folder and remove the local copy (remote store)."""
    if not blobs.remote:
        return
    for path in sorted(job_dir.rglob("*")):
        rel = path.relative_to(job_dir).as_posix()
        if path.is_file() and not path.is_symlink() and not rel.startswith("."):
            blobs.put_file(f"{job_dir.name}/{rel}", path)
    shutil.rmtree(job_dir, ignore_errors=True)


def delete_job_files(st: AppState, job_id: str) -> None:
    """Every file of a job, in the store and in this process's scratch folder."""
    store_of(st).delete_prefix(f"{job_id}/")
    shutil.rmtree(st.settings.jobs_dir / job_id, ignore_errors=True)


def owner_bytes(st: AppState, job_ids: set[str]) -> int:
    """What the jobs hold: their local folders (uploads being received too) and, with a
    remote store, their objects."""
    used = folders_bytes(st.settings.jobs_dir, job_ids)
    blobs = store_of(st)
    if blobs.remote:
        used += sum(b.size for j in job_ids if is_job_id(j) for b in blobs.list_prefix(f"{j}/"))
    return used


async def send_blob(
    st: AppState,
    job_id: str,
    name: str,
    art: ArtifactPublic,
    filename: str,
    *,
    method: str,
    range_header: str | None,
    if_none_match: str | None,
    if_range: str | None,
) -> Response | None:
    """The download of artifact ``name`` from a remote store; None for the local one (the
    caller serves the file)."""
    blobs = store_of(st)
    if not blobs.remote:
        return None
    key = f"{job_id}/{name}"
    inline = art.media_type.startswith(("video/", "image/"))
    if st.settings.download_redirect and method == "GET":
        ttl = st.settings.download_url_ttl_s
        disposition = safe_disposition(filename, inline)
        url = await run_in_threadpool(blobs.presign, key, ttl, disposition)
        if url is not None:
            return RedirectResponse(url, status_code=307, headers={"Cache-Control": "no-store"})
    info = await run_in_threadpool(blobs.stat, key)
    if info is None:
        raise ApiError(ErrorCode.artifact_not_found, f"no artifact {name!r}", {"name": name})
    head = conditional_headers(
        info.size,
        f'"{art.sha256}"' if art.sha256 else (info.etag or f'"{info.size:x}"'),
        range_header,
        if_none_match=if_none_match,
        if_range=if_range,
        filename=filename,
        inline=inline,
    )

    def body() -> Iterator[bytes]:  # sync: starlette reads it in a thread
        return blobs.read(key, head.start, head.length) if head.length else iter([b""])

    return head.response(method, media_type(name), body)
