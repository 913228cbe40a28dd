"""Upload probe: is this a decodable video or an archive of frames, how long is it, and
how large are its frames?

Runs before a job is accepted so a bad upload fails fast with a distinct code:
``empty_upload`` (0 bytes), ``not_a_video`` (no known container and nothing decodes),
``truncated_video`` (a known container or archive that is cut short or corrupt),
``video_too_long`` (more frames or seconds than the preset allows), ``frame_too_large``
(more pixels per frame than the preset allows), ``archive_too_large`` /
``archive_too_many_members`` (a frame archive that unpacks to too much), and
``disk_quota_exceeded``.

Sizes are checked from headers before anything is decoded or extracted: the zip's end
record and central directory (counted entry by entry before ``zipfile`` reads it whole),
the image headers (Pillow parses them without decoding pixels, under an explicit
``Image.MAX_IMAGE_PIXELS``) and the container/stream metadata (PyAV). Decoding and
extraction then enforce the same limits on what really comes out, so a header that lies
gets no further. Uses PyAV and Pillow directly; never the pipeline.
"""

from __future__ import annotations

import logging
import os
import struct
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Literal

from api_schema.errors import ErrorCode
from api_schema.jobs import InputInfo
from service.disk import Quota, private_dir, private_file
from service.errors import ApiError

if TYPE_CHECKING:
    from av.container import InputContainer
    from av.video.stream import VideoStream

log = logging.getLogger(__name__)

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".webp", ".bmp")
_PIL_FORMATS = ("PNG", "JPEG", "WEBP", "BMP")  # never the plugins that run other programs
# Magic numbers of the containers we expect; a file with one of these that fails to
# decode is reported as truncated/corrupt rather than "not a video".
_MAGIC: tuple[tuple[int, bytes], ...] = (
    (4, b"ftyp"),  # mp4 / mov / m4v
    (0, b"\x1a\x45\xdf\xa3"),  # matroska / webm
    (0, b"GIF87a"),
    (0, b"GIF89a"),
    (0, b"RIFF"),  # avi
    (0, b"\x00\x00\x01\xba"),  # mpeg-ps
    (0, b"OggS"),
)
_IMAGE_MAGIC = (b"\x89PNG\r\n\x1a\n", b"\xff\xd8\xff", b"BM")  # and RIFF....WEBP

# zip records (APPNOTE 4.3): end of central directory, its zip64 locator and record, and
# the fixed part of a central directory header
_EOCD = struct.Struct("<4s4H2LH")
_EOCD64_LOCATOR = struct.Struct("<4sLQL")
_EOCD64 = struct.Struct("<4sQ2H2L4Q")
_CD_HEADER_SIZE = 46
_CHUNK = 1 << 20


@dataclass(frozen=True)
class ProbeLimits:
    """What one upload may hold (``service.jobs_api`` fills it from the settings and the
    job's preset; the defaults are those of the paper preset)."""

    preset: str = "paper"
    max_frames: int = 7200
    max_seconds: float = 600.0
    max_pixels: int = 4096 * 2160  # width x height of one frame
    max_unpacked_bytes: int = 2 * 2**30  # frames of an archive, all together
    max_members: int = 20_000  # entries of an archive, frames or not
    pil_max_pixels: int = 4096 * 2160  # Image.MAX_IMAGE_PIXELS: the largest of all presets


@dataclass(frozen=True)
class ProbeResult:
    kind: Literal["video", "frames"]
    frames: int
    width: int
    height: int
    fps: float | None
    codec: str | None

    def input_info(self, filename: str, size_bytes: int) -> InputInfo:
        """The job record's ``input`` for this probed upload."""
        return InputInfo(
            filename=filename,
            size_bytes=size_bytes,
            kind=self.kind,
            frames=self.frames,
            width=self.width,
            height=self.height,
            fps=self.fps,
            codec=self.codec,
        )


def _looks_like_video(head: bytes) -> bool:
    return any(head[off : off + len(m)] == m for off, m in _MAGIC)


def _looks_like_image(head: bytes) -> bool:
    return head.startswith(_IMAGE_MAGIC) or (head[:4] == b"RIFF" and head[8:12] == b"WEBP")


