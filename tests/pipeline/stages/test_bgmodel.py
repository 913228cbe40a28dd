"""Background model of a static camera: stillness from optical flow, temporal median
background, and masks (mean IoU >= 0.90 on composites over real static backgrounds)."""

from __future__ import annotations

import functools

import numpy as np
import pytest

from pipeline.stages.bgmodel import (
    STILL_THRESHOLD_PX,
    background_model_masks,
    camera_motion,
    hysteresis,
    pixel_background_alpha,
    temporal_background,
)
from pipeline.synthetic import composite_clip, read_clip


@functools.cache
def _clip(scene: str, background: str, moving: bool = False):
    # the path of bench/masks.py: every pixel of bend and twist shows the background in
    # at least 9 of the 16 frames
    return composite_clip(scene, background, moving_background=moving, travel=0.45, coverage=0.10)


def _iou(alpha: np.ndarray, gt: np.ndarray) -> float:
    m = alpha > 0.5
    return float((m & gt).sum() / (m | gt).sum())


def test_camera_motion_is_still_for_a_static_camera():
    for bg in ("bikes", "bigbuckbunny"):
        cm = camera_motion(_clip("bend", bg).frames)
        assert cm.still and cm.median_px < 0.1 and cm.threshold_px == STILL_THRESHOLD_PX
        assert len(cm.per_pair_px) == 15
        assert 0.05 < cm.moving_frac < 0.25  # the object (a tenth of the frame) moves


def test_camera_motion_is_moving_over_a_moving_clip():
    # 16 frames over bikes' longest shot (frames 76-136, the camera travels): ~4.5 px
    cm = camera_motion(_clip("bend", "bikes", moving=True).frames)
    assert not cm.still and cm.median_px > 10 * STILL_THRESHOLD_PX


def test_camera_motion_measures_a_pan_in_px_at_short_side_256():
    rng = np.random.default_rng(0)
    big = rng.integers(0, 256, (64, 96, 3), dtype=np.uint8)
    big = np.kron(big, np.ones((4, 4, 1), np.uint8))  # 4 px blobs: texture DIS can follow
    big = np.ascontiguousarray(big[:256, :320])
    frames = [big[:128, 2 * i : 2 * i + 160] for i in range(6)]  # 2 px per frame, short side 128
    cm = camera_motion(frames)
    assert not cm.still
    assert cm.median_px == pytest.approx(4.0, abs=0.3)  # 2 px at 128 = 4 px at 256
    assert camera_motion([frames[0]] * 4).median_px == 0.0


def test_temporal_background_recovers_the_real_frame_and_its_noise():
    clip = _clip("twist", "bikes")
    bg, noise = temporal_background(clip.frames)
    truth = read_clip("bikes", 1, (320, 240))[0].astype(np.float32) / 255.0
    assert bg.shape == (240, 320, 3) and bg.dtype == np.float32
    assert noise.shape == (240, 320) and noise.dtype == np.float32
    err = np.abs(bg - truth).max(axis=-1)
    assert np.median(err) < 1.5 / 255 and np.percentile(err, 99) < 6 / 255
    assert 1.2 / 255 < np.median(noise) < 3.0 / 255  # the added noise is 2/255
    assert noise.min() >= 1.0 / 255  # the floor


def test_temporal_background_can_leave_frames_out():
    t, h, w = 9, 8, 8
    frames = [np.full((h, w, 3), 0.2, np.float32) for _ in range(t)]
    covered = [np.zeros((h, w), bool) for _ in range(t)]
    for i in range(6):  # a patch covered in 6 of 9 frames: the plain median is wrong
        frames[i][2:5, 2:5] = 0.9
        covered[i][2:5, 2:5] = True
    bg, _ = temporal_background(frames)
    assert bg[3, 3, 0] == pytest.approx(0.9)
    bg2, noise2 = temporal_background(frames, exclude=covered)
    np.testing.assert_allclose(bg2, 0.2, atol=1e-6)
    np.testing.assert_allclose(noise2, 1.0 / 255, atol=1e-7)
    with pytest.raises(ValueError, match="exclude"):
        temporal_background(frames, exclude=covered[:3])


