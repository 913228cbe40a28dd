"""Dense optical flow between two frames with OpenCV (opencv-contrib ``cv2.optflow``).

``dense_flow(a, b, method)`` returns the flow field F with ``a(x) ≈ b(x + F(x))`` in pixels
([H, W, 2], x then y), for one of:

- ``dis``: Dense Inverse Search (Kroeger et al. 2016), OpenCV's ``DISOpticalFlow`` on the
  grey image with our finer settings (patch 8, stride 3, variational refinement); it takes
  an initial flow, which the tracker uses to match a frame directly against the reference;
- ``dis_medium``: ``DISOpticalFlow`` with OpenCV's MEDIUM preset (the baseline);
- ``rlof``: dense Robust Local Optical Flow (``cv2.optflow.calcOpticalFlowDenseRLOF``, colour);
- ``deepflow``: DeepFlow (``cv2.optflow.createOptFlow_DeepFlow``, grey; slow);
- ``farneback``: polynomial-expansion flow (``cv2.calcOpticalFlowFarneback``, grey).

The single-channel methods see ``flow_image(rgb, image)``: grey, the normalised chroma, or a
:class:`ChromaMap` (the chroma on the first principal axis of a video's own chromaticity,
stretched to its range: ``fit_chroma_map``). Inputs are float RGB in [0, 1] or uint8 RGB,
[H, W, 3]. ``docs/tracks.md`` has the measured
accuracy of each on the synthetic scenes (``bench/tracks.py``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, get_args

import numpy as np

from pipeline.tracking.errors import TrackingError

FlowMethod = Literal["dis", "dis_medium", "rlof", "deepflow", "farneback"]
FLOW_METHODS: tuple[str, ...] = get_args(FlowMethod)


def to_uint8(rgb: np.ndarray) -> np.ndarray:
    """Float [0, 1] or uint8 RGB [H, W, 3] -> contiguous uint8 RGB."""
    if rgb.dtype == np.uint8:
        return np.ascontiguousarray(rgb)
    return np.ascontiguousarray(np.clip(np.rint(rgb * 255.0), 0, 255).astype(np.uint8))


FlowImage = Literal["chroma", "gray", "auto", "chroma_pca"]
FLOW_IMAGES: tuple[str, ...] = get_args(FlowImage)


def to_gray(rgb: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.cvtColor(to_uint8(rgb), cv2.COLOR_RGB2GRAY)


def _opponent(rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The two opponent axes of normalised chromaticity (r − g, (r + g − 2b) / 1.7)."""
    f = rgb.astype(np.float32) / (255.0 if rgb.dtype == np.uint8 else 1.0)
    c = f / (f.sum(-1, keepdims=True) + 1e-3)
    return c[..., 0] - c[..., 1], (c[..., 0] + c[..., 1] - 2.0 * c[..., 2]) / 1.7


def to_chroma(rgb: np.ndarray) -> np.ndarray:
    """One 8-bit channel of normalised chromaticity (r, g, b) / (r + g + b): a multiplicative
    change of brightness (shading under a light that does not move with the surface, a
    shadow, exposure) leaves it unchanged, so texture and not shading drives the flow.
    Two opponent axes (r − g and r + g − 2b, both in chromaticity) are summed; white and
    grey map to 128. Saturated colours clip at 0 or 255 (22–33 % of the textured synthetic
    objects' pixels): ``ChromaMap`` does not."""
    a, b = _opponent(rgb)
    return np.clip(128.0 + 255.0 * (a + b), 0, 255).astype(np.uint8)


@dataclass(frozen=True)
class ChromaMap:
    """One video's chroma channel: the opponent chromaticity (``_opponent``) projected on
    ``axis`` and mapped from [lo, hi] to [8, 247] (fitted by ``fit_chroma_map``)."""

    axis: tuple[float, float]
    lo: float
    hi: float

    def apply(self, rgb: np.ndarray) -> np.ndarray:
        a, b = _opponent(rgb)
        proj = a * self.axis[0] + b * self.axis[1]
        out = 8.0 + 239.0 * (proj - self.lo) / (self.hi - self.lo)
        return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def fit_chroma_map(rgb: np.ndarray, masks: np.ndarray, quantile: float = 0.005) -> ChromaMap:
    """The chroma map of a video (``rgb`` [T, H, W, 3], ``masks`` [T, H, W]): the first
    principal axis of the object's opponent chromaticity over all frames (the direction in
    which its colours vary most), stretched so the ``quantile`` / 1 − ``quantile`` of the
    projection land at 8 / 247; one map for all frames, so a colour keeps its level."""
    inside = np.asarray(masks) > 0.5
    if inside.sum() < 16:
        raise TrackingError("the masks hold fewer than 16 object pixels: no chroma to fit")
    a, b = _opponent(np.asarray(rgb))
    x = np.stack([a[inside], b[inside]], 1).astype(np.float64)
    xc = x - x.mean(0)
    axis = np.linalg.eigh(xc.T @ xc)[1][:, -1]
    axis = axis if axis.sum() >= 0 else -axis  # a fixed sign: the same video, the same map
    proj = x @ axis
    lo, hi = np.quantile(proj, [quantile, 1.0 - quantile])
    if not hi - lo > 1e-6:
        hi = lo + 1e-6
    return ChromaMap((float(axis[0]), float(axis[1])), float(lo), float(hi))


