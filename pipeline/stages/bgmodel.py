"""Background model for a static camera: temporal median background and change masks.

A camera that does not move sees the same background in every frame, except where the
object covers it; with an object that moves across the frame the per-pixel temporal median
of the sampled frames is that background, whatever its texture (the uniform-border model of
``masks`` needs a plain backdrop).

- ``camera_motion``: is the camera still? The median per-pixel magnitude of the DIS optical
  flow (OpenCV MEDIUM preset) between consecutive frames, measured on grey frames resized
  so the short side is 256 px, and the median of that over the pairs. An object covering
  less than half of the frame leaves the median pixel on the background, so the number is
  the background's motion. Pixels that are flat (no texture) and unchanged in both frames
  count as 0: there DIS returns noise (0.2-1 px on a plain wall under sensor noise of
  2-8/255), and no motion is needed to explain them. ``STILL_THRESHOLD_PX`` separates still
  from moving cameras; the measurements it comes from are in its comment.
- ``temporal_background``: per-pixel median over the frames and a robust per-pixel noise
  (1.4826 x the median absolute deviation, root mean square over the channels, floored);
  frames can be excluded per pixel (where the object was found).
- ``background_model_masks``: the colour distance of each frame to the background,
  normalised by ``max(sqrt(3) x noise, DIST_FLOOR)``; hysteresis (pixels above ``high``
  seed, pixels above ``low`` connected to a seed are kept); ``masks.clean_mask`` (open,
  close, largest component, small holes filled); optional GrabCut (``masks.grabcut_refine``)
  and soft edges by per-pixel difference keying. Without a given background, two passes:
  the second median leaves out, per pixel, the frames where the first pass found the
  object, so pixels that the object covers in more than half of the frames (a slow or
  wide object) still get their background from the frames that show it.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from pipeline.stages import masks as masks_mod
from pipeline.stages.pixels import as_float_rgb, disk

FLOW_SHORT_SIDE = 256
# Measured (``bench/masks.py --motion``; 16 frames; px at short side 256): composites of
# bend/limb/twist/turn/swing (about a tenth of the frame, moving 7-10 px per frame) over a
# still frame of each packaged clip with sensor noise 2/255: 0.000-0.017 (0.059 at noise
# 8/255); the same over the moving clips: carphone_pristine 0.59-0.74 (the camera is fixed
# in the car, but the person and the view through the windows move: 40-66 % of the pixels
# per pair), bigbuckbunny 1.01-1.03 and bikes 14.5-15.3 (panning cameras). The raw clips,
# 16 frames sampled over their length: carphone_pristine 0.000 (about half of its pixels
# move, so it sits on the edge), bigbuckbunny 1.00, bikes 24.9; their first 16 consecutive
# frames: 0.000, 0.07, 0.000 (bikes opens on a still shot of a wall). 0.3 px is 5x above
# the noisiest still clip and 2x below the least moving one.
STILL_THRESHOLD_PX = 0.3
CHANGE_LEVELS = 3.0  # grey levels (after a 1 px gaussian blur) that count as a change
TEXTURE_EIG = 1e-4  # min eigenvalue (cv2.cornerMinEigenVal, block 5) that counts as texture
NOISE_FLOOR = 1.0 / 255.0  # per-channel std floor of the per-pixel noise
DIST_FLOOR = 0.04  # floor of the colour-distance scale (RGB distance, [0, 1] units)
LOW, HIGH = 1.5, 3.0  # hysteresis thresholds in units of the scale


# Share of pixels that may move for a clip to count as a still scene for the background
# model: static composites (an object a tenth of the frame) measure 0.13-0.17; carphone,
# whose camera sits in a car while the person and the windows move, 0.49.
MAX_MOVING_FRAC = 0.35


@dataclass(frozen=True)
class CameraMotion:
    """``median_px``: median over consecutive frame pairs of the median per-pixel flow
    magnitude, in px of the frame resized to short side 256; ``still``: ``median_px`` below
    ``threshold_px``; ``per_pair_px``: the per-pair medians; ``span_px``: the same median
    between the first and the last frame (the drift over the clip; informative only);
    ``moving_frac``: median over the pairs of the fraction of pixels whose flow is at least
    ``threshold_px`` (the object, and whatever else moves)."""

    median_px: float
    still: bool
    threshold_px: float
    per_pair_px: tuple[float, ...] = ()
    span_px: float = 0.0
    moving_frac: float = 0.0


def _check_frames(frames: Sequence[np.ndarray], min_frames: int, what: str) -> list[np.ndarray]:
    if frames is None or isinstance(frames, np.ndarray) and frames.ndim != 4:
        raise ValueError(f"frames must be a sequence of [H, W, 3] images, got {type(frames)}")
    frames = list(frames)
    if not frames:
        raise ValueError("no frames given")
    if len(frames) < min_frames:
        raise ValueError(f"{what} needs at least {min_frames} frames, got {len(frames)}")
    shape = None
    for i, f in enumerate(frames):
        if not isinstance(f, np.ndarray) or f.ndim != 3 or f.shape[2] not in (3, 4):
            got = getattr(f, "shape", type(f).__name__)
            raise ValueError(f"frame {i} must be an [H, W, 3|4] array, got {got}")
        if shape is None:
            shape = f.shape[:2]
        elif f.shape[:2] != shape:
            raise ValueError(f"frame {i} is {f.shape[:2]}, frame 0 is {shape}: sizes must match")
    return frames


def _small_gray(f: np.ndarray, short: int) -> np.ndarray:
    import cv2

    rgb = f[..., :3]
    if rgb.dtype != np.uint8:
        rgb = np.clip(np.rint(rgb.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)
    g = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    h, w = g.shape
    s = short / min(h, w)
    size = (max(1, round(w * s)), max(1, round(h * s)))
    interp = cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR
    return cv2.resize(g, size, interpolation=interp)


def _observable_flow(dis, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Per-pixel flow magnitude from ``a`` to ``b`` (grey uint8), 0 where the pixel is flat
    and unchanged (no texture in either frame and no grey change above ``CHANGE_LEVELS``):
    there the flow is unobservable noise and no motion is needed to explain the frames."""
    import cv2

    flow = dis.calc(a, b, None)
    mag = np.hypot(flow[..., 0], flow[..., 1])
    ab, bb = (cv2.GaussianBlur(x, (0, 0), 1.0) for x in (a, b))
    changed = np.abs(bb.astype(np.float32) - ab.astype(np.float32)) > CHANGE_LEVELS
    tex = np.maximum(cv2.cornerMinEigenVal(ab, 5), cv2.cornerMinEigenVal(bb, 5)) > TEXTURE_EIG
    return np.where(changed | tex, mag, 0.0)


