"""Background evidence for a moving camera: frames aligned by homographies, then a median.

A camera that pans, tilts or zooms over a far (or flat) background moves the background by
a homography between frames. Fitted to the dense flow between consecutive frames (RANSAC,
so the object and other small movers are outliers) and chained, the homographies map every
frame onto every other one; for each frame t the other frames, warped onto t, show t's
background wherever the object was elsewhere, and their per-pixel median is t's
background as the static model's temporal median is (``bgmodel``). The change against it
(the same normalised colour distance, hysteresis and clean-up) is the object.

A frame is modelled only through pairs whose homography explains at least
``MIN_INLIERS`` of the sampled flow within 1 px (the chain stops at a cut, at parallax of
a near scene, at a background that moves on its own), and only where at least
``MIN_VIEWS`` other frames show its pixel; ``aligned_background_masks`` returns None when
no frame is. The prompt's propagation (``prompt``) uses the model as evidence only: its
background pixels may not be sure object, and flow-inconsistent ones are certain
background (the gap between two legs that the warped mask would keep filled). Measured on
``bench/masks.py``'s moving composites (docs/pipeline.md §2.1).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from pipeline.stages import bgmodel
from pipeline.stages.pixels import as_float_rgb, disk, keep_large_components
from pipeline.tracking.flow import to_uint8

# Share of the sampled flow a pair's homography must explain within 1 px: consecutive
# frames of bigbuckbunny's pans 0.73-0.97 (0.58-0.68 with a composited object and the
# rabbit moving), carphone's shaking in-car camera 0.25-0.73, bikes 0.01-0.93 (fast pans).
MIN_INLIERS = 0.5
MIN_VIEWS = 4  # other frames that must show a pixel's background for the model to judge it
WINDOW = 12  # frames on each side of t whose warped views make t's background
GRID = 4  # px between the flow samples the homographies are fitted to


@dataclass(frozen=True)
class Alignment:
    """``pair``: homography of frame t+1 -> frame t coordinates (3x3) per consecutive pair;
    ``inliers``: the share of samples each one explains within 1 px."""

    pair: tuple[np.ndarray, ...]
    inliers: tuple[float, ...]

    def reach(self, t: int, window: int, min_inliers: float = MIN_INLIERS) -> list[int]:
        """Frames within ``window`` of t joined to it by pairs that all hold."""
        lo = t
        while lo > 0 and t - lo < window and self.inliers[lo - 1] >= min_inliers:
            lo -= 1
        hi = t
        while hi < len(self.inliers) and hi - t < window and self.inliers[hi] >= min_inliers:
            hi += 1
        return list(range(lo, hi + 1))

    def to(self, t: int, s: int) -> np.ndarray:
        """Homography from frame t's pixel coordinates to frame s's."""
        h = np.eye(3)
        if s > t:
            for i in range(t, s):  # t -> t+1 -> ... -> s: invert pair[i] (i+1 -> i)
                h = np.linalg.inv(self.pair[i]) @ h
        else:
            for i in range(t - 1, s - 1, -1):
                h = self.pair[i] @ h
        return h / h[2, 2]


def align(frames_u8: Sequence[np.ndarray], flows: Sequence[np.ndarray] | None = None) -> Alignment:
    """Fit the consecutive homographies to DIS flow (frame t+1 -> t) on a grid."""
    import cv2

    from pipeline.tracking.flow import dense_flow

    hs, inl = [], []
    h, w = frames_u8[0].shape[:2]
    gy, gx = np.mgrid[GRID // 2 : h : GRID, GRID // 2 : w : GRID].astype(np.float32)
    src = np.stack([gx.ravel(), gy.ravel()], -1)
    for i in range(len(frames_u8) - 1):
        f = (
            flows[i]
            if flows is not None
            else dense_flow(frames_u8[i + 1], frames_u8[i], "dis_medium")
        )
        d = f[gy.astype(int), gx.astype(int)].reshape(-1, 2)
        dst = src + d
        hom, mask = cv2.findHomography(src, dst, cv2.RANSAC, 1.0, maxIters=2000, confidence=0.995)
        if hom is None:
            hs.append(np.eye(3))
            inl.append(0.0)
            continue
        hs.append(hom)
        inl.append(float(mask.mean()))
    return Alignment(tuple(hs), tuple(inl))


def _warped_stack(
    frames: Sequence[np.ndarray], al: Alignment, t: int, window: int, min_inliers: float
) -> tuple[np.ndarray, np.ndarray, list[int]]:
    import cv2

    h, w = frames[0].shape[:2]
    idx = [s for s in al.reach(t, window, min_inliers) if s != t]
    out = np.empty((len(idx), h, w, 3), np.float32)
    valid = np.empty((len(idx), h, w), bool)
    ones = np.ones((h, w), np.float32)
    for j, s in enumerate(idx):
        m = al.to(t, s)
        flags = cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP
        out[j] = cv2.warpPerspective(
            frames[s], m, (w, h), flags=flags, borderMode=cv2.BORDER_REPLICATE
        )
        v = cv2.warpPerspective(ones, m, (w, h), flags=flags, borderValue=0.0)
        valid[j] = v > 0.999
    return out, valid, idx


def _warp_mask(mask: np.ndarray, m: np.ndarray) -> np.ndarray:
    import cv2

    h, w = mask.shape
    flags = cv2.INTER_NEAREST | cv2.WARP_INVERSE_MAP
    return cv2.warpPerspective(mask.astype(np.uint8), m, (w, h), flags=flags) > 0


def _clean(m: np.ndarray, radius: int) -> np.ndarray:
    """Open, drop specks (components under 1 % of the largest); several parts stay (the
    object and another mover), and no hole is filled (the gap between two legs)."""
    return keep_large_components(ndimage.binary_opening(m, disk(radius)), 0.01)


def _median(stack: np.ndarray, keep: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``bgmodel.masked_median`` of the kept views, and how many views each pixel kept."""
    bg, noise = bgmodel.masked_median(stack, keep)
    return bg, noise, keep.sum(0)


