"""Previews: H.264 mp4 (browser-playable), side-by-side strips, PNG posters, turntables.

The mp4 is H.264 (libx264), yuv420p, even width and height (odd sizes are padded by
repeating the last row/column), with ``+faststart`` so the index sits at the front and a
browser can start playing before the download ends. Colours are converted with the BT.709
matrix to limited ("MPEG", 16-235) range and the stream is tagged so (matrix, primaries
and transfer BT.709, range limited), which is what browsers assume for untagged HD video;
sRGB and BT.709 share their primaries, so the pixels are not otherwise changed. Images in
are uint8 [.., H, W, 3] or float in [0, 1] (docs/conventions.md).
"""

from __future__ import annotations

import io
import logging
from collections.abc import Callable, Iterable, Iterator
from fractions import Fraction
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import fileio
from pipeline.conventions.cameras import DEFAULT_DISTANCE, DEFAULT_FOV_Y_DEG, OrbitCamera
from pipeline.export.binding import frame_gaussians
from pipeline.export.errors import ExportError
from pipeline.export.result import AnimatedResult, FrameStream

log = logging.getLogger(__name__)


def to_uint8(image: Any, name: str = "image", channels: tuple[int, ...] = (3,)) -> np.ndarray:
    """float [0, 1] or uint8 [..., C] -> uint8 (floats are clipped and rounded); C must be
    one of ``channels``."""
    a = image.detach().cpu().numpy() if hasattr(image, "detach") else np.asarray(image)
    if a.ndim < 3 or a.shape[-1] not in channels:
        want = " or ".join(map(str, channels))
        raise ExportError(f"{name} must have shape (..., H, W, {want}), got {a.shape}")
    if a.dtype == np.uint8:
        return a
    if not np.issubdtype(a.dtype, np.floating):
        raise ExportError(f"{name} must be uint8 or float in [0, 1], got dtype {a.dtype}")
    if not np.isfinite(a).all():
        raise ExportError(f"{name} has NaN or infinite values")
    return np.round(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8)


def _even(frame: np.ndarray) -> np.ndarray:
    h, w = frame.shape[:2]
    if h % 2 or w % 2:
        frame = np.pad(frame, ((0, h % 2), (0, w % 2), (0, 0)), mode="edge")
    return frame


def write_mp4(
    frames: np.ndarray | Iterable[np.ndarray],
    path: str | Path,
    fps: float,
    *,
    crf: int = 18,
) -> Path:
    """Encode frames [T, H, W, 3] (or an iterable of [H, W, 3]) as H.264 mp4.

    Written to ``<stem>.partial.mp4`` and renamed when complete. Returns the path.
    """
    import av

    path = Path(path)
    if path.suffix != ".mp4":
        raise ExportError(f"path must end in .mp4, got {path}")
    if not (isinstance(fps, int | float) and np.isfinite(fps) and fps > 0):
        raise ExportError(f"fps must be a positive number, got {fps!r}")
    if not (isinstance(crf, int) and 0 <= crf <= 51):
        raise ExportError(f"crf must be an int in [0, 51], got {crf!r}")
    if isinstance(frames, np.ndarray) and frames.ndim != 4:
        raise ExportError(f"frames must have shape (T, H, W, 3), got {frames.shape}")
    rate = Fraction(fps).limit_denominator(1001)
    path.parent.mkdir(parents=True, exist_ok=True)
    with fileio.atomic_path(path) as partial:
        n = 0
        size: tuple[int, int] | None = None
        with av.open(str(partial), "w", format="mp4", options={"movflags": "+faststart"}) as box:
            stream = None
            for k, img in enumerate(frames):
                f = _even(to_uint8(img, f"frames[{k}]"))
                if f.ndim != 3:
                    raise ExportError(f"frames[{k}] must have shape (H, W, 3), got {f.shape}")
                if stream is None:
                    stream = box.add_stream("libx264", rate=rate)
                    stream.height, stream.width = f.shape[:2]
                    stream.pix_fmt = "yuv420p"
                    stream.options = {"crf": str(crf), "preset": "medium"}
                    _tag_bt709(stream.codec_context)
                    size = f.shape[:2]
                elif f.shape[:2] != size:
                    raise ExportError(f"frames[{k}] is {f.shape[:2]}, earlier frames are {size}")
                vf = _to_bt709_yuv(av.VideoFrame.from_ndarray(np.ascontiguousarray(f), "rgb24"))
                for packet in stream.encode(vf):
                    box.mux(packet)
                n += 1
            if stream is None:
                raise ExportError("frames must hold at least one image")
            for packet in stream.encode():
                box.mux(packet)
    log.info("wrote %s: %d frames at %s fps", path, n, fps)
    return path


def _tag_bt709(ctx: Any) -> None:
    from av.video.reformatter import ColorPrimaries, ColorRange, Colorspace, ColorTrc

    ctx.colorspace = Colorspace.ITU709
    ctx.color_range = ColorRange.MPEG
    ctx.color_primaries = ColorPrimaries.BT709
    ctx.color_trc = ColorTrc.BT709