def camera_motion(
    frames: Sequence[np.ndarray], *, threshold_px: float = STILL_THRESHOLD_PX
) -> CameraMotion:
    """How much the background moves between consecutive frames; see the module docstring."""
    import cv2

    frames = _check_frames(frames, 2, "camera_motion")
    if not threshold_px > 0:
        raise ValueError(f"threshold_px must be positive, got {threshold_px!r}")
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    grey = [_small_gray(f, FLOW_SHORT_SIDE) for f in frames]
    mags = [_observable_flow(dis, a, b) for a, b in zip(grey, grey[1:])]
    per_pair = [float(np.median(m)) for m in mags]
    frac = float(np.median([(m >= threshold_px).mean() for m in mags]))
    med = float(np.median(per_pair))
    span = float(np.median(_observable_flow(dis, grey[0], grey[-1])))
    return CameraMotion(
        median_px=round(med, 4),
        still=med < threshold_px,
        threshold_px=float(threshold_px),
        per_pair_px=tuple(round(p, 4) for p in per_pair),
        span_px=round(span, 4),
        moving_frac=round(frac, 4),
    )


def temporal_background(
    frames: Sequence[np.ndarray],
    *,
    exclude: Sequence[np.ndarray] | None = None,
    noise_floor: float = NOISE_FLOOR,
) -> tuple[np.ndarray, np.ndarray]:
    """(background float32 [H, W, 3] in [0, 1], noise float32 [H, W]).

    The background is the per-pixel median over the frames, the noise 1.4826 x the median
    absolute deviation from it (per channel, root mean square over the channels, at least
    ``noise_floor``): the per-channel std of a still pixel. ``exclude`` (one boolean
    [H, W] per frame) leaves frames out per pixel; where at least 3 frames (or, failing
    that, half of them) remain after it, only those count, elsewhere all do.
    """
    frames = _check_frames(frames, 3, "a temporal median")
    stack = np.stack([as_float_rgb(f) for f in frames])  # [T, H, W, 3]
    t = stack.shape[0]
    if exclude is not None:
        ex = np.stack([np.asarray(e, bool) for e in exclude]) if len(exclude) else None
        if ex is None or ex.shape != stack.shape[:3]:
            got = None if ex is None else ex.shape
            raise ValueError(f"exclude must be {t} masks of {stack.shape[1:3]}, got {got}")
        keep = ~ex
        enough = keep.sum(0) >= min(3, (t + 1) // 2)
        keep |= ~enough[None]
        return masked_median(stack, keep, noise_floor)
    bg = np.median(stack, axis=0)
    mad = np.median(np.abs(stack - bg[None]), axis=0)
    return bg.astype(np.float32), _noise(mad, noise_floor)


def _noise(mad: np.ndarray, noise_floor: float) -> np.ndarray:
    """Per-pixel std from the per-channel MAD [..., 3]: 1.4826 x MAD, RMS over channels."""
    noise = np.sqrt(np.mean((1.4826 * mad) ** 2, axis=-1))
    return np.maximum(noise, float(noise_floor)).astype(np.float32)


def masked_median(
    stack: np.ndarray, keep: np.ndarray, noise_floor: float = NOISE_FLOOR
) -> tuple[np.ndarray, np.ndarray]:
    """(median float32 [H, W, 3], noise float32 [H, W]) over the samples of ``stack``
    [N, H, W, 3] that ``keep`` [N, H, W] marks; a pixel with none kept gets 0 and the
    noise floor (callers count their samples)."""
    data = np.where(keep[..., None], stack, np.nan)
    with warnings.catch_warnings():  # all-NaN pixels stay NaN -> 0
        warnings.simplefilter("ignore", RuntimeWarning)
        bg = np.nanmedian(data, axis=0)
        mad = np.nanmedian(np.abs(data - bg[None]), axis=0)
    return np.nan_to_num(bg).astype(np.float32), _noise(np.nan_to_num(mad), noise_floor)


def difference_score(
    frame: np.ndarray, bg: np.ndarray, noise: np.ndarray, dist_floor: float = DIST_FLOOR
) -> np.ndarray:
    """RGB distance to the background over ``max(sqrt(3) noise, dist_floor)``, [H, W]."""
    d = np.linalg.norm(as_float_rgb(frame) - bg, axis=-1)
    return d / np.maximum(np.sqrt(3.0) * noise, float(dist_floor))


def hysteresis(score: np.ndarray, low: float, high: float) -> np.ndarray:
    """Pixels above ``low`` 8-connected to a pixel above ``high``."""
    cand = score > low
    lab, n = ndimage.label(cand, structure=np.ones((3, 3), bool))
    if n == 0:
        return cand
    seeded = np.zeros(n + 1, bool)
    seeded[np.unique(lab[score > high])] = True
    seeded[0] = False
    return seeded[lab]


def pixel_background_alpha(
    img: np.ndarray, mask: np.ndarray, bg: np.ndarray, band: int = 2
) -> np.ndarray:
    """Soft alpha float32 [H, W] along the boundary of ``mask`` by difference keying against
    a per-pixel background ``bg`` [H, W, 3]: a boundary pixel p is the mix
    ``a f + (1 - a) bg(p)`` of its background and the nearest confidently-foreground colour
    f (the mask eroded by 2 px), ``a = ((p - bg) . (f - bg)) / |f - bg|^2`` clipped to
    [0, 1], in a band of ``band`` px around the boundary; elsewhere, and where f is too
    close to the background to tell, the hard mask stays (``masks.background_alpha`` with a
    per-pixel background)."""
    return masks_mod.background_alpha(img, mask, bg, band=band)


def _frame_masks(frames, bg, noise, low, high, floor, radius) -> list[np.ndarray]:
    return [
        masks_mod.clean_mask(hysteresis(difference_score(f, bg, noise, floor), low, high), radius)
        for f in frames
    ]


def background_model_masks(
    frames: Sequence[np.ndarray],
    *,
    bg: np.ndarray | None = None,
    noise: np.ndarray | None = None,
    low: float = LOW,
    high: float = HIGH,
    floor: float = DIST_FLOOR,
    grabcut: bool = False,
    soft: bool = True,
    passes: int = 2,
) -> list[np.ndarray]:
    """Foreground alpha float32 [H, W] per frame from a static camera's background model.

    ``bg`` / ``noise`` default to ``temporal_background(frames)`` (``passes`` = 2: a second
    median without the frames where the first pass found the object at each pixel, the
    first-pass masks dilated by 2 px); ``low`` / ``high``: hysteresis thresholds on the
    normalised distance; ``floor``: the least distance scale; ``grabcut``: refine each
    mask with GrabCut; ``soft``: soft alpha along the boundary (``pixel_background_alpha``),
    else the hard mask as 0 / 1.

    Measured on static composites (``bench/masks.py``, 5 scenes x 3 real backgrounds, mean
    IoU of alpha > 0.5): 0.991 (0.983 the worst clip) as set; one pass 0.988 (0.969: swing,
    whose legs cover some pixels in 10 of 16 frames); GrabCut 0.990 at 2.5x the time, so it
    is off by default; hard masks instead of soft edges lose up to 0.02 (bikes' plain wall).
    """
    frames = _check_frames(frames, 1 if bg is not None else 3, "background_model_masks")
    h, w = frames[0].shape[:2]
    radius = max(1, int(round(0.006 * min(h, w))))  # as masks.background_mask
    if not 0 < low <= high:
        raise ValueError(f"need 0 < low <= high, got low={low!r}, high={high!r}")
    if passes not in (1, 2):
        raise ValueError(f"passes must be 1 or 2, got {passes!r}")
    if bg is None:
        if noise is not None:
            raise ValueError("noise is given without bg; give both or neither")
        bg, noise = temporal_background(frames)
        if passes == 2:
            first = _frame_masks(frames, bg, noise, low, high, floor, radius)
            grown = [ndimage.binary_dilation(m, disk(2)) for m in first]
            bg, noise = temporal_background(frames, exclude=grown)
    else:
        bg = np.asarray(bg, np.float32)
        if bg.shape != (h, w, 3):
            raise ValueError(f"bg must be [{h}, {w}, 3] like the frames, got {bg.shape}")
        if noise is None:
            noise = np.full((h, w), NOISE_FLOOR, np.float32)
        noise = np.asarray(noise, np.float32)
        if noise.shape != (h, w):
            raise ValueError(f"noise must be [{h}, {w}] like the frames, got {noise.shape}")
    out = []
    for f, m in zip(frames, _frame_masks(frames, bg, noise, low, high, floor, radius)):
        if grabcut and m.any():
            rgb = f[..., :3]
            if rgb.dtype != np.uint8:
                rgb = np.clip(np.rint(rgb.astype(np.float32) * 255.0), 0, 255).astype(np.uint8)
            m = masks_mod.grabcut_refine(np.ascontiguousarray(rgb), m)
        out.append(pixel_background_alpha(f, m, bg) if soft and m.any() else m.astype(np.float32))
    return out


def clearly_still(motion: CameraMotion, still_px: float = STILL_THRESHOLD_PX) -> bool:
    """A still camera *and* a mostly still scene: what a temporal median needs."""
    return motion.median_px < still_px and motion.moving_frac < MAX_MOVING_FRAC
