"""Decode the user's input into sampled RGB(A) frames: videos, GIFs, image folders, zips.

Videos go through OpenCV (``cv2.VideoCapture``) and fall back to PyAV where OpenCV cannot
open or decode them; PyAV is used first when the stream's pixel format carries alpha (e.g.
PNG or ProRes 4444 in .mov), which OpenCV drops. GIFs are read with Pillow so their
transparency survives. Folders and zips of PNG/JPG frames are sorted naturally
(``frame_2`` before ``frame_10``). Only the sampled frames are kept in memory.
"""

from __future__ import annotations

import logging
import re
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.stages.errors import (
    EmptyInput,
    TooLarge,
    TooLong,
    TooManyFrames,
    UnreadableInput,
    UnsupportedFormat,
)

log = logging.getLogger(__name__)

VIDEO_EXTS = (".mp4", ".mov", ".webm", ".avi", ".mkv", ".m4v")
GIF_EXTS = (".gif",)
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".webp", ".bmp")  # what the API accepts in archives
ALPHA_PIX_FMTS = ("rgba", "bgra", "argb", "abgr", "yuva", "gbrap", "ya8", "ya16", "pal8")


@dataclass(frozen=True)
class DecodeLimits:
    max_input_frames: int = 20_000
    max_seconds: float = 900.0
    max_side: int = 8192
    max_file_mb: float = 2048.0
    folder_fps: float = 24.0


@dataclass(frozen=True)
class DecodedFrames:
    """Sampled frames as uint8 RGB or RGBA arrays, all the same size."""

    frames: list[np.ndarray]  # each [H, W, 3|4] uint8, RGB(A)
    indices: np.ndarray  # int64 [T]: index of each kept frame in the source
    fps: float  # source frame rate
    n_source_frames: int
    has_alpha: bool
    kind: str  # "video", "gif", "folder", "zip"
    decoder: str  # "opencv", "pyav", "pillow"


