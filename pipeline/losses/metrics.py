"""Evaluation metrics that need no learned weights (docs/evaluation.md, "Metrics").

Owns: SSIM (:func:`ssim`, Wang et al. 2004), normal consistency between two meshes
(:func:`normal_consistency`), the temporal smoothness of a vertex sequence
(:func:`temporal_smoothness`) and the Fréchet distance between two Gaussians fitted to
feature sets (:func:`gaussian_stats`, :func:`frechet_distance`, the core of FVD). PSNR and
mask IoU are :mod:`pipeline.losses.image`; Chamfer distance and surface-motion fidelity are
:mod:`pipeline.stages.dynamic_eval` (they need the stage's world map).

Images are float arrays or tensors in [0, 1], ``[H, W]`` or ``[H, W, C]``; meshes are numpy
``verts [V, 3]`` and ``faces [F, 3]``. Every function validates its arguments and raises
:class:`MetricError` (a :class:`~pipeline.losses.errors.LossError`) naming the argument.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from pipeline.losses.errors import LossError

SSIM_WINDOW = 11
SSIM_SIGMA = 1.5
SSIM_K1 = 0.01
SSIM_K2 = 0.03


class MetricError(LossError):
    """A metric's inputs do not fit (shapes, empty meshes, too few frames)."""


# -- SSIM ---------------------------------------------------------------------------------
def _image(name: str, x: np.ndarray | Tensor) -> Tensor:
    t = (
        x.detach().to("cpu", torch.float64)
        if isinstance(x, Tensor)
        else torch.from_numpy(np.asarray(x, np.float64))
    )
    if t.ndim == 2:
        t = t[..., None]
    if t.ndim != 3:
        raise MetricError(f"{name} must be [H, W] or [H, W, C], got shape {tuple(t.shape)}")
    return t.permute(2, 0, 1)[:, None]  # [C, 1, H, W]


def _gaussian_window(size: int, sigma: float) -> Tensor:
    x = torch.arange(size, dtype=torch.float64) - (size - 1) / 2
    g = torch.exp(-0.5 * (x / sigma) ** 2)
    return g / g.sum()


def ssim(
    pred: np.ndarray | Tensor,
    target: np.ndarray | Tensor,
    *,
    data_range: float = 1.0,
    window: int = SSIM_WINDOW,
    sigma: float = SSIM_SIGMA,
) -> float:
    """Mean structural similarity (Wang et al. 2004) of two images: Gaussian-weighted local
    means, variances and covariance (window ``window``, ``sigma``; population statistics),
    K1 = 0.01, K2 = 0.03, averaged over the valid window positions (the image less
    (window − 1) / 2 pixels at each border) and over the channels. 1 for identical images;
    the same number as ``skimage.metrics.structural_similarity(..., gaussian_weights=True,
    sigma=1.5, use_sample_covariance=False, data_range=1, channel_axis=-1)``."""
    p, t = _image("pred", pred), _image("target", target)
    if p.shape != t.shape:
        raise MetricError(f"pred {tuple(p.shape)} and target {tuple(t.shape)} differ in shape")
    if min(p.shape[-2:]) < window:
        raise MetricError(f"images must be at least {window} px on each side, got {p.shape[-2:]}")
    g = _gaussian_window(window, sigma)
    gy, gx = g.view(1, 1, -1, 1), g.view(1, 1, 1, -1)

    def blur(x: Tensor) -> Tensor:  # separable, valid positions only
        return torch.nn.functional.conv2d(torch.nn.functional.conv2d(x, gy), gx)

    mu_p, mu_t = blur(p), blur(t)
    var_p = blur(p * p) - mu_p**2
    var_t = blur(t * t) - mu_t**2
    cov = blur(p * t) - mu_p * mu_t
    c1, c2 = (SSIM_K1 * data_range) ** 2, (SSIM_K2 * data_range) ** 2
    s = ((2 * mu_p * mu_t + c1) * (2 * cov + c2)) / (
        (mu_p**2 + mu_t**2 + c1) * (var_p + var_t + c2)
    )
    return float(s.mean(dim=(1, 2, 3)).mean())


