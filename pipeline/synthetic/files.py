"""Byte-deterministic writers: RGBA PNG, H.264 mp4, npz and JSON.

Same inputs give the same bytes on the same machine and library versions:
- PNG through Pillow, which writes no tIME/text chunks unless asked;
- npz through our own zip writer with a fixed timestamp (``np.savez`` stamps each member
  with the current time, so two runs differ);
- mp4 through PyAV/libx264 with one encoder thread, fixed options and FFmpeg's
  ``bitexact`` flags (no library version string, no creation time in the container).
Every file is written to a temporary name in its folder and moved into place.
"""

from __future__ import annotations

import io
import json
import os
import zipfile
from collections.abc import Iterable, Mapping
from fractions import Fraction
from pathlib import Path

import numpy as np

from pipeline import fileio
from pipeline.synthetic.errors import SyntheticError

_ZIP_TIME = (1980, 1, 1, 0, 0, 0)
# libx264 settings: constant quality, fixed GOP, no scene-cut dependent choices.
X264_OPTIONS = {"crf": "18", "preset": "medium", "g": "48", "sc_threshold": "0"}


def _atomic_write(path: Path, data: bytes) -> None:
    fileio.atomic_write_bytes(path, data)


def to_uint8(img: np.ndarray) -> np.ndarray:
    """Float image in [0, 1] -> uint8 with round-half-to-even (deterministic)."""
    return np.clip(np.rint(np.asarray(img, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)


def write_png_rgba(path: str | os.PathLike, rgba: np.ndarray) -> None:
    """float RGBA [H, W, 4] in [0, 1] (straight alpha) -> 8-bit RGBA PNG."""
    from PIL import Image

    if not isinstance(rgba, np.ndarray) or rgba.ndim != 3 or rgba.shape[2] != 4:
        shape = rgba.shape if isinstance(rgba, np.ndarray) else type(rgba).__name__
        raise SyntheticError(f"rgba must be a numpy array [H, W, 4], got {shape}")
    buf = io.BytesIO()
    Image.fromarray(to_uint8(rgba), mode="RGBA").save(buf, format="PNG", compress_level=6)
    _atomic_write(Path(path), buf.getvalue())


def write_npz(path: str | os.PathLike, arrays: Mapping[str, np.ndarray]) -> None:
    """Like ``np.savez`` (loadable with ``np.load``) but with fixed zip timestamps."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        for name, arr in arrays.items():
            member = io.BytesIO()
            np.lib.format.write_array(member, np.ascontiguousarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_TIME)
            info.compress_type = zipfile.ZIP_DEFLATED
            info.external_attr = 0o644 << 16
            zf.writestr(info, member.getvalue())
    _atomic_write(Path(path), buf.getvalue())


def write_json(path: str | os.PathLike, obj: object) -> None:
    _atomic_write(Path(path), (json.dumps(obj, indent=2) + "\n").encode("utf-8"))


def write_mp4(path: str | os.PathLike, frames_rgb: Iterable[np.ndarray], fps: float) -> int:
    """RGB frames (float [H, W, 3] in [0, 1], even H and W) -> H.264 yuv420p mp4.

    Returns the number of frames written.
    """
    import av

    if not (isinstance(fps, int | float) and fps > 0 and np.isfinite(fps)):
        raise SyntheticError(f"fps must be a positive number, got {fps!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with fileio.atomic_path(path) as tmp:
        rate = Fraction(fps).limit_denominator(1001)
        n = 0
        container = av.open(
            str(tmp),
            mode="w",
            format="mp4",
            container_options={"fflags": "+bitexact"},
        )
        try:
            stream = None
            for frame in frames_rgb:
                img = to_uint8(frame)
                if img.ndim != 3 or img.shape[2] != 3:
                    raise SyntheticError(f"video frames must be [H, W, 3], got {img.shape}")
                h, w = img.shape[:2]
                if stream is None:
                    if h % 2 or w % 2:
                        raise SyntheticError(f"H.264 yuv420p needs even width/height, got {w}x{h}")
                    stream = container.add_stream("libx264", rate=rate)
                    stream.width, stream.height, stream.pix_fmt = w, h, "yuv420p"
                    stream.codec_context.thread_count = 1
                    stream.codec_context.flags |= int(av.codec.context.Flags.bitexact)
                    stream.options = dict(X264_OPTIONS)
                elif (h, w) != (stream.height, stream.width):
                    raise SyntheticError(
                        f"video frame {n} is {w}x{h}, expected {stream.width}x{stream.height}"
                    )
                vf = av.VideoFrame.from_ndarray(img, format="rgb24")
                vf.pts = n
                for packet in stream.encode(vf):
                    container.mux(packet)
                n += 1
            if stream is None:
                raise SyntheticError("write_mp4 got no frames")
            for packet in stream.encode(None):
                container.mux(packet)
        except BaseException:
            container.close()
            raise
        container.close()
    return n
