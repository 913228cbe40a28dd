"""Every input format decodes to the frames that were written; bad inputs get their own error."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.stages.errors import (
    EmptyInput,
    PipelineError,
    TooLarge,
    TooLong,
    TooManyFrames,
    UnreadableInput,
    UnsupportedFormat,
)
from pipeline.stages.video_io import DecodeLimits, natural_key, read_frames, sample_indices

N = 12


@pytest.fixture(scope="module")
def clip(si):
    return si.frames(N, 120, 160)


def _close(a: np.ndarray, b: np.ndarray, tol: float) -> float:
    err = np.abs(a[..., :3].astype(np.float64) - b[..., :3].astype(np.float64)).mean()
    assert err < tol, err
    return err


def test_sample_indices_even_and_inclusive():
    assert sample_indices(10, 4).tolist() == [0, 3, 6, 9]
    assert sample_indices(5, 8).tolist() == [0, 1, 2, 3, 4]
    assert sample_indices(7, 1).tolist() == [0]
    with pytest.raises(ValueError, match="n_source"):
        sample_indices(0, 3)


def test_natural_sort():
    names = ["f10.png", "f2.png", "f1.png", "F3.png"]
    assert sorted(names, key=natural_key) == ["f1.png", "f2.png", "F3.png", "f10.png"]


@pytest.mark.parametrize(
    "suffix,fourcc,tol",
    [(".mp4", "mp4v", 12.0), (".avi", "MJPG", 8.0), (".mkv", "MJPG", 8.0), (".mov", "mp4v", 12)],
)
def test_cv2_videos_decode(tmp_path, clip, suffix, fourcc, tol, si):
    imgs, _ = clip
    path = si.write_cv2_video(tmp_path / f"clip{suffix}", imgs, fourcc)
    out = read_frames(path, 4)
    assert out.kind == "video" and out.n_source_frames == N
    assert out.indices.tolist() == [0, 4, 7, 11]
    assert out.fps == pytest.approx(24.0)
    assert not out.has_alpha
    for f, i in zip(out.frames, out.indices):
        assert f.shape == (120, 160, 3) and f.dtype == np.uint8
        _close(f, imgs[i], tol)


def test_webm_vp9_decodes(tmp_path, clip, si):
    imgs, _ = clip
    path = si.write_av_video(tmp_path / "clip.webm", imgs, "libvpx-vp9", "yuv420p")
    out = read_frames(path, 3)
    assert out.n_source_frames == N and len(out.frames) == 3
    for f, i in zip(out.frames, out.indices):
        _close(f, imgs[i], 12.0)


def test_mov_with_alpha_goes_through_pyav(tmp_path, si):
    rgba, masks = si.rgba_frames(6, 64, 80)
    path = si.write_av_video(tmp_path / "alpha.mov", rgba, "png", "rgba")
    out = read_frames(path, 6)
    assert out.decoder == "pyav" and out.has_alpha
    assert out.frames[2].shape == (64, 80, 4)
    np.testing.assert_array_equal(out.frames[2], rgba[2])  # png codec is lossless


def test_gif_with_and_without_alpha(tmp_path, clip, si):
    imgs, _ = clip
    out = read_frames(si.write_gif(tmp_path / "a.gif", imgs, 50), 4)
    assert out.kind == "gif" and not out.has_alpha and out.n_source_frames == N
    assert out.fps == pytest.approx(20.0)
    _close(out.frames[1], imgs[out.indices[1]], 10.0)  # palette quantisation
    rgba, masks = si.rgba_frames(5, 60, 80)
    out = read_frames(si.write_gif(tmp_path / "b.gif", rgba), 5)
    assert out.has_alpha
    assert si.iou(out.frames[3][..., 3] > 127, masks[3]) > 0.999


def test_folder_and_zip_of_pngs_sorted_naturally(tmp_path, clip, si):
    imgs, _ = clip
    folder = si.write_pngs(tmp_path / "frames", imgs)  # frame_0 .. frame_11: needs natural sort
    for src in (folder, si.write_zip(tmp_path / "frames.zip", folder)):
        out = read_frames(src, N, DecodeLimits(folder_fps=10.0))
        assert out.n_source_frames == N and out.fps == 10.0
        for f, i in zip(out.frames, out.indices):
            np.testing.assert_array_equal(f, imgs[i])  # lossless, right order


def test_folder_of_rgba_pngs_and_jpgs(tmp_path, si):
    rgba, _ = si.rgba_frames(4, 50, 60)
    out = read_frames(si.write_pngs(tmp_path / "rgba", rgba), 4)
    assert out.has_alpha
    np.testing.assert_array_equal(out.frames[1], rgba[1])
    imgs, _ = si.frames(3, 50, 60)
    out = read_frames(si.write_pngs(tmp_path / "jpg", imgs, ".jpg"), 3)
    assert len(out.frames) == 3 and not out.has_alpha
    _close(out.frames[0], imgs[0], 6.0)


def test_folder_and_zip_of_bmp_and_webp_frames(tmp_path, clip, si):
    """The frame formats the API accepts in an archive (png, jpg, webp, bmp) all decode."""
    imgs, _ = clip
    for ext in (".bmp", ".webp"):
        folder = si.write_pngs(tmp_path / ext[1:], imgs[:4], ext)
        assert sorted(p.suffix for p in folder.iterdir()) == [ext] * 4
        for src in (folder, si.write_zip(tmp_path / f"{ext[1:]}.zip", folder)):
            out = read_frames(src, 4)
            assert out.n_source_frames == 4 and not out.has_alpha
            _close(out.frames[2], imgs[out.indices[2]], 0.5 if ext == ".bmp" else 8.0)


def _bad_input(d, kind):
    match kind:
        case "txt":
            p = d / "x.txt"
            p.write_text("hi")
        case "empty-file":
            p = d / "e.mp4"
            p.write_bytes(b"")
        case "garbage-mp4":
            p = d / "g.mp4"
            p.write_bytes(b"\x00garbage" * 100)
        case "garbage-gif":
            p = d / "g.gif"
            p.write_bytes(b"GIF89a-broken")
        case "garbage-zip":
            p = d / "z.zip"
            p.write_bytes(b"PK-not-a-zip")
        case "empty-dir":
            p = d / "empty"
            p.mkdir()
        case _:
            p = d / "missing.mp4"
    return p


@pytest.mark.parametrize(
    "kind,err,code",
    [
        ("txt", UnsupportedFormat, "unsupported_format"),
        ("empty-file", EmptyInput, "empty_input"),
        ("garbage-mp4", UnreadableInput, "unreadable_input"),
        ("garbage-gif", UnreadableInput, "unreadable_input"),
        ("garbage-zip", UnreadableInput, "unreadable_input"),
        ("empty-dir", EmptyInput, "empty_input"),
        ("missing", UnreadableInput, "unreadable_input"),
    ],
)
def test_bad_inputs_have_their_own_errors(tmp_path, kind, err, code):
    path = _bad_input(tmp_path, kind)
    with pytest.raises(err) as info:
        read_frames(path, 4)
    assert isinstance(info.value, PipelineError) and info.value.code == code
    assert path.name in str(info.value) or code == "unsupported_format"


def test_zip_without_images_is_empty(tmp_path):
    import zipfile

    with zipfile.ZipFile(tmp_path / "t.zip", "w") as z:
        z.writestr("readme.txt", "no frames here")
    with pytest.raises(EmptyInput, match="no PNG/JPG"):
        read_frames(tmp_path / "t.zip", 4)


def test_limits(tmp_path, clip, si):
    imgs, _ = clip
    video = si.write_cv2_video(tmp_path / "c.avi", imgs, "MJPG", fps=24.0)
    with pytest.raises(TooManyFrames) as e:
        read_frames(video, 4, DecodeLimits(max_input_frames=10))
    assert e.value.code == "too_many_frames" and "max_input_frames" in str(e.value)
    with pytest.raises(TooLong) as e:
        read_frames(video, 4, DecodeLimits(max_seconds=0.25))  # 12 frames at 24 fps = 0.5 s
    assert e.value.code == "too_long"
    with pytest.raises(TooLarge) as e:
        read_frames(video, 4, DecodeLimits(max_side=100))
    assert e.value.code == "too_large" and "160x120" in str(e.value)
    with pytest.raises(TooLarge, match="MB"):
        read_frames(video, 4, DecodeLimits(max_file_mb=1e-3))


def test_frames_of_different_sizes(tmp_path):
    import cv2

    d = tmp_path / "mixed"
    d.mkdir()
    cv2.imwrite(str(d / "a1.png"), np.zeros((10, 12, 3), np.uint8))
    cv2.imwrite(str(d / "a2.png"), np.zeros((11, 12, 3), np.uint8))
    with pytest.raises(UnreadableInput, match="differ in size"):
        read_frames(d, 2)
