"""Small pixel helpers shared by the mask modules (masks, matting, bgmodel, prompt)."""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy import ndimage


def check_rgb(name: str, img: Any) -> None:
    """Raise ``ValueError`` unless ``img`` is an [H, W, 3|4] uint8 or float array."""
    if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] not in (3, 4):
        shape = getattr(img, "shape", type(img).__name__)
        raise ValueError(f"{name} must be an [H, W, 3|4] array, got {shape}")
    if img.dtype != np.uint8 and not np.issubdtype(img.dtype, np.floating):
        raise ValueError(f"{name} must be uint8 or float in [0, 1], got {img.dtype}")


def as_float_rgb(img: np.ndarray) -> np.ndarray:
    """The RGB channels as float32 in [0, 1] (uint8 is divided by 255)."""
    rgb = img[..., :3]
    return rgb.astype(np.float32) / 255.0 if rgb.dtype == np.uint8 else rgb.astype(np.float32)


def disk(r: int) -> np.ndarray:
    """Boolean disc structuring element of radius ``r`` ([2r+1, 2r+1])."""
    y, x = np.mgrid[-r : r + 1, -r : r + 1]
    return x * x + y * y <= r * r + r


def keep_large_components(m: np.ndarray, frac: float) -> np.ndarray:
    """``m`` without its connected components smaller than ``frac`` of the largest one."""
    lab, n = ndimage.label(m)
    if n <= 1:
        return m.astype(bool)
    sizes = ndimage.sum_labels(np.ones_like(lab), lab, index=np.arange(1, n + 1))
    return np.isin(lab, np.flatnonzero(sizes >= frac * sizes.max()) + 1)