def _reason(exc: BaseException, path: Path, filename: str) -> str:
    """``str(exc)`` with the upload's path on this server replaced by the client's file
    name: error bodies never show server paths."""
    text = str(exc)
    forms = {str(path), str(path.absolute()), str(path.resolve())}
    for server_path in sorted(forms, key=len, reverse=True):  # the longest form first
        text = text.replace(server_path, filename)
    return text


def probe_upload(
    path: Path, limits: ProbeLimits, filename: str = "upload", quota: Quota | None = None
) -> ProbeResult:
    """Probe ``path``; raises ``ApiError`` with the documented code when it is unusable.
    ``filename`` (the client's name of the file) stands for ``path`` in error details;
    ``quota`` is the key's quota with the upload itself already counted."""
    size = path.stat().st_size
    if size == 0:
        raise ApiError(ErrorCode.empty_upload, "the uploaded file is empty")
    with path.open("rb") as fh:
        head = fh.read(16)
    if head.startswith(b"PK\x03\x04") or head.startswith(b"PK\x05\x06"):
        result = _probe_zip(path, limits, filename, quota)
    else:
        if _looks_like_image(head):
            _check_image_file(path, limits, filename)
        result = _probe_video(path, _looks_like_video(head), filename, limits)
    _check_frames(result.frames, limits)
    return result


def _too_long(frames: int, limits: ProbeLimits) -> ApiError:
    return ApiError(
        ErrorCode.video_too_long,
        f"the upload has {frames} frames; the {limits.preset} preset accepts at most "
        f"{limits.max_frames}",
        {"frames": frames, "max_frames": limits.max_frames, "preset": limits.preset},
    )


def _check_frames(frames: int, limits: ProbeLimits) -> None:
    if frames > limits.max_frames:
        raise _too_long(frames, limits)


def _check_pixels(width: int, height: int, limits: ProbeLimits, what: str) -> None:
    if width * height > limits.max_pixels:
        raise ApiError(
            ErrorCode.frame_too_large,
            f"{what} is {width}x{height} pixels; the {limits.preset} preset accepts at most "
            f"{limits.max_pixels} pixels per frame",
            {
                "width": width,
                "height": height,
                "pixels": width * height,
                "max_pixels": limits.max_pixels,
                "preset": limits.preset,
            },
        )


def _frame_size(fp: IO[bytes], limits: ProbeLimits, name: str, decode: bool) -> tuple[int, int]:
    """Width and height of the image in ``fp`` from its header, checked against the pixel
    limit before any pixel is decoded; ``decode`` then decodes it (bounded by the limit)."""
    from PIL import Image, UnidentifiedImageError

    Image.MAX_IMAGE_PIXELS = limits.pil_max_pixels
    try:
        with Image.open(fp, formats=_PIL_FORMATS) as im:  # parses the header only
            width, height = im.size
            _check_pixels(width, height, limits, f"frame {name!r}")
            if decode:
                im.load()
    except Image.DecompressionBombError as exc:  # over twice MAX_IMAGE_PIXELS
        raise ApiError(
            ErrorCode.frame_too_large,
            f"frame {name!r} has more pixels than the {limits.preset} preset accepts",
            {"max_pixels": limits.max_pixels, "preset": limits.preset, "reason": str(exc)},
        ) from None
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, EOFError, zlib.error):
        raise ApiError(
            ErrorCode.truncated_video,
            f"the frame {name!r} does not decode",
            {"member": name},
        ) from None
    return width, height


def _check_image_file(path: Path, limits: ProbeLimits, filename: str) -> None:
    """A single image (PyAV reads it as a one-frame video): its size from its header
    before PyAV decodes it. Anything else wrong with it is left for PyAV to report."""
    try:
        with path.open("rb") as fh:
            _frame_size(fh, limits, filename, decode=False)
    except ApiError as exc:
        if exc.code == ErrorCode.frame_too_large:
            raise