def _to_bt709_yuv(frame: Any) -> Any:
    """RGB -> limited-range BT.709 yuv420p (swscale's default matrix is BT.601)."""
    from av.video.reformatter import ColorPrimaries, ColorRange, Colorspace, ColorTrc

    out = frame.reformat(
        format="yuv420p",
        src_colorspace=Colorspace.ITU709,  # irrelevant for RGB input; explicit anyway
        dst_colorspace=Colorspace.ITU709,
        dst_color_range=ColorRange.MPEG,
        dst_color_trc=ColorTrc.BT709,
        dst_color_primaries=ColorPrimaries.BT709,
    )
    _tag_bt709(out)
    return out


def read_mp4(path: str | Path) -> tuple[np.ndarray, str, float]:
    """Decode an mp4: ``(frames uint8 [T, H, W, 3], codec name, fps)``. For tests/tools."""
    import av

    with av.open(str(path)) as box:
        stream = box.streams.video[0]
        codec = stream.codec_context.name
        fps = float(stream.average_rate) if stream.average_rate else 0.0
        frames = [f.to_ndarray(format="rgb24") for f in box.decode(stream)]
    return np.stack(frames), codec, fps


def side_by_side(a: np.ndarray, b: np.ndarray, gap: int = 0) -> np.ndarray:
    """Place ``a`` left of ``b`` ([T, H, W, 3] or [H, W, 3], uint8 or float). ``b`` is
    resized to ``a``'s height when they differ; a ``gap`` of white pixels separates them."""
    import cv2

    ua, ub = to_uint8(a, "a"), to_uint8(b, "b")
    if ua.ndim != ub.ndim or ua.ndim not in (3, 4):
        raise ExportError(
            f"a and b must both be [H, W, 3] or [T, H, W, 3], got {ua.shape}, {ub.shape}"
        )
    single = ua.ndim == 3
    if single:
        ua, ub = ua[None], ub[None]
    if len(ua) != len(ub):
        raise ExportError(f"a and b must have the same number of frames, got {len(ua)}, {len(ub)}")
    H = ua.shape[1]
    if ub.shape[1] != H:
        w = max(1, round(ub.shape[2] * H / ub.shape[1]))
        ub = np.stack([cv2.resize(f, (w, H), interpolation=cv2.INTER_AREA) for f in ub])
    parts = [ua]
    if gap:
        parts.append(np.full((len(ua), H, gap, 3), 255, np.uint8))
    parts.append(ub)
    out = np.concatenate(parts, axis=2)
    return out[0] if single else out


def png_bytes(image: np.ndarray) -> bytes:
    """An [H, W, 3] RGB or [H, W, 4] RGBA (straight alpha) image (uint8 or float [0, 1])
    as PNG bytes."""
    from PIL import Image

    img = to_uint8(image, channels=(3, 4))
    if img.ndim != 3:
        raise ExportError(f"image must have shape (H, W, 3) or (H, W, 4), got {img.shape}")
    buf = io.BytesIO()
    Image.fromarray(img, "RGBA" if img.shape[-1] == 4 else "RGB").save(buf, format="PNG")
    return buf.getvalue()


def write_png(image: np.ndarray, path: str | Path) -> Path:
    """Write a poster / frame PNG atomically."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise ExportError(f"path must end in .png, got {path}")
    fileio.atomic_write_bytes(path, png_bytes(image))
    return path


RenderFn = Callable[..., Any]


def turntable_frames(
    source: AnimatedResult | FrameStream,
    *,
    resolution: int = 256,
    elevation_deg: float = 15.0,
    turns: float = 1.0,
    start_azimuth_deg: float = 0.0,
    background: tuple[float, float, float] = (1.0, 1.0, 1.0),
    render_fn: RenderFn | None = None,
) -> Iterator[np.ndarray]:
    """Render frame t of the animation from an orbit camera at azimuth
    ``start + 360 * turns * t / T`` (uint8 [H, W, 3] per frame, lazily).

    ``render_fn`` defaults to ``pipeline.render.render(gaussians, camera, background)``
    and must return an object with ``rgb`` [H, W, 3] in [0, 1].
    """
    if isinstance(source, AnimatedResult):
        stream = source.stream()
    elif isinstance(source, FrameStream):
        stream = source
    else:
        raise ExportError(
            f"source must be an AnimatedResult or a FrameStream, got {type(source).__name__}"
        )
    if not (isinstance(resolution, int) and resolution >= 8):
        raise ExportError(f"resolution must be an int >= 8, got {resolution!r}")
    if render_fn is None:
        from pipeline.render import render  # lazily: the renderer is heavy

        render_fn = render
    n = stream.n_frames
    if n is None:
        raise ExportError("turntable_frames needs a FrameStream with n_frames set")
    for t, frame in enumerate(stream.checked()):
        az = start_azimuth_deg + 360.0 * turns * t / n
        cam = OrbitCamera(
            float(az), float(elevation_deg), DEFAULT_DISTANCE, DEFAULT_FOV_Y_DEG,
            resolution, resolution,
        )  # fmt: skip
        out = render_fn(frame_gaussians(stream.static, frame), cam, background=background)
        yield to_uint8(out.rgb, f"render of frame {t}")
