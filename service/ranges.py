"""File downloads (RFC 9110): single-range Range support, HEAD, strong ETags.

``bytes=a-b``, ``bytes=a-`` and ``bytes=-n`` give 206 with ``Content-Range``; a range
that starts past the end gives 416 (with ``Content-Range: bytes */size`` and our error
body); a malformed or multi-range header is ignored (200, the whole file), as the RFC
allows. The ETag is the file's sha256 (strong: artifacts are written once, atomically)
or, where no checksum is recorded, its size and modification time; ``If-None-Match``
with it answers 304, and ``If-Range`` with another one sends the whole file. HEAD
answers the same headers without a body. ``Content-Disposition`` carries a filename of
``[A-Za-z0-9._-]`` only.
"""

from __future__ import annotations

import re
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import anyio
from fastapi.responses import Response, StreamingResponse

from api_schema.errors import ErrorCode
from api_schema.jobs import artifact_media_type as media_type
from service.errors import ApiError

CHUNK = 256 * 1024


def parse_range(header: str | None, size: int) -> tuple[int, int] | None:
    """Inclusive (start, end) of a single satisfiable range, None for "send everything".
    Raises ApiError(range_not_satisfiable) for a well-formed but unsatisfiable range."""
    if not header or not header.startswith("bytes=") or "," in header:
        return None
    spec = header[6:].strip()
    first, sep, last = spec.partition("-")
    if not sep:
        return None
    try:
        if first == "":
            if not last.isdigit():
                return None
            n = int(last)
            if n == 0:
                raise _unsatisfiable(size)
            return max(size - n, 0), size - 1
        if not first.isdigit() or (last and not last.isdigit()):
            return None
        start = int(first)
        end = int(last) if last else size - 1
    except ValueError:
        return None
    if start >= size:
        raise _unsatisfiable(size)
    if end < start:
        return None
    return start, min(end, size - 1)


def _unsatisfiable(size: int) -> ApiError:
    return ApiError(
        ErrorCode.range_not_satisfiable,
        f"the range is outside the file of {size} bytes",
        {"size": size},
        headers={"Content-Range": f"bytes */{size}"},
    )


async def _read(path: Path, start: int, length: int) -> AsyncIterator[bytes]:
    async with await anyio.open_file(path, "rb") as fh:
        await fh.seek(start)
        left = length
        while left > 0:
            chunk = await fh.read(min(CHUNK, left))
            if not chunk:
                break
            left -= len(chunk)
            yield chunk


_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


def safe_disposition(filename: str, inline: bool = False) -> str:
    name = _UNSAFE.sub("_", filename).lstrip(".")[:120] or "download"
    return f'{"inline" if inline else "attachment"}; filename="{name}"'


def etag_of(path: Path, sha256: str | None) -> str:
    if sha256:
        return f'"{sha256}"'
    st = path.stat()
    return f'"{st.st_size:x}-{st.st_mtime_ns:x}"'


def _matches(header: str | None, etag: str) -> bool:
    """``If-None-Match`` (weak comparison, RFC 9110 §13.1.2): ``*`` or a listed tag."""
    if not header:
        return False
    tags = [t.strip().removeprefix("W/") for t in header.split(",")]
    return "*" in tags or etag in tags


@dataclass(frozen=True)
class Answer:
    """What a download answers, before the body: status, headers, the byte span."""

    status: int
    headers: dict[str, str]
    start: int
    length: int

    def response(self, method: str, media: str, body: Callable[[], Any]) -> Response:
        """A 304, the headers of a HEAD, or ``body()`` (an iterator of the span) streamed."""
        if self.status == 304:
            return Response(status_code=304, headers=self.headers)
        if method == "HEAD":
            return Response(status_code=self.status, headers=self.headers, media_type=media)
        return StreamingResponse(
            body(), status_code=self.status, media_type=media, headers=self.headers
        )


def conditional_headers(
    size: int,
    etag: str,
    range_header: str | None,
    *,
    if_none_match: str | None = None,
    if_range: str | None = None,
    filename: str | None = None,
    inline: bool = False,
) -> Answer:
    """The status and headers of a download of ``size`` bytes whose strong ETag (quoted)
    is ``etag``."""
    headers = {"Accept-Ranges": "bytes", "ETag": etag, "Cache-Control": "private, no-cache"}
    if filename:
        headers["Content-Disposition"] = safe_disposition(filename, inline)
    if _matches(if_none_match, etag):
        return Answer(304, headers, 0, 0)
    if if_range is not None and if_range.strip() != etag:
        range_header = None  # the client's copy is another version: send it all
    rng = parse_range(range_header, size)
    start, end = rng if rng is not None else (0, size - 1)
    length = end - start + 1 if size else 0
    headers["Content-Length"] = str(length)
    status = 200
    if rng is not None:
        status = 206
        headers["Content-Range"] = f"bytes {start}-{end}/{size}"
    return Answer(status, headers, start, length)


def file_response(
    path: Path,
    range_header: str | None,
    *,
    method: str = "GET",
    sha256: str | None = None,
    if_none_match: str | None = None,
    if_range: str | None = None,
    filename: str | None = None,
    inline: bool = False,
) -> Response:
    a = conditional_headers(
        path.stat().st_size,
        etag_of(path, sha256),
        range_header,
        if_none_match=if_none_match,
        if_range=if_range,
        filename=filename,
        inline=inline,
    )
    return a.response(method, media_type(path), lambda: _read(path, a.start, a.length))