# -- mesh normal consistency --------------------------------------------------------------
def _mesh(name: str, verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v, f = np.asarray(verts, np.float64), np.asarray(faces, np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise MetricError(f"{name} verts must be [V, 3], got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise MetricError(f"{name} faces must be a non-empty [F, 3], got shape {f.shape}")
    if f.min() < 0 or f.max() >= len(v):
        raise MetricError(f"{name} faces index outside its {len(v)} vertices")
    return v, f


def sample_with_normals(
    verts: np.ndarray, faces: np.ndarray, n: int, seed: int = 0
) -> tuple[Float[np.ndarray, "n 3"], Float[np.ndarray, "n 3"]]:
    """``n`` points uniformly by area on the mesh (seeded) and the unit normal of the face
    each lies on (float64)."""
    v, f = _mesh("mesh", verts, faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    cross = np.cross(b - a, c - a)
    area = np.linalg.norm(cross, axis=1)
    if not area.sum() > 0:
        raise MetricError("the mesh has no area to sample")
    rng = np.random.default_rng(seed)
    fi = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    pts = a[fi] + r1[:, None] * (b[fi] - a[fi]) + r2[:, None] * (c[fi] - a[fi])
    return pts, cross[fi] / area[fi, None]


def normal_agreement(
    points: np.ndarray, normals: np.ndarray, other_points: np.ndarray, other_normals: np.ndarray
) -> np.ndarray:
    """Per point, |n · n'| with n' the normal of the nearest of ``other_points``."""
    from scipy.spatial import cKDTree

    _, idx = cKDTree(other_points).query(points)
    return np.abs(np.einsum("ij,ij->i", normals, other_normals[idx]))


def normal_consistency(
    verts_a: np.ndarray,
    faces_a: np.ndarray,
    verts_b: np.ndarray,
    faces_b: np.ndarray,
    n: int = 20_000,
    seed: int = 0,
) -> float:
    """Normal consistency of two meshes in [0, 1] (1 = the same orientation everywhere):
    ``n`` area samples of each, for every sample |dot| of its face normal with the normal
    of the nearest sample of the other mesh, the two means averaged. Unsigned, so the
    faces' winding does not matter. Both meshes are sampled with the same ``seed``, so a
    mesh against itself scores exactly 1 (each sample is its own nearest)."""
    pa, na = sample_with_normals(verts_a, faces_a, n, seed)
    pb, nb = sample_with_normals(verts_b, faces_b, n, seed)
    ab = normal_agreement(pa, na, pb, nb)
    ba = normal_agreement(pb, nb, pa, na)
    return 0.5 * (float(ab.mean()) + float(ba.mean()))


# -- temporal smoothness ------------------------------------------------------------------
def temporal_smoothness(verts: Float[np.ndarray, "T V 3"]) -> float:
    """Mean ‖v[t+1] − 2 v[t] + v[t−1]‖ over vertices and the frames 1..T−2 (an acceleration
    per frame², frames equally spaced), divided by the diagonal of frame 0's bounding box:
    0 for a still or uniformly moving mesh, ‖2a‖ / diagonal for v(t) = v0 + a t²; lower is
    smoother. Invariant to the world's scale and offset (the box is axis-aligned, so a turn
    of the world changes the diagonal a little)."""
    v = np.asarray(verts, np.float64)
    if v.ndim != 3 or v.shape[-1] != 3:
        raise MetricError(f"verts must be [T, V, 3], got shape {v.shape}")
    if len(v) < 3:
        raise MetricError(f"temporal smoothness needs at least 3 frames, got {len(v)}")
    diag = float(np.linalg.norm(v[0].max(0) - v[0].min(0)))
    if not diag > 0:
        raise MetricError("frame 0 has an empty bounding box")
    acc = v[2:] - 2.0 * v[1:-1] + v[:-2]
    return float(np.linalg.norm(acc, axis=-1).mean()) / diag


# -- Fréchet distance ---------------------------------------------------------------------
def gaussian_stats(features: Float[np.ndarray, "N D"]) -> tuple[np.ndarray, np.ndarray]:
    """Mean [D] and covariance [D, D] (unbiased, N − 1) of a feature set [N, D]."""
    x = np.asarray(features, np.float64)
    if x.ndim != 2 or len(x) < 2:
        raise MetricError(f"features must be [N, D] with N >= 2, got shape {x.shape}")
    return x.mean(0), np.atleast_2d(np.cov(x, rowvar=False))


def frechet_distance(mu1: np.ndarray, cov1: np.ndarray, mu2: np.ndarray, cov2: np.ndarray) -> float:
    """Squared Fréchet (2-Wasserstein) distance of N(mu1, cov1) and N(mu2, cov2):
    ‖mu1 − mu2‖² + Tr(cov1 + cov2 − 2 (cov1 cov2)^½). 0 for identical Gaussians; in 1-D
    (m1 − m2)² + (s1 − s2)² with s the standard deviations."""
    from scipy import linalg

    m1, m2 = np.atleast_1d(np.asarray(mu1, np.float64)), np.atleast_1d(np.asarray(mu2, np.float64))
    c1, c2 = (
        np.atleast_2d(np.asarray(cov1, np.float64)),
        np.atleast_2d(np.asarray(cov2, np.float64)),
    )
    d = len(m1)
    if m2.shape != (d,) or c1.shape != (d, d) or c2.shape != (d, d):
        raise MetricError(
            f"mu1 {m1.shape}, cov1 {c1.shape}, mu2 {m2.shape}, cov2 {c2.shape} do not fit"
        )
    root = linalg.sqrtm(c1 @ c2)
    if not np.isfinite(root).all():  # singular product: regularise as FID implementations do
        eps = 1e-6 * np.eye(d)
        root = linalg.sqrtm((c1 + eps) @ (c2 + eps))
    root = np.real(root)
    diff = m1 - m2
    value = float(diff @ diff + np.trace(c1) + np.trace(c2) - 2.0 * np.trace(root))
    return max(value, 0.0) if math.isfinite(value) else value


__all__ = [
    "MetricError",
    "frechet_distance",
    "gaussian_stats",
    "normal_agreement",
    "normal_consistency",
    "sample_with_normals",
    "ssim",
    "temporal_smoothness",
]
