"""Foreground masks: from alpha, from a uniform background, or from a local matting model.

Uniform background: the background colour is the median of a thin band along the image
border; a pixel is foreground when its RGB distance from that colour exceeds a threshold
(``bg_threshold``, raised when the border itself is noisy). Morphological open/close, the
largest connected component and filling of small holes clean the result; GrabCut can
refine it. ``background_alpha`` then turns the hard mask into a soft alpha along the
boundary by difference keying (anti-aliased edges, video chroma bleeding).

Local matting models (``.pt2`` / TorchScript / ONNX, an optional sidecar layout JSON,
batched inference, never downloaded) live in :mod:`pipeline.stages.matting`;
``MattingModel`` is re-exported here.
"""

from __future__ import annotations

import logging

import numpy as np
from scipy import ndimage

from pipeline.stages.matting import MattingModel as MattingModel  # re-export
from pipeline.stages.pixels import as_float_rgb, check_rgb, disk

log = logging.getLogger(__name__)


def alpha_mask(img: np.ndarray) -> np.ndarray:
    """Alpha channel of an RGBA frame as float32 [H, W] in [0, 1]."""
    check_rgb("img", img)
    if img.shape[2] != 4:
        raise ValueError(f"img must have an alpha channel (4 channels), got {img.shape}")
    a = img[..., 3]
    return a.astype(np.float32) / 255.0 if a.dtype == np.uint8 else a.astype(np.float32)


def border_band(h: int, w: int, width: int) -> np.ndarray:
    """Boolean [H, W] mask of a band ``width`` pixels wide along the image border."""
    band = np.zeros((h, w), dtype=bool)
    band[:width] = band[-width:] = True
    band[:, :width] = band[:, -width:] = True
    return band


def estimate_background(img: np.ndarray, band_frac: float = 0.02) -> tuple[np.ndarray, float]:
    """(background RGB [3] in [0, 1], border noise level) from the border band's median."""
    check_rgb("img", img)
    rgb = as_float_rgb(img)
    h, w = rgb.shape[:2]
    band = border_band(h, w, max(2, int(round(band_frac * min(h, w)))))
    pix = rgb[band]
    bg = np.median(pix, axis=0)
    dist = np.linalg.norm(pix - bg, axis=1)
    noise = 1.4826 * float(np.median(dist))  # robust std of the border's distances
    return bg.astype(np.float32), noise


def largest_component(mask: np.ndarray) -> np.ndarray:
    lab, n = ndimage.label(mask)
    if n <= 1:
        return mask.astype(bool)
    sizes = ndimage.sum_labels(np.ones_like(lab), lab, index=np.arange(1, n + 1))
    return lab == (1 + int(np.argmax(sizes)))


def fill_small_holes(m: np.ndarray, max_frac: float = 0.02) -> np.ndarray:
    """Fill enclosed holes smaller than ``max_frac`` of the mask area (specks inside the
    object whose colour matches the background); larger holes (a ring's middle) stay."""
    holes = ndimage.binary_fill_holes(m) & ~m
    if not holes.any():
        return m
    lab, n = ndimage.label(holes)
    sizes = ndimage.sum_labels(np.ones_like(lab), lab, index=np.arange(1, n + 1))
    small = np.flatnonzero(sizes <= max_frac * m.sum()) + 1
    return m | np.isin(lab, small)


def clean_mask(raw: np.ndarray, radius: int, clear: np.ndarray | None = None) -> np.ndarray:
    """Open, close, keep the largest component, fill small holes.

    ``clear`` (optional, [H, W] bool) marks pixels that are certainly background (their
    colour is the background's): the closing does not add them, so a narrow gap between two
    parts (a split ring's tips 4 px apart, an arm beside a body) stays open instead of being
    bridged, which would weld the parts in the static mesh. Enclosed small holes are still
    filled (``fill_small_holes``)."""
    m = raw.astype(bool)
    if radius > 0:
        # Edge padding: an object cut by the frame keeps touching the border.
        st = disk(radius)
        pad = 2 * radius + 1
        mp = np.pad(m, pad, mode="edge")
        mp = ndimage.binary_opening(mp, structure=st)
        opened = mp
        mp = ndimage.binary_closing(mp, structure=st)
        if clear is not None:
            mp = opened | (mp & ~np.pad(np.asarray(clear, bool), pad, mode="edge"))
        m = mp[pad:-pad, pad:-pad]
    if not m.any():
        return m
    m = largest_component(m)
    return fill_small_holes(m)


