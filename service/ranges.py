"""File downloads with single-range HTTP Range support (RFC 9110 §14).

``bytes=a-b``, ``bytes=a-`` and ``bytes=-n`` give 206 with ``Content-Range``; a range
that starts past the end gives 416 (with ``Content-Range: bytes */size`` and our error
body); a malformed or multi-range header is ignored (200, the whole file), as the RFC
allows.
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path

import anyio
from fastapi.responses import StreamingResponse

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


def file_response(path: Path, range_header: str | None) -> StreamingResponse:
    size = path.stat().st_size
    rng = parse_range(range_header, size)
    headers = {"Accept-Ranges": "bytes"}
    if rng is None:
        headers["Content-Length"] = str(size)
        return StreamingResponse(_read(path, 0, size), media_type=media_type(path), headers=headers)
    start, end = rng
    length = end - start + 1
    headers["Content-Length"] = str(length)
    headers["Content-Range"] = f"bytes {start}-{end}/{size}"
    return StreamingResponse(
        _read(path, start, length), status_code=206, media_type=media_type(path), headers=headers
    )