def natural_key(name: str) -> list:
    """Sort key that orders embedded numbers numerically."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", name)]


def sample_indices(n_source: int, n_frames: int) -> np.ndarray:
    """``n_frames`` indices spread evenly over ``[0, n_source)``, first and last included."""
    if n_source < 1:
        raise ValueError(f"n_source must be >= 1, got {n_source}")
    if n_frames < 1:
        raise ValueError(f"n_frames must be >= 1, got {n_frames}")
    if n_frames >= n_source:
        return np.arange(n_source, dtype=np.int64)
    if n_frames == 1:
        return np.zeros(1, dtype=np.int64)
    return np.unique(np.round(np.linspace(0, n_source - 1, n_frames)).astype(np.int64))


def input_kind(path: Path) -> str:
    path = Path(path)
    if path.is_dir():
        return "folder"
    suffix = path.suffix.lower()
    if suffix in VIDEO_EXTS:
        return "video"
    if suffix in GIF_EXTS:
        return "gif"
    if suffix == ".zip":
        return "zip"
    if suffix in IMAGE_EXTS:
        return "image"
    raise UnsupportedFormat(
        f"input {path.name!r} is not a video ({', '.join(VIDEO_EXTS)}), a GIF, a zip or a "
        "folder of PNG/JPG frames"
    )


def read_frames(path: Path, n_frames: int, limits: DecodeLimits | None = None) -> DecodedFrames:
    """Decode ``path`` and keep ``n_frames`` evenly sampled frames."""
    limits = limits or DecodeLimits()
    path = Path(path)
    if not path.exists():
        raise UnreadableInput(f"input {str(path)!r} does not exist")
    kind = input_kind(path)
    if path.is_file():
        size_mb = path.stat().st_size / 2**20
        if size_mb == 0:
            raise EmptyInput(f"input {path.name!r} is an empty file")
        if size_mb > limits.max_file_mb:
            raise TooLarge(
                f"input {path.name!r} is {size_mb:.0f} MB, more than the limit of "
                f"{limits.max_file_mb:.0f} MB (preprocess.max_file_mb)"
            )
    match kind:
        case "video":
            out = _read_video(path, n_frames, limits)
        case "gif":
            out = _read_gif(path, n_frames, limits)
        case "folder":
            out = _read_folder(path, n_frames, limits)
        case "zip":
            out = _read_zip(path, n_frames, limits)
        case _:  # a single image is a one-frame sequence
            out = _read_images(
                [(path.name, path.read_bytes)], n_frames, limits, "folder", path.name
            )
    _check_frames(out.frames, path.name)
    return out


def _check_count(n: int, fps: float, name: str, limits: DecodeLimits) -> None:
    if n <= 0:
        raise EmptyInput(f"input {name!r} holds no frames")
    if n > limits.max_input_frames:
        raise TooManyFrames(
            f"input {name!r} has {n} frames, more than the limit of {limits.max_input_frames} "
            "(preprocess.max_input_frames)"
        )
    if fps > 0 and n / fps > limits.max_seconds:
        raise TooLong(
            f"input {name!r} lasts {n / fps:.1f} s, longer than the limit of "
            f"{limits.max_seconds:.0f} s (preprocess.max_seconds)"
        )


def _check_side(w: int, h: int, name: str, limits: DecodeLimits) -> None:
    if max(w, h) > limits.max_side:
        raise TooLarge(
            f"input {name!r} has {w}x{h} frames, larger than the limit of {limits.max_side} px "
            "per side (preprocess.max_side)"
        )


def _check_frames(frames: list[np.ndarray], name: str) -> None:
    if not frames:
        raise EmptyInput(f"input {name!r} holds no frames")
    shape = frames[0].shape[:2]
    for i, f in enumerate(frames):
        if f.shape[:2] != shape:
            raise UnreadableInput(
                f"frames of {name!r} differ in size: frame 0 is {shape[1]}x{shape[0]}, "
                f"frame {i} is {f.shape[1]}x{f.shape[0]}"
            )


def _to_uint8_rgba_or_rgb(img: np.ndarray, bgr: bool) -> np.ndarray:
    """OpenCV image (gray, BGR or BGRA; 8 or 16 bit) -> uint8 RGB or RGBA."""
    if img.dtype == np.uint16:
        img = (img >> 8).astype(np.uint8)
    elif img.dtype != np.uint8:
        img = np.clip(img.astype(np.float64) * (255.0 if img.max() <= 1.0 else 1.0), 0, 255)
        img = img.astype(np.uint8)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    if img.shape[2] == 1:
        img = np.repeat(img, 3, axis=2)
    if bgr:
        img = img[:, :, [2, 1, 0, 3]] if img.shape[2] == 4 else img[:, :, ::-1]
    return np.ascontiguousarray(img)


# -- videos -------------------------------------------------------------------------------
def _read_video(path: Path, n_frames: int, limits: DecodeLimits) -> DecodedFrames:
    errors: list[str] = []
    if _pyav_has_alpha(path):
        try:
            return _read_pyav(path, n_frames, limits)
        except (TooManyFrames, TooLong, TooLarge, EmptyInput):
            raise
        except Exception as exc:  # noqa: BLE001 - fall back to OpenCV, report both
            errors.append(f"pyav: {exc}")
    try:
        return _read_cv2(path, n_frames, limits)
    except (TooManyFrames, TooLong, TooLarge):
        raise
    except Exception as exc:  # noqa: BLE001 - OpenCV failed: try PyAV
        errors.append(f"opencv: {exc}")
    try:
        return _read_pyav(path, n_frames, limits)
    except (TooManyFrames, TooLong, TooLarge):
        raise
    except EmptyInput:
        raise
    except Exception as exc:  # noqa: BLE001 - both decoders failed
        errors.append(f"pyav: {exc}")
    raise UnreadableInput(f"cannot decode video {path.name!r} ({'; '.join(errors)})")


def _pyav_has_alpha(path: Path) -> bool:
    try:
        import av

        with av.open(str(path)) as container:
            if not container.streams.video:
                return False
            fmt = container.streams.video[0].codec_context.pix_fmt or ""
            return any(fmt.startswith(a) for a in ALPHA_PIX_FMTS)
    except Exception:  # noqa: BLE001 - probing is best effort
        return False


def _quiet_decoders() -> None:
    """Keep FFmpeg's own log lines (``moov atom not found``) off the terminal: a file we
    cannot read becomes one coded error (``unreadable_input``), not decoder chatter.
    OpenCV reads ``OPENCV_FFMPEG_LOGLEVEL`` when it first opens a file (PyAV logs nothing
    by default); a level the user set wins."""
    import os

    os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")


def _read_cv2(path: Path, n_frames: int, limits: DecodeLimits) -> DecodedFrames:
    import cv2

    _quiet_decoders()
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise RuntimeError("OpenCV could not open the file")
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        w = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH))
        h = int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        _check_side(w, h, path.name, limits)
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        if n <= 0 or n > limits.max_input_frames * 4:
            n = _count_cv2(cap, limits)
            cap.release()
            cap = cv2.VideoCapture(str(path))
        if n <= 0:
            raise EmptyInput(f"input {path.name!r} holds no frames")
        _check_count(n, fps if fps > 0 else 30.0, path.name, limits)
        frames, idx, n_read = _decode_selected_cv2(cap, sample_indices(n, n_frames))
        if len(idx) < min(n_frames, n):
            # The container's frame count was wrong: count exactly and decode again.
            cap.release()
            cap = cv2.VideoCapture(str(path))
            n = _count_cv2(cap, limits)
            cap.release()
            cap = cv2.VideoCapture(str(path))
            if n <= 0:
                raise EmptyInput(f"input {path.name!r} holds no decodable frames")
            frames, idx, n_read = _decode_selected_cv2(cap, sample_indices(n, n_frames))
        if not frames:
            raise RuntimeError("OpenCV decoded no frames")
        return DecodedFrames(
            frames, np.asarray(idx), fps if fps > 0 else 30.0, n, False, "video", "opencv"
        )
    finally:
        cap.release()


def _count_cv2(cap, limits: DecodeLimits) -> int:
    n = 0
    while cap.grab():
        n += 1
        if n > limits.max_input_frames:
            break
    return n


def _decode_selected_cv2(cap, want: np.ndarray) -> tuple[list[np.ndarray], list[int], int]:
    wanted = set(int(i) for i in want)
    last = int(want.max())
    frames, idx = [], []
    i = 0
    while i <= last:
        if i in wanted:
            ok, img = cap.read()
            if not ok:
                break
            frames.append(_to_uint8_rgba_or_rgb(img, bgr=True))
            idx.append(i)
        elif not cap.grab():
            break
        i += 1
    return frames, idx, i


def _read_pyav(path: Path, n_frames: int, limits: DecodeLimits) -> DecodedFrames:
    import av

    with av.open(str(path)) as container:
        if not container.streams.video:
            raise RuntimeError("no video stream")
        stream = container.streams.video[0]
        fps = float(stream.average_rate or stream.guessed_rate or 0) or 30.0
        cc = stream.codec_context
        _check_side(int(cc.width or 0), int(cc.height or 0), path.name, limits)
        alpha = any((cc.pix_fmt or "").startswith(a) for a in ALPHA_PIX_FMTS)
        n = int(stream.frames or 0)
    if n <= 0:
        with av.open(str(path)) as container:
            n = 0
            for _ in container.decode(video=0):
                n += 1
                if n > limits.max_input_frames:
                    break
    _check_count(n, fps, path.name, limits)
    want = sample_indices(n, n_frames)
    wanted = set(int(i) for i in want)
    frames, idx = [], []
    with av.open(str(path)) as container:
        for i, frame in enumerate(container.decode(video=0)):
            if i in wanted:
                arr = frame.to_ndarray(format="rgba" if alpha else "rgb24")
                frames.append(np.ascontiguousarray(arr))
                idx.append(i)
            if i >= int(want.max()):
                break
    if not frames:
        raise EmptyInput(f"input {path.name!r} holds no decodable frames")
    return DecodedFrames(frames, np.asarray(idx), fps, n, alpha, "video", "pyav")


# -- GIF ----------------------------------------------------------------------------------
def _read_gif(path: Path, n_frames: int, limits: DecodeLimits) -> DecodedFrames:
    from PIL import Image, ImageSequence, UnidentifiedImageError

    try:
        im = Image.open(path)
    except (UnidentifiedImageError, OSError) as exc:
        raise UnreadableInput(f"cannot read GIF {path.name!r}: {exc}") from exc
    with im:
        _check_side(im.width, im.height, path.name, limits)
        n = int(getattr(im, "n_frames", 1))
        durations = []
        want = None
        frames, idx = [], []
        try:
            for i, frame in enumerate(ImageSequence.Iterator(im)):
                durations.append(float(frame.info.get("duration", 0) or 0))
                if want is None:
                    fps0 = 1000.0 / durations[0] if durations[0] > 0 else 10.0
                    _check_count(n, fps0, path.name, limits)
                    want = set(int(j) for j in sample_indices(n, n_frames))
                if i in want:
                    frames.append(np.asarray(frame.convert("RGBA")).copy())
                    idx.append(i)
        except (OSError, EOFError) as exc:
            if not frames:
                raise UnreadableInput(f"cannot decode GIF {path.name!r}: {exc}") from exc
            log.warning("GIF %s ends early (%s); using %d frames", path.name, exc, len(frames))
    mean_ms = float(np.mean([d for d in durations if d > 0])) if any(durations) else 100.0
    has_alpha = any(int(f[..., 3].min()) < 255 for f in frames)
    if not has_alpha:
        frames = [f[..., :3].copy() for f in frames]
    return DecodedFrames(frames, np.asarray(idx), 1000.0 / mean_ms, n, has_alpha, "gif", "pillow")


# -- image sequences ----------------------------------------------------------------------
def _read_folder(path: Path, n_frames: int, limits: DecodeLimits) -> DecodedFrames:
    files = [
        p
        for p in path.iterdir()
        if p.is_file() and p.suffix.lower() in IMAGE_EXTS and not p.name.startswith(".")
    ]
    if not files:
        raise EmptyInput(f"folder {path.name!r} holds no PNG/JPG frames")
    files.sort(key=lambda p: natural_key(p.name))
    items = [(p.name, p.read_bytes) for p in files]
    return _read_images(items, n_frames, limits, "folder", path.name)


def _read_zip(path: Path, n_frames: int, limits: DecodeLimits) -> DecodedFrames:
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise UnreadableInput(f"cannot open zip {path.name!r}: {exc}") from exc
    with zf:
        infos = [
            i
            for i in zf.infolist()
            if not i.is_dir()
            and Path(i.filename).suffix.lower() in IMAGE_EXTS
            and not Path(i.filename).name.startswith(".")
            and "__MACOSX" not in i.filename
        ]
        if not infos:
            raise EmptyInput(f"zip {path.name!r} holds no PNG/JPG frames")
        total_mb = sum(i.file_size for i in infos) / 2**20
        if total_mb > limits.max_file_mb:
            raise TooLarge(
                f"zip {path.name!r} unpacks to {total_mb:.0f} MB, more than the limit of "
                f"{limits.max_file_mb:.0f} MB (preprocess.max_file_mb)"
            )
        infos.sort(key=lambda i: natural_key(i.filename))
        items = [(i.filename, (lambda i=i: zf.read(i))) for i in infos]
        return _read_images(items, n_frames, limits, "zip", path.name)


def _read_images(
    items, n_frames: int, limits: DecodeLimits, kind: str, source: str
) -> DecodedFrames:
    import cv2

    n = len(items)
    _check_count(n, limits.folder_fps, source, limits)
    idx = sample_indices(n, n_frames)
    frames = []
    for i in idx:
        name, read = items[int(i)]
        buf = np.frombuffer(read(), dtype=np.uint8)
        img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED) if buf.size else None
        if img is None:
            raise UnreadableInput(f"cannot decode image {name!r}")
        _check_side(img.shape[1], img.shape[0], name, limits)
        frames.append(_to_uint8_rgba_or_rgb(img, bgr=True))
    has_alpha = any(f.shape[2] == 4 and int(f[..., 3].min()) < 255 for f in frames)
    if has_alpha:
        opaque = np.full(frames[0].shape[:2], 255, np.uint8)
        frames = [f if f.shape[2] == 4 else np.dstack([f, opaque]) for f in frames]
    else:
        frames = [np.ascontiguousarray(f[..., :3]) for f in frames]
    return DecodedFrames(frames, idx, float(limits.folder_fps), n, has_alpha, kind, "opencv")