def background_mask(
    img: np.ndarray,
    *,
    threshold: float = 0.1,
    background: np.ndarray | None = None,
    noise: float | None = None,
    grabcut: bool = False,
) -> np.ndarray:
    """Boolean [H, W] foreground mask of an object on a uniform background."""
    check_rgb("img", img)
    rgb = as_float_rgb(img)
    if background is None or noise is None:
        bg, nz = estimate_background(img)
        background = bg if background is None else background
        noise = nz if noise is None else noise
    thr = max(float(threshold), 5.0 * float(noise))
    dist = np.linalg.norm(rgb - np.asarray(background, np.float32), axis=-1)
    radius = max(1, int(round(0.006 * min(rgb.shape[:2]))))
    m = clean_mask(dist > thr, radius, clear=dist < 0.5 * thr)
    if grabcut and m.any():
        m = grabcut_refine(img, m)
    return m


def background_alpha(
    img: np.ndarray, mask: np.ndarray, background: np.ndarray, band: int = 2
) -> np.ndarray:
    """Soft alpha float32 [H, W] by difference keying along the mask's boundary.

    A boundary pixel p is taken as the mix ``a f + (1 - a) bg`` of the background and the
    nearest confidently-foreground colour f (the mask eroded by 2 px), so
    ``a = ((p - bg) . (f - bg)) / |f - bg|^2`` clipped to [0, 1]. Inside and outside a band
    of ``band`` px around the boundary the hard mask stays; where f is too close to the
    background colour to tell them apart the hard mask stays too. This recovers
    anti-aliased edges and removes the fringe of video chroma bleeding.
    """
    check_rgb("img", img)
    hard = np.asarray(mask, dtype=bool)
    if hard.shape != img.shape[:2]:
        raise ValueError(f"mask shape {hard.shape} does not match img {img.shape[:2]}")
    rgb = as_float_rgb(img)
    bg = np.asarray(background, dtype=np.float32)  # [3], or per pixel [H, W, 3]
    if bg.shape not in ((3,), (*hard.shape, 3)):
        raise ValueError(f"background must be [3] or [H, W, 3], got {bg.shape}")
    core = ndimage.binary_erosion(hard, disk(2), border_value=1)
    if not core.any():  # a very thin object: a 1 px erosion, or nothing to key against
        core = ndimage.binary_erosion(hard, disk(1), border_value=1)
        if not core.any():
            return hard.astype(np.float32)
    zone = ndimage.binary_dilation(hard, disk(band)) & ~core
    _, (iy, ix) = ndimage.distance_transform_edt(~core, return_indices=True)
    d = rgb[iy, ix] - bg
    n2 = np.einsum("ijk,ijk->ij", d, d)
    a = np.einsum("ijk,ijk->ij", rgb - bg, d) / np.maximum(n2, 1e-6)
    a = np.where(n2 < 0.01, hard, np.clip(a, 0.0, 1.0))
    return np.where(zone, a, hard).astype(np.float32)


def grabcut_refine(img: np.ndarray, mask: np.ndarray, iters: int = 4) -> np.ndarray:
    """Refine a rough mask with OpenCV GrabCut (band of +-1.5% of the size is uncertain),
    run at no more than 512 px for speed."""
    import cv2

    h, w = mask.shape
    s = min(1.0, 512.0 / max(h, w))
    small = cv2.resize(img[..., :3], (max(1, round(w * s)), max(1, round(h * s))))
    msmall = cv2.resize(mask.astype(np.uint8), small.shape[1::-1], interpolation=0) > 0
    r = max(1, int(round(0.015 * min(small.shape[:2]))))
    sure_fg = ndimage.binary_erosion(msmall, disk(r))
    maybe = ndimage.binary_dilation(msmall, disk(r))
    gc = np.full(msmall.shape, cv2.GC_BGD, np.uint8)
    gc[maybe] = cv2.GC_PR_BGD
    gc[msmall] = cv2.GC_PR_FGD
    gc[sure_fg] = cv2.GC_FGD
    cv2.setRNGSeed(0)  # GrabCut's k-means uses OpenCV's global RNG: keep masks reproducible
    bgd, fgd = np.zeros((1, 65), np.float64), np.zeros((1, 65), np.float64)
    bgr = np.ascontiguousarray(small[..., ::-1])
    if bgr.dtype != np.uint8:
        bgr = np.clip(bgr * 255, 0, 255).astype(np.uint8)
    try:
        cv2.grabCut(bgr, gc, None, bgd, fgd, iters, cv2.GC_INIT_WITH_MASK)  # type: ignore[call-overload]
    except cv2.error as exc:  # degenerate colour models: keep the rough mask
        log.warning("GrabCut failed (%s); keeping the colour-distance mask", exc)
        return mask
    out = (gc == cv2.GC_FGD) | (gc == cv2.GC_PR_FGD)
    out = cv2.resize(out.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST) > 0
    return clean_mask(out, 0) if out.any() else mask
