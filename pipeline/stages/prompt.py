"""Masks from a user prompt: a box (and optional foreground/background points) on one frame.

On the prompt frame the mask comes from OpenCV GrabCut initialised with the box (points are
hard labels). It is then **propagated** frame by frame, forwards and backwards, over the
sampled frames:

1. dense optical flow from the new frame to the previous one (DIS, ``pipeline.tracking``),
   with a forward-backward check, warps the previous mask into the new frame;
2. a trimap from the warped mask (sure foreground = warped and eroded where the flow is
   consistent, sure background = far outside it, a band in between that GrabCut decides)
   drives a per-frame GrabCut whose background colour model is learned on this frame (a
   moving background is re-learned) while the object's stays the prompt frame's;
3. a **consistency check** stops drift: a refinement that disagrees with the warped mask
   (IoU below ``min_iou``) or changes the area by more than ``max_area_change`` is not
   taken and the frame is reported as ``held``; the previous mask moved rigidly by its
   median flow is refined instead (or kept as it is).

With a clearly still camera the temporal background model (``bgmodel``) adds evidence:
sure object pixels, and certain background where the object moved off. With a moving
camera whose background the frame-to-frame homographies explain, the aligned model
(``bgalign``) adds background evidence (never sure object, certain where the flow fails:
the gap between two legs after they cross) and turns on the motion seeds of the prompt
frame (pixels moving against the fitted background motion).

Everything runs at a working scale (long side ``max_side`` px) and the masks are resized
back. Coordinates are source pixels, ``x`` right and ``y`` down; a box is
``(x0, y0, x1, y1)`` with exclusive ends.

The prompt itself and the key-frame mask (:class:`Prompt`, :func:`key_mask`,
:func:`motion_seeds`, :func:`colour_model`) live in :mod:`pipeline.stages.prompt_key` and
are re-exported here; this module propagates that mask over the other frames.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from pipeline.stages import bgalign, bgmodel
from pipeline.stages.errors import PromptOutsideFrame
from pipeline.stages.pixels import disk
from pipeline.stages.prompt_key import (
    Box,
    Point,
    Prompt,
    _clean,
    _fb_ok,
    _grabcut,
    colour_model,
    key_mask,
    motion_seeds,
)
from pipeline.tracking.flow import dense_flow, to_uint8

log = logging.getLogger(__name__)


@dataclass
class PromptResult:
    alphas: list[np.ndarray]  # float32 [H, W] per frame, 0/1
    held: list[int] = field(default_factory=list)  # frames whose refinement was rejected
    ious: list[float] = field(default_factory=list)  # refined vs warped, per frame (1 = key)
    evidence: str = "none"  # background evidence used: still | aligned | none
    motion_seeds: bool = False  # the prompt frame was seeded by motion


def check_prompt(prompt: Prompt, width: int, height: int, n_frames: int | None = None) -> None:
    """Raise :class:`PromptOutsideFrame` unless the prompt lies inside a W x H frame."""
    if prompt.box is not None:
        x0, y0, x1, y1 = prompt.box
        if not (x1 > x0 and y1 > y0):
            raise PromptOutsideFrame(f"box {prompt.box} is empty (need x1 > x0 and y1 > y0)")
        if x0 < 0 or y0 < 0 or x1 > width or y1 > height:
            raise PromptOutsideFrame(
                f"box {prompt.box} is outside the {width}x{height} frame "
                f"(x in [0, {width}], y in [0, {height}], ends exclusive)"
            )
        if (x1 - x0) < 4 or (y1 - y0) < 4:
            raise PromptOutsideFrame(f"box {prompt.box} is smaller than 4 px on a side")
    for kind, pts in (("foreground", prompt.fg_points), ("background", prompt.bg_points)):
        for x, y in pts:
            if not (0 <= x < width and 0 <= y < height):
                raise PromptOutsideFrame(
                    f"{kind} point ({x}, {y}) is outside the {width}x{height} frame"
                )
    if n_frames is not None and not 0 <= prompt.frame < n_frames:
        raise PromptOutsideFrame(
            f"prompt frame {prompt.frame} is not one of the {n_frames} sampled frames"
        )


def _warp(mask: np.ndarray, flow: np.ndarray) -> np.ndarray:
    """Sample ``mask`` (float, frame s) at ``x + flow`` (flow from frame t to s)."""
    import cv2

    h, w = mask.shape
    gx, gy = np.meshgrid(np.arange(w, dtype=np.float32), np.arange(h, dtype=np.float32))
    return cv2.remap(
        mask.astype(np.float32),
        gx + flow[..., 0],
        gy + flow[..., 1],
        interpolation=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0.0,
    )


def refine_frame(
    rgb_u8: np.ndarray,
    warped: np.ndarray,
    consistent: np.ndarray,
    band: int,
    iters: int = 3,
    fg_model: np.ndarray | None = None,
    extra_fg: np.ndarray | None = None,
    extra_bg: np.ndarray | None = None,
    not_sure: np.ndarray | None = None,
) -> np.ndarray | None:
    """GrabCut on one frame from the trimap of a warped mask (working scale); with
    ``fg_model`` the object's colour model is held at the prompt frame's; ``not_sure``
    pixels are never sure object (a moving camera's aligned background model)."""
    import cv2

    hard = warped > 0.5
    if not hard.any():
        return None
    sure_fg = ndimage.binary_erosion(hard, disk(band)) & consistent & (warped > 0.9)
    if not_sure is not None:
        sure_fg &= ~not_sure
    near = ndimage.binary_dilation(hard, disk(2 * band))
    gc = np.full(hard.shape, cv2.GC_BGD, np.uint8)
    gc[near] = cv2.GC_PR_BGD
    # Warped-in pixels whose flow fails the forward-backward check are mostly disoccluded
    # background (the object moved off them): GrabCut decides them with a background prior.
    gc[hard & consistent] = cv2.GC_PR_FGD
    gc[sure_fg] = cv2.GC_FGD
    if extra_bg is not None:  # still camera: what the background model calls background
        gc[extra_bg & hard & ~sure_fg] = cv2.GC_PR_BGD
        gc[extra_bg & ~consistent] = cv2.GC_BGD  # disoccluded background: certain
    if extra_fg is not None:  # still-camera evidence, within reach of the warped mask
        gc[extra_fg & near] = cv2.GC_FGD
    if fg_model is None:
        m = _grabcut(rgb_u8, gc, None, iters)
    else:
        m = _grabcut_anchored(rgb_u8, gc, fg_model, iters)
    if m is None or not m.any():
        return None
    return _clean(m)


def _grabcut_anchored(
    rgb_u8: np.ndarray, gc: np.ndarray, fg_model: np.ndarray, iters: int
) -> np.ndarray | None:
    """GrabCut whose background model is learned on this frame while the foreground model
    stays the prompt frame's: pixels the mask took in earlier frames cannot teach the
    object model background colours (the drift loop of plain per-frame GrabCut)."""
    import cv2

    cv2.setRNGSeed(0)
    bgr = np.ascontiguousarray(rgb_u8[..., ::-1])
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    try:
        cv2.grabCut(bgr, gc, None, bgd, fgd, 0, cv2.GC_INIT_WITH_MASK)  # type: ignore[call-overload]
        for _ in range(max(iters, 1)):
            fgd = fg_model.copy()
            cv2.grabCut(bgr, gc, None, bgd, fgd, 1, cv2.GC_EVAL_FREEZE_MODEL)  # type: ignore[call-overload]
            bg_only = np.where(
                (gc == cv2.GC_BGD) | (gc == cv2.GC_PR_BGD), gc, cv2.GC_PR_FGD
            ).astype(np.uint8)
            tmp_f = np.zeros((1, 65), np.float64)
            bgd = np.zeros((1, 65), np.float64)
            cv2.grabCut(bgr, bg_only, None, bgd, tmp_f, 0, cv2.GC_INIT_WITH_MASK)  # type: ignore[call-overload]
    except cv2.error as exc:
        log.debug("anchored GrabCut failed: %s", exc)
        return None
    return (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)


def still_evidence(frames: Sequence[np.ndarray], still_px: float) -> list[np.ndarray] | None:
    """Sure-object pixels per frame from the temporal background model, when the camera is
    still and the scene mostly still (``bgmodel.clearly_still``) and there are >= 3 frames; else
    None. Eroded by 2 px they are hard labels for GrabCut, and within reach of the
    propagated mask they are added to it: its misses (an object that covers a pixel in most
    frames) stay GrabCut's to decide, its hits keep object parts coloured like the
    background (a green leg on grass)."""
    if len(frames) < 3 or not bgmodel.clearly_still(bgmodel.camera_motion(frames), still_px):
        return None
    alphas = bgmodel.background_model_masks(frames, soft=False)
    return [a > 0.5 for a in alphas]


def _with_evidence(mask: np.ndarray, evidence: np.ndarray) -> np.ndarray:
    """``mask`` plus the background model's object pixels that touch it (its components
    that overlap the mask dilated by 2 px; unconnected changes elsewhere stay out)."""
    if not mask.any():
        return mask
    near = ndimage.binary_dilation(mask, disk(2))
    lab, n = ndimage.label(evidence)
    if n == 0:
        return mask
    hit = np.unique(lab[near & (lab > 0)])
    return mask | np.isin(lab, hit[hit > 0])


def _accept(
    refined: np.ndarray | None, ref: np.ndarray, area: int, min_iou: float, max_change: float
) -> bool:
    """The consistency check: close to the propagated mask and of a similar area."""
    if refined is None or not refined.any():
        return False
    change = abs(int(refined.sum()) - area) / max(area, 1)
    return _iou(refined, ref) >= min_iou and change <= max_change


def _shift(prev: np.ndarray, flow_st: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """``prev`` (frame s) translated by the median flow s -> t over its consistent pixels."""
    import cv2

    sel = prev & ok
    if sel.sum() < 10:
        sel = prev
    if not sel.any():
        return prev
    dx, dy = (float(np.median(flow_st[..., i][sel])) for i in (0, 1))
    h, w = prev.shape
    m = np.float32([[1, 0, dx], [0, 1, dy]])
    out = cv2.warpAffine(prev.astype(np.uint8), m, (w, h), flags=cv2.INTER_NEAREST)
    return out > 0


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    u = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / u) if u else 1.0


def prompt_masks(
    frames: Sequence[np.ndarray],
    box: Box | None = None,
    frame: int = 0,
    fg_points: Sequence[Point] = (),
    bg_points: Sequence[Point] = (),
    **options,
) -> list[np.ndarray]:
    """Per-frame float32 alphas [H, W] for ``frames`` from a prompt on ``frames[frame]``;
    ``options`` are :func:`propagate_prompt`'s keywords."""
    prompt = Prompt(box, tuple(map(tuple, fg_points)), tuple(map(tuple, bg_points)), frame)  # type: ignore[arg-type]
    return propagate_prompt(frames, prompt, **options).alphas


def propagate_prompt(
    frames: Sequence[np.ndarray],
    prompt: Prompt,
    *,
    max_side: int = 480,
    min_iou: float = 0.75,
    max_area_change: float = 0.35,
    motion: bool | None = None,
    anchor: bool = True,
    background: bool = True,
    still_px: float = bgmodel.STILL_THRESHOLD_PX,
    progress=None,
) -> PromptResult:
    """Key-frame GrabCut + flow propagation with per-frame refinement; see the module doc.
    ``motion``: motion seeds on the prompt frame; None: where the aligned background
    model holds there (``background`` on and a moving camera)."""
    import cv2

    if not frames:
        raise ValueError("no frames")
    h, w = frames[0].shape[:2]
    if any(f.shape[:2] != (h, w) for f in frames):
        raise ValueError("all frames must have one size")
    check_prompt(prompt, w, h, len(frames))
    s = min(1.0, max_side / max(h, w))
    size = (max(1, round(w * s)), max(1, round(h * s)))
    small = [
        cv2.resize(to_uint8(f[..., :3]), size, interpolation=cv2.INTER_AREA)
        if s < 1
        else to_uint8(f[..., :3])
        for f in frames
    ]
    k = prompt.frame
    masks: list[np.ndarray | None] = [None] * len(frames)
    evidence = still_evidence(small, still_px) if background else None
    moving = bgalign.aligned_background_masks(small) if background and evidence is None else None
    if motion is None:
        motion = moving is not None and moving.holds(k)
    seeds = None
    if motion and prompt.box is not None and len(frames) > 1:
        x0, y0, x1, y1 = prompt.box
        rect = (int(x0 * s), int(y0 * s), int(np.ceil(x1 * s)), int(np.ceil(y1 * s)))
        seeds = motion_seeds(small[k], small[k + 1 if k + 1 < len(frames) else k - 1], rect)
    if evidence is not None:
        sure = [ndimage.binary_erosion(e, disk(2)) for e in evidence]
        seeds = sure[k] if seeds is None else seeds | sure[k]
    masks[k] = key_mask(small[k], prompt, s, seeds=seeds)
    if evidence is not None:
        masks[k] = _with_evidence(masks[k], evidence[k])
    fg_model = colour_model(small[k], masks[k]) if anchor else None
    ious = [1.0] * len(frames)
    held: list[int] = []
    done = 1
    for order in (range(k + 1, len(frames)), range(k - 1, -1, -1)):
        for t in order:
            src = t - 1 if t > k else t + 1
            prev = masks[src]
            assert prev is not None
            flow_ts = dense_flow(small[t], small[src], "dis_medium")
            flow_st = dense_flow(small[src], small[t], "dis_medium")
            warped = _warp(prev.astype(np.float32), flow_ts)
            consistent = _fb_ok(flow_ts, flow_st, tol=1.0)
            hard = warped > 0.5
            area = max(int(prev.sum()), 1)
            band = max(2, int(round(0.04 * np.sqrt(area))))
            extra = sure[t] if evidence is not None else None
            not_obj = None if evidence is None else ~ndimage.binary_dilation(evidence[t], disk(2))
            if moving is not None:
                not_obj = moving.background[t]
            refined = refine_frame(
                small[t], warped, consistent, band, fg_model=fg_model, extra_fg=extra,
                extra_bg=not_obj, not_sure=None if moving is None else not_obj,
            )  # fmt: skip
            iou = _iou(refined, hard) if refined is not None else 0.0
            ious[t] = iou
            if _accept(refined, hard, area, min_iou, max_area_change):
                masks[t] = refined
            else:
                # The dense flow broke (fast camera, motion blur, a cut): move the previous
                # mask rigidly by the median flow of its consistent pixels and refine that;
                # if that fails too, hold the moved mask rather than the broken warp.
                held.append(t)
                moved = _shift(prev, flow_st, _fb_ok(flow_st, flow_ts, tol=1.0))
                again = refine_frame(
                    small[t], moved.astype(np.float32), np.ones_like(moved), band,
                    fg_model=fg_model, extra_fg=extra, extra_bg=not_obj,
                    not_sure=None if moving is None else not_obj,
                )  # fmt: skip
                if _accept(again, moved, area, min_iou, max_area_change):
                    masks[t] = again
                else:
                    masks[t] = moved if moved.any() else prev
            if evidence is not None:
                masks[t] = _with_evidence(masks[t], evidence[t])
            done += 1
            if progress is not None:
                progress(done, len(frames))
    out = []
    for m in masks:
        assert m is not None
        a = m.astype(np.float32)
        if s < 1:
            a = cv2.resize(a, (w, h), interpolation=cv2.INTER_LINEAR)
            a = (a > 0.5).astype(np.float32)
        out.append(a)
    if held:
        log.info("prompt propagation rejected the refinement on frames %s", sorted(held))
    used = "still" if evidence is not None else "aligned" if moving is not None else "none"
    return PromptResult(out, sorted(held), ious, used, bool(motion))