def _probe_video(
    path: Path, known_container: bool, filename: str, limits: ProbeLimits
) -> ProbeResult:
    import av

    def bad(reason: str) -> ApiError:
        if known_container:
            return ApiError(
                ErrorCode.truncated_video,
                "the video is truncated or corrupt and cannot be decoded",
                {"reason": reason},
            )
        return ApiError(
            ErrorCode.not_a_video, "the upload is not a video or frame archive", {"reason": reason}
        )

    # max_pixels: the decoders that avformat_find_stream_info opens refuse larger frames
    pixel_cap = {"max_pixels": str(limits.max_pixels)}
    try:
        container = av.open(str(path), options=pixel_cap)
    except (av.FFmpegError, IndexError, ValueError, OSError) as exc:
        raise bad(f"cannot open: {_reason(exc, path, filename)}") from None
    try:
        if not container.streams.video:
            raise bad("no video stream")
        stream = container.streams.video[0]
        # from the container and stream headers, before anything is decoded
        ctx = stream.codec_context
        if ctx is not None and ctx.width and ctx.height:
            _check_pixels(int(ctx.width), int(ctx.height), limits, "the video")
        declared = int(stream.frames or 0)
        fps = float(stream.average_rate) if stream.average_rate else None
        seconds = _seconds(container, stream)
        estimate = declared or (round(seconds * fps) if seconds and fps else 0)
        _check_frames(estimate, limits)
        if seconds is not None and seconds > limits.max_seconds:
            raise ApiError(
                ErrorCode.video_too_long,
                f"the video lasts {seconds:.1f} s; the {limits.preset} preset accepts at most "
                f"{limits.max_seconds:g} s",
                {
                    "seconds": round(seconds, 3),
                    "max_seconds": limits.max_seconds,
                    "preset": limits.preset,
                },
            )
        if ctx is not None:  # a frame larger than the header said does not decode either
            ctx.options = {**ctx.options, **pixel_cap}
        packets = 0
        first = None
        try:
            for packet in container.demux(stream):
                if packet.size == 0:
                    continue
                packets += 1
                _check_frames(packets, limits)  # the declared count may lie
                if first is None:
                    for frame in packet.decode():
                        first = frame
                        break
        except (av.FFmpegError, ValueError) as exc:
            raise bad(
                f"demux failed after {packets} packets: {_reason(exc, path, filename)}"
            ) from None
        if first is None:
            # an intra-coded stream may need more than one packet; flush the decoder
            try:
                for frame in stream.codec_context.decode(None):
                    first = frame
                    break
            except (av.FFmpegError, ValueError):
                pass
        if first is None or packets == 0:
            raise bad("no frame decodes")
        _check_pixels(int(first.width), int(first.height), limits, "the video")
        if declared and packets < declared:
            raise bad(f"{packets} of {declared} declared frames present")
        codec = stream.codec_context.name if stream.codec_context else None
        return ProbeResult("video", packets, int(first.width), int(first.height), fps, codec)
    finally:
        container.close()


def _seconds(container: InputContainer, stream: VideoStream) -> float | None:
    """The stream's duration from the headers (the container's when the stream has none)."""
    if stream.duration and stream.time_base:
        return float(stream.duration * stream.time_base)
    total = container.duration  # in AV_TIME_BASE units (microseconds)
    return total / 1_000_000 if total else None


def _frame_members(zf: zipfile.ZipFile) -> list[zipfile.ZipInfo]:
    out = []
    for info in zf.infolist():
        name = info.filename
        if info.is_dir() or name.startswith("__MACOSX/") or Path(name).name.startswith("."):
            continue
        if Path(name).suffix.lower() in IMAGE_EXTS:
            out.append(info)
    return sorted(out, key=lambda i: i.filename)


def _count_members(path: Path, limit: int) -> int:
    """The number of entries in the zip's central directory, found and walked as
    ``zipfile`` does but one entry at a time, stopping past ``limit``: a huge directory is
    refused before ``zipfile`` parses it whole into memory."""
    size = path.stat().st_size
    with path.open("rb") as fh:
        tail_len = min(size, _EOCD.size + 0xFFFF)  # the record and the longest comment
        fh.seek(size - tail_len)
        tail = fh.read(tail_len)
        pos = tail.rfind(b"PK\x05\x06")
        if pos < 0 or tail_len - pos < _EOCD.size:
            raise zipfile.BadZipFile("no end of central directory record")
        end = size - tail_len + pos
        _, _, _, _, entries, cd_size, _, _ = _EOCD.unpack_from(tail, pos)
        if end >= _EOCD64_LOCATOR.size + _EOCD64.size:  # zip64, if its records are there
            fh.seek(end - _EOCD64_LOCATOR.size)
            if fh.read(4) == b"PK\x06\x07":
                fh.seek(end - _EOCD64_LOCATOR.size - _EOCD64.size)
                rec = fh.read(_EOCD64.size)
                if rec[:4] == b"PK\x06\x06":
                    fields = _EOCD64.unpack(rec)
                    entries, cd_size = fields[7], fields[8]
                    end -= _EOCD64_LOCATOR.size + _EOCD64.size
        if entries > limit:
            return entries
        start = end - cd_size
        if start < 0:
            raise zipfile.BadZipFile("bad offset for central directory")
        fh.seek(start)
        count = seen = 0
        while seen < cd_size:
            header = fh.read(_CD_HEADER_SIZE)
            if len(header) != _CD_HEADER_SIZE or header[:4] != b"PK\x01\x02":
                raise zipfile.BadZipFile("bad central directory")
            name_len, extra_len, comment_len = struct.unpack_from("<3H", header, 28)
            seen += _CD_HEADER_SIZE + name_len + extra_len + comment_len
            count += 1
            if count > limit:
                break
            fh.seek(name_len + extra_len + comment_len, os.SEEK_CUR)
    return count