def test_hysteresis_keeps_weak_pixels_connected_to_strong_ones():
    s = np.zeros((5, 12))
    s[2, 1:5] = [2.0, 2.0, 5.0, 2.0]  # a seeded run
    s[2, 7:11] = 2.0  # weak only: dropped
    out = hysteresis(s, 1.5, 3.0)
    assert out[2, 1:5].all() and not out[2, 7:11].any() and out.sum() == 4


def test_pixel_background_alpha_unmixes_an_edge():
    bg = np.zeros((20, 20, 3), np.float32)
    bg[..., 2] = np.linspace(0, 0.5, 20)[None]  # a non-uniform background
    img = bg.copy()
    img[5:15, 5:15] = (1.0, 0.0, 0.0)
    img[5:15, 15] = 0.5 * np.array([1.0, 0.0, 0.0]) + 0.5 * bg[5:15, 15]  # half covered
    hard = np.zeros((20, 20), bool)
    hard[5:15, 5:16] = True
    a = pixel_background_alpha(img, hard, bg)
    np.testing.assert_allclose(a[7:13, 15], 0.5, atol=1e-5)
    assert (a[6:14, 6:14] == 1).all() and (a[:, :3] == 0).all()


@pytest.mark.parametrize("scene", ["bend", "twist"])
@pytest.mark.parametrize("background", ["carphone_pristine", "bikes"])
def test_background_model_masks_reach_iou_090_on_a_static_real_background(scene, background):
    clip = _clip(scene, background)
    alphas = background_model_masks(clip.frames)
    assert len(alphas) == 16
    assert all(a.shape == (240, 320) and a.dtype == np.float32 for a in alphas)
    assert all(a.min() >= 0 and a.max() <= 1 for a in alphas)
    ious = [_iou(a, g) for a, g in zip(alphas, clip.masks)]
    assert np.mean(ious) >= 0.90 and min(ious) >= 0.85, np.round(ious, 3)


def test_background_model_masks_with_a_given_background():
    clip = _clip("bend", "bikes")
    truth = read_clip("bikes", 1, (320, 240))[0].astype(np.float32) / 255.0
    noise = np.full((240, 320), 2.0 / 255, np.float32)
    alphas = background_model_masks(clip.frames[:1], bg=truth, noise=noise, soft=False)
    assert set(np.unique(alphas[0])) <= {0.0, 1.0}
    assert _iou(alphas[0], clip.masks[0]) >= 0.95


def test_errors():
    f = np.zeros((8, 8, 3), np.uint8)
    with pytest.raises(ValueError, match="no frames"):
        background_model_masks([])
    with pytest.raises(ValueError, match="no frames"):
        camera_motion([])
    with pytest.raises(ValueError, match="at least 3 frames"):
        temporal_background([f, f])
    with pytest.raises(ValueError, match="at least 3 frames"):
        background_model_masks([f, f])
    with pytest.raises(ValueError, match="at least 2 frames"):
        camera_motion([f])
    with pytest.raises(ValueError, match="sizes must match"):
        temporal_background([f, f, np.zeros((8, 9, 3), np.uint8)])
    with pytest.raises(ValueError, match="sizes must match"):
        camera_motion([f, np.zeros((9, 8, 3), np.uint8)])
    with pytest.raises(ValueError, match=r"\[H, W, 3\|4\]"):
        temporal_background([f, f, np.zeros((8, 8), np.uint8)])
    with pytest.raises(ValueError, match="low <= high"):
        background_model_masks([f, f, f], low=3.0, high=1.0)
    with pytest.raises(ValueError, match="bg must be"):
        background_model_masks([f], bg=np.zeros((8, 8), np.float32))
    with pytest.raises(ValueError, match="noise is given without bg"):
        background_model_masks([f, f, f], noise=np.zeros((8, 8), np.float32))
    with pytest.raises(ValueError, match="threshold_px"):
        camera_motion([f, f], threshold_px=0.0)
