"""mp4 previews, side-by-side strips, PNG posters and turntables."""

from __future__ import annotations

import importlib
import importlib.util
from types import SimpleNamespace

import av
import numpy as np
import pytest
from dm4d_export_examples import synthetic_result
from PIL import Image

from pipeline.export import (
    ExportError,
    read_mp4,
    side_by_side,
    turntable_frames,
    write_mp4,
    write_png,
)


def _clip(T: int, H: int, W: int) -> np.ndarray:
    """Smooth moving gradients (compress well, so decoded values stay close)."""
    y, x = np.mgrid[0:H, 0:W] / max(H, W)
    t = np.arange(T)[:, None, None] / T
    return np.stack([x + 0 * t, y + 0 * t, 0.5 + 0.4 * np.sin(2 * np.pi * (x + t))], -1).clip(0, 1)


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * np.log10(255.0**2 / max(mse, 1e-12))


def test_mp4_is_browser_playable_h264(tmp_path):
    clip = _clip(12, 48, 64)
    p = write_mp4(clip, tmp_path / "preview.mp4", fps=12)
    assert not (tmp_path / "preview.partial.mp4").exists()
    frames, codec, fps = read_mp4(p)
    assert codec == "h264" and frames.shape == (12, 48, 64, 3) and fps == pytest.approx(12)
    with av.open(str(p)) as box:
        s = box.streams.video[0]
        assert s.codec_context.pix_fmt == "yuv420p" and s.frames in (0, 12)
    assert _psnr(frames, np.round(clip * 255)) > 35
    # +faststart puts the moov atom before the media data
    data = p.read_bytes()
    assert 0 <= data.find(b"moov") < data.find(b"mdat")


def test_mp4_odd_sizes_are_padded_and_fractional_fps(tmp_path):
    clip = (_clip(5, 31, 45) * 255).astype(np.uint8)
    frames, _, fps = read_mp4(write_mp4(iter(clip), tmp_path / "odd.mp4", fps=29.97))
    assert frames.shape == (5, 32, 46, 3) and fps == pytest.approx(29.97, abs=1e-3)
    assert _psnr(frames[:, :31, :45], clip) > 30  # tiny frame: 4:2:0 chroma costs ~5 dB


def test_mp4_rejects_bad_input(tmp_path):
    with pytest.raises(ExportError, match="fps must be a positive number"):
        write_mp4(np.zeros((2, 8, 8, 3)), tmp_path / "a.mp4", fps=0)
    with pytest.raises(ExportError, match=r"frames\[1\] is \(8, 10\), earlier frames are \(8, 8\)"):
        write_mp4([np.zeros((8, 8, 3)), np.zeros((8, 10, 3))], tmp_path / "a.mp4", fps=5)
    with pytest.raises(ExportError, match="at least one image"):
        write_mp4([], tmp_path / "a.mp4", fps=5)


def test_side_by_side_resizes_and_gaps():
    a = np.zeros((3, 20, 30, 3), np.uint8)
    b = np.full((3, 10, 10, 3), 1.0, np.float32)
    out = side_by_side(a, b, gap=2)
    assert out.shape == (3, 20, 52, 3) and out.dtype == np.uint8
    assert (out[:, :, :30] == 0).all() and (out[:, :, 30:] == 255).all()
    assert side_by_side(a[0], b[0]).shape == (20, 50, 3)
    with pytest.raises(ExportError, match="same number of frames"):
        side_by_side(a, b[:2])


def test_png_round_trip(tmp_path):
    img = (_clip(1, 17, 23)[0] * 255).round().astype(np.uint8)
    p = write_png(img, tmp_path / "poster.png")
    np.testing.assert_array_equal(np.asarray(Image.open(p).convert("RGB")), img)


def test_turntable_cameras_and_frames_with_a_stub_renderer():
    r = synthetic_result(n_frames=4)
    seen = []

    def stub(gaussians, camera, background):
        seen.append((camera.azimuth_deg, camera.elevation_deg, camera.width, gaussians.n))
        rgb = np.full((camera.height, camera.width, 3), camera.azimuth_deg / 360.0, np.float32)
        return SimpleNamespace(rgb=rgb)

    frames = list(turntable_frames(r, resolution=16, elevation_deg=10, render_fn=stub))
    assert [s[0] for s in seen] == [0.0, 90.0, 180.0, 270.0]
    assert all(s[1:] == (10.0, 16, r.n_gaussians) for s in seen)
    assert frames[2].shape == (16, 16, 3) and frames[2][0, 0, 0] == 128


@pytest.mark.skipif(
    importlib.util.find_spec("pipeline.render") is None
    or not hasattr(importlib.import_module("pipeline.render"), "render"),
    reason="pipeline.render.render (the Gaussian renderer) is not available yet",
)
def test_turntable_with_the_real_renderer():
    r = synthetic_result(n_frames=2)
    frames = list(turntable_frames(r, resolution=64, elevation_deg=20))
    assert len(frames) == 2 and frames[0].shape == (64, 64, 3)
    f = frames[0].astype(float)
    # white background at the corners; the torus (radius 0.47 in a 1.34-unit-wide view)
    # covers a good part of the frame but not all of it (its hole shows at 20 degrees)
    assert (f[:3, :3] > 250).all() and (f[-3:, -3:] > 250).all()
    covered = (f < 245).any(-1).mean()
    assert 0.15 < covered < 0.8


def test_mp4_is_bt709_limited_range_tagged_and_encoded(tmp_path):
    """Tags on the stream (what ffprobe reports as color_range=tv, bt709 x 3) and pixels
    encoded with the BT.709 matrix: decoding them as BT.709 gives the colours back, as
    BT.601 (what an untagged decoder would pick for SD) visibly does not."""
    colors = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [200, 120, 40], [30, 160, 220],
                       [128, 128, 128], [250, 250, 250], [10, 10, 10]], np.uint8)  # fmt: skip
    img = np.repeat(np.repeat(colors[None], 32, 0), 32, 1).reshape(32, 8 * 32, 3)
    path = write_mp4(np.stack([img] * 3), tmp_path / "c.mp4", 10.0, crf=0)
    with av.open(str(path)) as box:
        stream = box.streams.video[0]
        cc = stream.codec_context
        tags = (cc.color_range, cc.colorspace, cc.color_primaries, cc.color_trc)
        frame = next(box.decode(stream))
        as709 = frame.reformat(format="rgb24", src_colorspace="itu709",
                               src_color_range="MPEG").to_ndarray()  # fmt: skip
        as601 = frame.reformat(format="rgb24", src_colorspace="itu601",
                               src_color_range="MPEG").to_ndarray()  # fmt: skip
    assert tags == (1, 1, 1, 1)  # MPEG (limited) range; BT.709 matrix, primaries, transfer
    centre = lambda a: a[16::32, 16::32][0].astype(int)  # noqa: E731
    assert np.abs(centre(as709) - colors).max() <= 3
    assert np.abs(centre(as601) - colors).max() >= 15
    # luma code values: Y = 16 + 219 (0.2126 R + 0.7152 G + 0.0722 B) / 255 (BT.709,
    # limited range); BT.601's weights would put pure red at 82, not 63
    assert frame.format.name == "yuv420p"
    y = centre(frame.to_ndarray()[:32, :, None])[:, 0]  # the luma plane's patch centres
    want = 16 + 219 * (colors @ np.array([0.2126, 0.7152, 0.0722])) / 255
    assert np.abs(y - want).max() <= 1.0, (y, want)
    # read_mp4 decodes by the tags
    frames, _, _ = read_mp4(path)
    assert np.abs(centre(frames[0]) - colors).max() <= 3