def _too_many_members(count: int, limits: ProbeLimits) -> ApiError:
    return ApiError(
        ErrorCode.archive_too_many_members,
        f"the archive has more than {limits.max_members} entries",
        {"members": count, "max_members": limits.max_members},
    )


def _archive_too_large(unpacked: int, limits: ProbeLimits) -> ApiError:
    return ApiError(
        ErrorCode.archive_too_large,
        f"the archive's frames unpack to more than {limits.max_unpacked_bytes} bytes",
        {"unpacked_bytes": unpacked, "max_bytes": limits.max_unpacked_bytes},
    )


def _probe_zip(path: Path, limits: ProbeLimits, filename: str, quota: Quota | None) -> ProbeResult:
    try:
        count = _count_members(path, limits.max_members)
        if count > limits.max_members:
            raise _too_many_members(count, limits)
        with zipfile.ZipFile(path) as zf:
            if len(zf.infolist()) > limits.max_members:  # cannot happen after the count
                raise _too_many_members(len(zf.infolist()), limits)
            members = _frame_members(zf)
            if not members:
                raise ApiError(
                    ErrorCode.not_a_video, "the archive contains no frame images (png/jpg/webp/bmp)"
                )
            _check_frames(len(members), limits)
            unpacked = sum(m.file_size for m in members)
            if unpacked > limits.max_unpacked_bytes:
                raise _archive_too_large(unpacked, limits)
            if quota is not None and unpacked > quota.left:
                raise quota.error()
            with zf.open(members[0]) as first:
                width, height = _frame_size(first, limits, members[0].filename, decode=True)
    except (zipfile.BadZipFile, EOFError, OSError, zlib.error, NotImplementedError) as exc:
        raise ApiError(
            ErrorCode.truncated_video,
            "the frame archive is truncated or corrupt",
            {"reason": _reason(exc, path, filename)},
        ) from None
    return ProbeResult("frames", len(members), width, height, None, None)


def unpack_frames(
    archive: Path, dest: Path, limits: ProbeLimits, quota: Quota | None = None
) -> int:
    """Extract the frame images of a probed archive to ``dest/000000.<ext>`` (sorted by
    their names in the archive). Member names are never used as paths, so nothing can be
    written outside ``dest``. Every byte written counts against ``limits.max_unpacked_bytes``
    and the ``quota`` whatever the headers said, and every frame's header is checked for
    its pixel count as it lands; on an error the caller removes ``dest``."""
    private_dir(dest)
    written = 0
    try:
        with zipfile.ZipFile(archive) as zf:
            members = _frame_members(zf)
            for i, info in enumerate(members):
                target = dest / f"{i:06d}{Path(info.filename).suffix.lower()}"
                with zf.open(info) as src, private_file(target) as dst:
                    while chunk := src.read(_CHUNK):
                        written += len(chunk)
                        if written > limits.max_unpacked_bytes:
                            raise _archive_too_large(written, limits)
                        if quota is not None and written > quota.left:
                            raise quota.error()
                        dst.write(chunk)
                with target.open("rb") as fh:
                    _frame_size(fh, limits, info.filename, decode=False)
    except (zipfile.BadZipFile, EOFError, zlib.error, NotImplementedError) as exc:
        raise ApiError(
            ErrorCode.truncated_video,
            "the frame archive is truncated or corrupt",
            {"reason": str(exc)},
        ) from None
    return len(members)
