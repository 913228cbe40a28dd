"""The prompt and the mask it gives on its own frame (the key frame of the propagation).

:class:`Prompt` is a box and/or points on one sampled frame (``Box``, ``Point``: source
pixels). :func:`key_mask` makes that frame's mask with OpenCV GrabCut initialised from the
box (points are hard labels), optionally seeded by :func:`motion_seeds` (pixels that move
against a fitted background motion) and cleaned up by ``_clean``; :func:`colour_model` is
the object's GrabCut colour model on it, which the propagation holds fixed. ``_fb_ok`` (the
forward-backward flow check) is shared with the propagation. The propagation over the other
frames is in :mod:`pipeline.stages.prompt`, which re-exports these names.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from pipeline.stages.errors import NoForeground
from pipeline.stages.masks import largest_component
from pipeline.stages.pixels import disk, keep_large_components
from pipeline.tracking.flow import dense_flow

log = logging.getLogger("pipeline.stages.prompt")  # the prompt's logger, as before the split

Box = tuple[int, int, int, int]
Point = tuple[int, int]


@dataclass(frozen=True)
class Prompt:
    """A box and/or points on sampled frame ``frame`` (source pixel coordinates)."""

    box: Box | None = None
    fg_points: tuple[Point, ...] = ()
    bg_points: tuple[Point, ...] = ()
    frame: int = 0

    def __post_init__(self) -> None:
        if self.box is None and not self.fg_points:
            raise ValueError("a prompt needs a box or at least one foreground point")


def _grabcut(rgb_u8: np.ndarray, gc: np.ndarray, rect: Box | None, iters: int) -> np.ndarray | None:
    import cv2

    cv2.setRNGSeed(0)  # GrabCut's k-means draws from OpenCV's global RNG: same input, same mask
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    bgr = np.ascontiguousarray(rgb_u8[..., ::-1])
    try:
        if rect is not None:
            x0, y0, x1, y1 = rect
            cv2.grabCut(bgr, gc, (x0, y0, x1 - x0, y1 - y0), bgd, fgd, 1, cv2.GC_INIT_WITH_RECT)
            mode = cv2.GC_EVAL
            iters = max(iters - 1, 0)
        else:
            mode = cv2.GC_INIT_WITH_MASK
        if iters > 0:
            cv2.grabCut(bgr, gc, None, bgd, fgd, iters, mode)  # type: ignore[call-overload]
    except cv2.error as exc:  # degenerate colour models (e.g. a one-colour band)
        log.debug("GrabCut failed: %s", exc)
        return None
    return (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)


def _stamp(gc: np.ndarray, pts: Sequence[Point], value: int, r: int, scale: float) -> None:
    h, w = gc.shape
    d = disk(r)
    for x, y in pts:
        cx, cy = int(round(x * scale)), int(round(y * scale))
        ys, xs = np.nonzero(d)
        ys, xs = ys + cy - r, xs + cx - r
        ok = (ys >= 0) & (ys < h) & (xs >= 0) & (xs < w)
        gc[ys[ok], xs[ok]] = value


def motion_seeds(
    rgb_k: np.ndarray, rgb_n: np.ndarray, rect: Box, min_px: float = 1.5
) -> np.ndarray:
    """Pixels inside ``rect`` that move against the background between frames k and n.

    The background motion is a homography fitted (RANSAC) to the flow outside the box, so a
    still or a panning camera both work; a pixel is a seed where its flow is
    forward-backward consistent and differs from the background's by more than
    ``max(min_px, 4 x the background's own median residual)``, and where it moves at all
    (more than 4 x the median motion outside the box). Parts of a deforming object
    that do not move give no seeds; they are left to GrabCut.
    """
    import cv2

    h, w = rgb_k.shape[:2]
    x0, y0, x1, y1 = rect
    f_kn = dense_flow(rgb_k, rgb_n, "dis_medium")
    f_nk = dense_flow(rgb_n, rgb_k, "dis_medium")
    ok = _fb_ok(f_kn, f_nk, tol=1.0)
    inside = np.zeros((h, w), bool)
    inside[y0:y1, x0:x1] = True
    gy, gx = np.mgrid[0:h, 0:w].astype(np.float32)
    pts = np.stack([gx, gy], -1)
    out_sel = ~inside & ok
    out_sel[:, np.arange(w) % 3 != 0] = False  # every third pixel is plenty for RANSAC
    out_sel[np.arange(h) % 3 != 0, :] = False
    src = pts[out_sel]
    if len(src) < 20:
        return np.zeros((h, w), bool)
    dst = src + f_kn[out_sel]
    hom, _ = cv2.findHomography(src, dst, cv2.RANSAC, 1.0)
    if hom is None:
        return np.zeros((h, w), bool)
    pred = cv2.perspectiveTransform(pts.reshape(-1, 1, 2), hom).reshape(h, w, 2) - pts
    resid = np.linalg.norm(f_kn - pred, axis=-1)
    thr = max(min_px, 4.0 * float(np.median(resid[out_sel])))
    # Moving against the fitted background motion *and* against a still background: where
    # RANSAC locks on to a moving part of the scene (a car window) the still interior
    # would otherwise count as moving.
    still_thr = max(min_px, 4.0 * float(np.median(np.linalg.norm(f_kn[out_sel], axis=-1))))
    moving = np.linalg.norm(f_kn, axis=-1) > still_thr
    seeds = inside & ok & (resid > thr) & moving
    # DIS spreads motion a few px onto the still background next to the object: erode
    seeds = ndimage.binary_erosion(ndimage.binary_opening(seeds, disk(1)), disk(3))
    return seeds


def key_mask(
    rgb_u8: np.ndarray,
    prompt: Prompt,
    scale: float,
    iters: int = 5,
    seeds: np.ndarray | None = None,
) -> np.ndarray:
    """The prompt frame's mask (working scale) from GrabCut seeded by the box and points
    (and ``seeds``: extra sure-foreground pixels, e.g. from :func:`motion_seeds`)."""
    import cv2

    h, w = rgb_u8.shape[:2]
    r = max(1, int(round(0.01 * min(h, w))))
    gc = np.full((h, w), cv2.GC_BGD, np.uint8)
    if prompt.box is not None:
        x0, y0, x1, y1 = prompt.box
        rect = (
            max(0, int(np.floor(x0 * scale))),
            max(0, int(np.floor(y0 * scale))),
            min(w, int(np.ceil(x1 * scale))),
            min(h, int(np.ceil(y1 * scale))),
        )
    else:  # points only: their bounding box, padded by 10 % of the short side, is the box
        pts = np.asarray(prompt.fg_points, np.float64) * scale
        pad = 0.1 * min(h, w)
        rect = (
            max(0, int(pts[:, 0].min() - pad)),
            max(0, int(pts[:, 1].min() - pad)),
            min(w, int(np.ceil(pts[:, 0].max() + pad)) + 1),
            min(h, int(np.ceil(pts[:, 1].max() + pad)) + 1),
        )
    if seeds is not None:
        x0, y0, x1, y1 = rect
        inbox = np.zeros_like(seeds)
        inbox[y0:y1, x0:x1] = True
        gc[seeds & inbox] = cv2.GC_FGD
    _stamp(gc, prompt.fg_points, cv2.GC_FGD, r, scale)
    bg_pts = np.zeros((h, w), bool)
    if prompt.bg_points:
        tmp = np.zeros((h, w), np.uint8)
        _stamp(tmp, prompt.bg_points, 1, r, scale)
        bg_pts = tmp > 0
    init_rect: Box | None = rect
    if (gc == cv2.GC_FGD).any() or bg_pts.any():
        # Rect initialisation overwrites the mask, so with points: build the rect labels
        # by hand and initialise from the mask instead.
        x0, y0, x1, y1 = rect
        lab = np.full((h, w), cv2.GC_BGD, np.uint8)
        lab[y0:y1, x0:x1] = cv2.GC_PR_FGD
        lab[gc == cv2.GC_FGD] = cv2.GC_FGD
        gc, init_rect = lab, None
    gc[bg_pts] = cv2.GC_BGD
    m = _grabcut(rgb_u8, gc, init_rect, iters)
    if m is None or not m.any():
        raise NoForeground(
            "GrabCut found no object inside the prompt box; draw the box tightly around the "
            "object or add a foreground point"
        )
    m = _clean(m, prompt, scale)
    if not m.any():
        raise NoForeground("the prompt's mask is empty after clean-up; check the box")
    return m


def _clean(m: np.ndarray, prompt: Prompt | None = None, scale: float = 1.0) -> np.ndarray:
    """Open, then keep the components of at least 10 % of the largest one. No closing and
    no hole filling: a gap that closes for a frame (two legs crossing) must open again."""
    radius = max(1, int(round(0.006 * min(m.shape))))
    out = keep_large_components(ndimage.binary_opening(m, disk(radius)), 0.1)
    if not out.any():
        out = largest_component(m)
    if prompt is not None and prompt.fg_points:
        # keep every component that holds a foreground point, not only the largest
        lab, _ = ndimage.label(m)
        for x, y in prompt.fg_points:
            yy = min(m.shape[0] - 1, int(round(y * scale)))
            xx = min(m.shape[1] - 1, int(round(x * scale)))
            if lab[yy, xx] > 0:
                out |= lab == lab[yy, xx]
    return out


def _fb_ok(flow_ts: np.ndarray, flow_st: np.ndarray, tol: float) -> np.ndarray:
    """Pixels of frame t whose flow to s comes back (forward-backward error <= tol px)."""
    import cv2

    h, w = flow_ts.shape[:2]
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    back = cv2.remap(
        flow_st,
        gx + flow_ts[..., 0],
        gy + flow_ts[..., 1],
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REPLICATE,
    )
    err = np.linalg.norm(flow_ts + back, axis=-1)
    return err <= tol


def colour_model(rgb_u8: np.ndarray, mask: np.ndarray) -> np.ndarray | None:
    """GrabCut's foreground colour model (GMM parameters [1, 65]) of ``mask`` on a frame."""
    import cv2

    cv2.setRNGSeed(0)
    gc = np.where(mask, cv2.GC_FGD, cv2.GC_BGD).astype(np.uint8)
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(  # type: ignore[call-overload]
            np.ascontiguousarray(rgb_u8[..., ::-1]), gc, None, bgd, fgd, 0, cv2.GC_INIT_WITH_MASK
        )
    except cv2.error:
        return None
    return fgd
