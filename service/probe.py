"""Upload probe: is this a decodable video or an archive of frames, and how long is it?

Runs before a job is accepted so a bad upload fails fast with a distinct code:
``empty_upload`` (0 bytes), ``not_a_video`` (no known container and nothing decodes),
``truncated_video`` (a known container or archive that is cut short or corrupt),
``video_too_long`` (more frames than allowed). Uses PyAV and OpenCV directly; never the
pipeline.
"""

from __future__ import annotations

import logging
import shutil
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from api_schema.errors import ErrorCode
from service.errors import ApiError

log = logging.getLogger(__name__)

IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".webp", ".bmp")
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


@dataclass(frozen=True)
class ProbeResult:
    kind: Literal["video", "frames"]
    frames: int
    width: int
    height: int
    fps: float | None
    codec: str | None


def _looks_like_video(head: bytes) -> bool:
    return any(head[off : off + len(m)] == m for off, m in _MAGIC)


def _reason(exc: BaseException, path: Path, filename: str) -> str:
    """``str(exc)`` with the upload's path on this server replaced by the client's file
    name: error bodies never show server paths."""
    text = str(exc)
    forms = {str(path), str(path.absolute()), str(path.resolve())}
    for server_path in sorted(forms, key=len, reverse=True):  # the longest form first
        text = text.replace(server_path, filename)
    return text


def probe_upload(
    path: Path, max_frames: int, max_unpacked_bytes: int, filename: str = "upload"
) -> ProbeResult:
    """Probe ``path``; raises ``ApiError`` with the documented code when it is unusable.
    ``filename`` (the client's name of the file) stands for ``path`` in error details."""
    size = path.stat().st_size
    if size == 0:
        raise ApiError(ErrorCode.empty_upload, "the uploaded file is empty")
    with path.open("rb") as fh:
        head = fh.read(16)
    if head.startswith(b"PK\x03\x04") or head.startswith(b"PK\x05\x06"):
        result = _probe_zip(path, max_unpacked_bytes, filename)
    else:
        result = _probe_video(path, _looks_like_video(head), filename)
    if result.frames > max_frames:
        raise ApiError(
            ErrorCode.video_too_long,
            f"the upload has {result.frames} frames; at most {max_frames} are accepted",
            {"frames": result.frames, "max_frames": max_frames},
        )
    return result


def _probe_video(path: Path, known_container: bool, filename: str) -> ProbeResult:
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

    try:
        container = av.open(str(path))
    except (av.FFmpegError, IndexError, ValueError, OSError) as exc:
        raise bad(f"cannot open: {_reason(exc, path, filename)}") from None
    try:
        if not container.streams.video:
            raise bad("no video stream")
        stream = container.streams.video[0]
        declared = int(stream.frames or 0)
        packets = 0
        first = None
        try:
            for packet in container.demux(stream):
                if packet.size == 0:
                    continue
                packets += 1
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
        if declared and packets < declared:
            raise bad(f"{packets} of {declared} declared frames present")
        fps = float(stream.average_rate) if stream.average_rate else None
        codec = stream.codec_context.name if stream.codec_context else None
        return ProbeResult("video", packets, int(first.width), int(first.height), fps, codec)
    finally:
        container.close()


def _frame_members(zf: zipfile.ZipFile) -> list[zipfile.ZipInfo]:
    out = []
    for info in zf.infolist():
        name = info.filename
        if info.is_dir() or name.startswith("__MACOSX/") or Path(name).name.startswith("."):
            continue
        if Path(name).suffix.lower() in IMAGE_EXTS:
            out.append(info)
    return sorted(out, key=lambda i: i.filename)


def _probe_zip(path: Path, max_unpacked_bytes: int, filename: str) -> ProbeResult:
    import cv2
    import numpy as np

    try:
        with zipfile.ZipFile(path) as zf:
            members = _frame_members(zf)
            if not members:
                raise ApiError(
                    ErrorCode.not_a_video, "the archive contains no frame images (png/jpg/webp)"
                )
            unpacked = sum(m.file_size for m in members)
            if unpacked > max_unpacked_bytes:
                raise ApiError(
                    ErrorCode.upload_too_large,
                    "the archive unpacks to more than the allowed size",
                    {"unpacked_bytes": unpacked, "max_bytes": max_unpacked_bytes},
                )
            data = zf.read(members[0])
            bad = zf.testzip()
    except (zipfile.BadZipFile, EOFError, OSError) as exc:
        raise ApiError(
            ErrorCode.truncated_video,
            "the frame archive is truncated or corrupt",
            {"reason": _reason(exc, path, filename)},
        ) from None
    if bad is not None:
        raise ApiError(ErrorCode.truncated_video, "the frame archive is corrupt", {"member": bad})
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ApiError(
            ErrorCode.truncated_video,
            "the first frame of the archive does not decode",
            {"member": members[0].filename},
        )
    return ProbeResult("frames", len(members), int(img.shape[1]), int(img.shape[0]), None, None)


def unpack_frames(archive: Path, dest: Path) -> int:
    """Extract the frame images of a probed archive to ``dest/000000.<ext>`` (sorted by
    their names in the archive). Member names are never used as paths, so nothing can be
    written outside ``dest``."""
    dest.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(archive) as zf:
        members = _frame_members(zf)
        for i, info in enumerate(members):
            ext = Path(info.filename).suffix.lower()
            with zf.open(info) as src, (dest / f"{i:06d}{ext}").open("wb") as dst:
                shutil.copyfileobj(src, dst, 1 << 20)
    return len(members)
