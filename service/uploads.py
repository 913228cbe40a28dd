"""Streaming multipart upload straight to disk, with a size limit and the key's quota.

The request body is fed chunk by chunk to python-multipart's streaming parser; the file
part goes to ``dest`` (a new file, mode 600, in folders made 700) as it arrives (hashing
it on the way), small form fields are kept in memory up to a cap. Going over
``max_bytes`` (``upload_too_large``) or over what the key's disk quota leaves
(``disk_quota_exceeded``) stops reading and answers 413, so an oversized upload never
fills the disk or memory.
"""

from __future__ import annotations

import hashlib
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO

from fastapi import Request
from python_multipart.exceptions import FormParserError
from python_multipart.multipart import MultipartParser, MultipartState, parse_options_header

from api_schema.errors import ErrorCode
from service.disk import Quota, private_dir, private_file
from service.errors import ApiError

FILE_FIELDS = ("video", "file")
MAX_FIELD_BYTES = 64 * 1024
_SAFE_NAME = re.compile(r"[^A-Za-z0-9._-]+")


@dataclass
class Upload:
    path: Path | None = None
    filename: str = "input"
    size: int = 0
    sha256: str = ""
    fields: dict[str, str] = field(default_factory=dict)


def safe_filename(raw: str | None) -> str:
    """Basename with only ``[A-Za-z0-9._-]``, no leading dots, at most 100 characters."""
    name = (raw or "").replace("\\", "/").rsplit("/", 1)[-1]
    name = _SAFE_NAME.sub("_", name).lstrip(".")[:100]
    return name or "input"


class _Collector:
    def __init__(
        self, dest: Path, max_bytes: int, quota: Quota | None, file_fields: tuple[str, ...]
    ) -> None:
        self.file_fields = file_fields
        self.dest = dest
        self.max_bytes = max_bytes
        self.quota = quota
        self.upload = Upload()
        self._hash = hashlib.sha256()
        self._header_field = b""
        self._header_value = b""
        self._headers: dict[bytes, bytes] = {}
        self._part_name: str | None = None
        self._part_is_file = False
        self._fh: IO[bytes] | None = None
        self._field_buf = bytearray()
        self.error: ApiError | None = None

    # python-multipart callbacks --------------------------------------------------------
    def on_part_begin(self) -> None:
        self._headers = {}
        self._part_name = None
        self._part_is_file = False
        self._field_buf = bytearray()

    def on_header_field(self, data: bytes, start: int, end: int) -> None:
        self._header_field += data[start:end]

    def on_header_value(self, data: bytes, start: int, end: int) -> None:
        self._header_value += data[start:end]

    def on_header_end(self) -> None:
        self._headers[self._header_field.lower()] = self._header_value
        self._header_field = b""
        self._header_value = b""

    def on_headers_finished(self) -> None:
        _, params = parse_options_header(self._headers.get(b"content-disposition", b""))
        name = params.get(b"name", b"").decode("utf-8", "replace")
        self._part_name = name
        if name in self.file_fields:
            if self.upload.path is not None:
                self.error = ApiError(
                    ErrorCode.invalid_request, f"send exactly one {self.file_fields[0]} file"
                )
                return
            self._part_is_file = True
            self.upload.filename = safe_filename(
                params.get(b"filename", b"").decode("utf-8", "replace")
            )
            private_dir(self.dest.parent)
            self.upload.path = self.dest
            self._fh = private_file(self.dest)

    def on_part_data(self, data: bytes, start: int, end: int) -> None:
        if self.error is not None:
            return
        chunk = data[start:end]
        if self._part_is_file:
            if self._fh is None:  # cannot happen: on_headers_finished opened it
                raise RuntimeError("upload part data before its headers")
            self.upload.size += len(chunk)
            if self.upload.size > self.max_bytes:
                self.error = _too_large(self.max_bytes)
                return
            if self.quota is not None and self.upload.size > self.quota.left:
                self.error = self.quota.error()
                return
            self._hash.update(chunk)
            self._fh.write(chunk)
        else:
            self._field_buf += chunk
            if len(self._field_buf) > MAX_FIELD_BYTES:
                self.error = ApiError(
                    ErrorCode.invalid_request,
                    f"form field {self._part_name!r} is larger than {MAX_FIELD_BYTES} bytes",
                )

    def on_part_end(self) -> None:
        if self._part_is_file and self._fh is not None:
            self._fh.close()
            self._fh = None
        elif self._part_name:
            self.upload.fields[self._part_name] = self._field_buf.decode("utf-8", "replace")

    def close(self) -> None:
        if self._fh is not None:
            self._fh.close()
            self._fh = None
        self.upload.sha256 = self._hash.hexdigest()


def _too_large(limit: int) -> ApiError:
    return ApiError(
        ErrorCode.upload_too_large,
        f"the upload is larger than the limit of {limit} bytes",
        {"max_bytes": limit},
    )


async def receive_upload(
    request: Request,
    dest: Path,
    max_bytes: int,
    quota: Quota | None = None,
    *,
    file_fields: tuple[str, ...] = FILE_FIELDS,
    form: str = "a 'video' file part and an 'options' JSON field",
    missing: ApiError | None = None,
) -> Upload:
    """Parse a multipart/form-data body; the file part (one of ``file_fields``: ``video``
    or ``file`` for a job) goes to ``dest``. Raises ApiError (415/413/400/422) without
    reading further on a violation (``missing``: the error for a body without the file);
    the caller removes what was written."""
    ctype, params = parse_options_header(request.headers.get("content-type", ""))
    if ctype != b"multipart/form-data" or b"boundary" not in params:
        raise ApiError(ErrorCode.unsupported_media_type, f"send multipart/form-data with {form}")
    length = request.headers.get("content-length")
    if length and length.isdigit():
        if int(length) > max_bytes + 2 * MAX_FIELD_BYTES:
            raise _too_large(max_bytes)
        if quota is not None and int(length) > quota.left + 2 * MAX_FIELD_BYTES:
            raise quota.error()
    collector = _Collector(dest, max_bytes, quota, file_fields)
    callbacks = {
        "on_part_begin": collector.on_part_begin,
        "on_part_data": collector.on_part_data,
        "on_part_end": collector.on_part_end,
        "on_header_field": collector.on_header_field,
        "on_header_value": collector.on_header_value,
        "on_header_end": collector.on_header_end,
        "on_headers_finished": collector.on_headers_finished,
    }
    parser = MultipartParser(params[b"boundary"], callbacks)  # type: ignore[arg-type]
    try:
        async for chunk in request.stream():
            parser.write(chunk)
            if collector.error is not None:
                raise collector.error
        parser.finalize()
        # python-multipart's finalize() does not check that the body ended (its TODO): a
        # body cut off before the closing boundary would pass as a complete upload.
        if parser.state != MultipartState.END:
            raise ApiError(
                ErrorCode.invalid_request,
                "malformed multipart body: it ends before the closing boundary",
            )
    except FormParserError as exc:
        raise ApiError(ErrorCode.invalid_request, f"malformed multipart body: {exc}") from None
    finally:
        collector.close()
    if collector.error is not None:
        raise collector.error
    if collector.upload.path is None:
        raise missing or ApiError(ErrorCode.missing_video, "the request has no 'video' file part")
    return collector.upload