@dataclass(frozen=True)
class Evidence:
    """Per frame, bool [H, W]: ``object``: the change against the aligned median (hysteresis,
    specks dropped); ``background``: modelled pixels that match the median (score below
    ``BG_SCORE``) whose views agree (spread below ``BG_MAX_SPREAD``) and that lie more than
    ``BG_MARGIN`` px from any object pixel; ``modelled``:
    pixels that ``MIN_VIEWS`` other frames show; ``holds(i)``: frame i has modelled
    pixels at all."""

    object: list[np.ndarray]
    background: list[np.ndarray]
    modelled: list[np.ndarray]
    noise: list[np.ndarray]  # float32 [H, W]: the views' spread about the median (std)

    def holds(self, i: int) -> bool:
        return bool(self.modelled[i].any())


BG_SCORE = 1.0  # normalised distance below which a modelled pixel is background (LOW is 1.5)
BG_MARGIN = 4  # px kept clear of the object mask (DIS smears motion over the edge)
# Most spread of the views about the median (per-channel std, [0, 1] units) for a pixel to
# be background evidence: where the object covers a pixel in most views (a long bar
# travelling along itself) the median is the object and the pixel matches it, but the
# views disagree (they show different parts of its texture). Measured on bigbuckbunny and
# bikes composites: true background keeps 93-98 % of its evidence, such object pixels
# 0-1.6 % (0.17-0.21 median spread against 0.007-0.012).
BG_MAX_SPREAD = 0.05


def aligned_background_masks(
    frames: Sequence[np.ndarray],
    *,
    al: Alignment | None = None,
    window: int = WINDOW,
    min_inliers: float = MIN_INLIERS,
    min_views: int = MIN_VIEWS,
    low: float = bgmodel.LOW,
    high: float = bgmodel.HIGH,
    floor: float = bgmodel.DIST_FLOOR,
) -> Evidence | None:
    """The aligned background model's :class:`Evidence` for ``frames`` (RGB, one size), or
    None when it models no frame (fewer than ``min_views + 1`` frames, or no run of pairs
    that hold). Two passes, as ``bgmodel.background_model_masks``: the second median leaves
    out, per view, the pixels where the first pass found the object in that view."""
    if len(frames) < min_views + 1:
        return None
    if al is None:
        al = align([np.ascontiguousarray(to_uint8(f[..., :3])) for f in frames])
    if not any(i >= min_inliers for i in al.inliers):
        return None
    rgb = [as_float_rgb(f) for f in frames]
    h, w = rgb[0].shape[:2]
    radius = max(1, int(round(0.006 * min(h, w))))
    stacks = [_warped_stack(rgb, al, t, window, min_inliers) for t in range(len(rgb))]
    if not any(len(idx) >= min_views for _, _, idx in stacks):
        return None

    def change(t: int, keep: np.ndarray, ok: np.ndarray | None) -> tuple[np.ndarray, ...]:
        st = stacks[t][0]
        bg, noise, n = _median(st, keep) if len(st) else (rgb[t], np.ones((h, w)), np.zeros((h, w)))
        ok = n >= min_views if ok is None else ok
        score = np.where(ok, bgmodel.difference_score(rgb[t], bg, noise, floor), 0.0)
        return _clean(bgmodel.hysteresis(score, low, high), radius), ok, score, noise

    first = [change(t, stacks[t][1], None) for t in range(len(rgb))]
    grown = [ndimage.binary_dilation(f[0], disk(2)) for f in first]
    obj, back, modelled, spread = [], [], [], []
    for t, (_, valid, idx) in enumerate(stacks):
        keep = valid.copy()
        for j, s in enumerate(idx):
            keep[j] &= ~_warp_mask(grown[s], al.to(t, s))
        keep |= valid & (keep.sum(0) < min_views)[None]
        ok = first[t][1]
        m, _, score, noise = change(t, keep, ok)
        obj.append(m)
        modelled.append(ok)
        spread.append(noise)
        agree = (score < BG_SCORE) & (noise < BG_MAX_SPREAD)
        back.append(ok & agree & ~ndimage.binary_dilation(m, disk(BG_MARGIN)))
    return Evidence(obj, back, modelled, spread)