def choose_image(rgb: np.ndarray, mask: np.ndarray) -> str:
    """``auto``: chroma where the object's chromaticity has texture (std inside the mask at
    least half that of its grey levels, in 8-bit units), else grey (a grey or uniformly
    coloured object has no chroma texture to track)."""
    inside = mask > 0.5
    if inside.sum() < 16:
        return "gray"
    sc = float(to_chroma(rgb)[inside].std())
    sg = float(to_gray(rgb)[inside].std())
    return "chroma" if sc >= 0.5 * sg and sc >= 4.0 else "gray"


def flow_image(rgb: np.ndarray, image: str | ChromaMap) -> np.ndarray:
    """The single 8-bit channel the flow methods see."""
    if isinstance(image, ChromaMap):
        return image.apply(rgb)
    if image == "chroma":
        return to_chroma(rgb)
    if image == "gray":
        return to_gray(rgb)
    raise TrackingError(f"image must be 'chroma' or 'gray' here, got {image!r}")


def fill_background(rgb: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``rgb`` [H, W, 3] with every background pixel (``mask`` <= 0.5) given the colour of
    its nearest foreground pixel (exact Euclidean distance transform); ``rgb`` itself when
    the frame has no foreground or no background."""
    from scipy.ndimage import distance_transform_edt

    fg = np.asarray(mask) > 0.5
    if not fg.any() or fg.all():
        return rgb
    iy, ix = distance_transform_edt(~fg, return_distances=False, return_indices=True)
    return rgb[iy, ix]


def _dis(preset: str):
    import cv2

    if preset == "medium":
        return cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    d = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    d.setPatchSize(8)
    d.setPatchStride(3)
    d.setFinestScale(0)
    d.setGradientDescentIterations(25)
    d.setVariationalRefinementIterations(10)
    d.setUseMeanNormalization(True)
    d.setUseSpatialPropagation(True)
    return d


def dense_flow(
    a: np.ndarray,
    b: np.ndarray,
    method: FlowMethod = "dis",
    init: np.ndarray | None = None,
    image: str | ChromaMap = "gray",
) -> np.ndarray:
    """Flow from frame ``a`` to frame ``b`` (float32 [H, W, 2]); ``init`` is an initial flow
    (used by ``dis`` only; the other methods ignore it); ``image``: ``gray``, ``chroma`` or a
    ``ChromaMap`` (the channel the single-channel methods see; ``rlof`` takes colour as
    is)."""
    import cv2

    if a.shape != b.shape or a.ndim != 3 or a.shape[2] != 3:
        raise TrackingError(
            f"frames must be RGB [H, W, 3] of one shape, got {a.shape} and {b.shape}"
        )
    if method not in FLOW_METHODS:
        raise TrackingError(f"unknown flow method {method!r}; choose one of {FLOW_METHODS}")
    h, w = a.shape[:2]
    match method:
        case "dis" | "dis_medium":
            d = _dis("fine" if method == "dis" else "medium")
            flow = None
            if init is not None and method == "dis":
                flow = np.ascontiguousarray(init, dtype=np.float32)
            out = d.calc(flow_image(a, image), flow_image(b, image), flow)
        case "rlof":
            out = cv2.optflow.calcOpticalFlowDenseRLOF(to_uint8(a), to_uint8(b), None)
        case "deepflow":
            df = cv2.optflow.createOptFlow_DeepFlow()
            out = df.calc(flow_image(a, image), flow_image(b, image), None)
        case "farneback":
            out = cv2.calcOpticalFlowFarneback(
                flow_image(a, image), flow_image(b, image), None, 0.5, 4, 15, 5, 5, 1.1, 0
            )
    out = np.asarray(out, dtype=np.float32).reshape(h, w, 2)
    return np.nan_to_num(out, nan=0.0, posinf=0.0, neginf=0.0)


def sample_bilinear(field: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Bilinear samples of ``field`` [H, W, C] (or [H, W]) at pixel positions ``xy`` [M, 2]
    (pixel centres at integer + 0.5, the project's convention); edges are clamped."""
    f = field if field.ndim == 3 else field[..., None]
    h, w = f.shape[:2]
    x = np.clip(xy[:, 0] - 0.5, 0.0, w - 1.0)
    y = np.clip(xy[:, 1] - 0.5, 0.0, h - 1.0)
    x0 = np.minimum(np.floor(x).astype(np.int64), w - 2) if w > 1 else np.zeros_like(x, int)
    y0 = np.minimum(np.floor(y).astype(np.int64), h - 2) if h > 1 else np.zeros_like(y, int)
    x1, y1 = np.minimum(x0 + 1, w - 1), np.minimum(y0 + 1, h - 1)
    ax, ay = (x - x0)[:, None], (y - y0)[:, None]
    out = (
        f[y0, x0] * (1 - ax) * (1 - ay)
        + f[y0, x1] * ax * (1 - ay)
        + f[y1, x0] * (1 - ax) * ay
        + f[y1, x1] * ax * ay
    )
    return out if field.ndim == 3 else out[:, 0]
