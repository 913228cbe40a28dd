"""The moving camera's aligned background model (``pipeline.stages.bgalign``): homographies
of a known pan, the chained maps, the object found against a panning textured background,
and refusal where no homography explains the frames."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.stages import bgalign

cv2 = pytest.importorskip("cv2")

H, W = 120, 160


def _texture(seed: int, h: int, w: int) -> np.ndarray:
    """A smooth random colour texture (float32 [h, w, 3] in [0, 1]) DIS can follow."""
    rng = np.random.default_rng(seed)
    tex = rng.random((h // 4, w // 4, 3)).astype(np.float32)
    tex = cv2.resize(tex, (w, h), interpolation=cv2.INTER_CUBIC)
    return np.clip(cv2.GaussianBlur(tex, (0, 0), 1.0), 0, 1)


def _pan_clip(n: int = 8, pan: float = 3.0, obj_speed: float = 6.0):
    """A textured background panned by ``pan`` px per frame (the camera), a red textured
    disk moving by ``obj_speed`` px per frame in the image; returns frames, true masks."""
    big = 0.7 * _texture(0, H, W + int(abs(pan) * n) + 8)
    disk_tex = _texture(1, H, W)
    gy, gx = np.mgrid[0:H, 0:W]
    frames, masks = [], []
    for t in range(n):
        m = np.float32([[1, 0, -pan * t], [0, 1, 0]])  # the view slides right over big
        bg = cv2.warpAffine(big, m, (W, H), flags=cv2.INTER_LINEAR)
        cx, cy = 30 + obj_speed * t, 60
        inside = (gx - cx) ** 2 + (gy - cy) ** 2 < 18**2
        f = bg.copy()
        f[inside] = np.float32([0.9, 0.15, 0.1]) + 0.1 * disk_tex[inside]  # a red object
        frames.append(f)
        masks.append(inside)
    return frames, masks


def test_the_pairs_homographies_recover_a_known_pan_and_chain():
    frames, _ = _pan_clip(n=6, pan=3.0)
    u8 = [np.rint(f * 255).astype(np.uint8) for f in frames]
    al = bgalign.align(u8)
    assert min(al.inliers) > 0.8, al.inliers
    # frame t+1 -> frame t: the background content moved left by 3 px, so x + 3
    for hom in al.pair:
        np.testing.assert_allclose(hom[:2, 2], [3.0, 0.0], atol=0.15)
        np.testing.assert_allclose(hom[:2, :2], np.eye(2), atol=0.01)
    # chained: frame 5 -> frame 0 adds 15 px, and there and back is the identity
    np.testing.assert_allclose(al.to(5, 0)[:2, 2], [15.0, 0.0], atol=0.5)
    back = al.to(0, 5) @ al.to(5, 0)
    np.testing.assert_allclose(back / back[2, 2], np.eye(3), atol=1e-6)
    assert al.reach(2, window=12) == list(range(6))
    assert al.reach(2, window=1) == [1, 2, 3]


def test_the_reach_stops_at_a_pair_that_does_not_hold():
    al = bgalign.Alignment(tuple(np.eye(3) for _ in range(5)), (0.9, 0.9, 0.1, 0.9, 0.9))
    assert al.reach(1, window=12) == [0, 1, 2]
    assert al.reach(4, window=12) == [3, 4, 5]


def test_the_object_is_found_against_a_panning_background():
    frames, masks = _pan_clip(n=10)
    ev = bgalign.aligned_background_masks(frames)
    assert ev is not None
    ious = []
    for t, (m, g) in enumerate(zip(ev.object, masks)):
        assert ev.holds(t)
        ious.append((m & g).sum() / max((m | g).sum(), 1))
        # background evidence never lands on the object, and covers most of the rest
        assert not (ev.background[t] & g).any()
        far = ev.modelled[t] & ~cv2.dilate(g.astype(np.uint8), np.ones((11, 11))).astype(bool)
        assert ev.background[t][far].mean() > 0.9
    assert np.mean(ious) > 0.9, ious


def test_unrelated_frames_or_too_few_are_not_modelled():
    noise = [_texture(10 + i, H, W) for i in range(8)]  # a cut every frame
    assert bgalign.aligned_background_masks(noise) is None
    frames, _ = _pan_clip(n=4)
    assert bgalign.aligned_background_masks(frames) is None  # needs MIN_VIEWS + 1 frames
