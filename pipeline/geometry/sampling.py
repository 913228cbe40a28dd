"""Farthest-point sampling of mesh vertices (control nodes of the deformation graph).

Greedy Euclidean farthest-point sampling: start at a seeded random vertex, then repeatedly
take the vertex farthest from everything chosen so far. The result covers the surface
roughly uniformly (for a reasonably even tessellation) and is deterministic for a seed.
"""

from __future__ import annotations

import logging

import numpy as np
from jaxtyping import Float
from torch import Tensor

log = logging.getLogger(__name__)


def _as_points(name: str, points: np.ndarray | Tensor) -> np.ndarray:
    if isinstance(points, Tensor):
        points = points.detach().cpu().numpy()
    if not isinstance(points, np.ndarray):
        raise TypeError(
            f"{name} must be a numpy array or torch.Tensor, got {type(points).__name__}"
        )
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{name} must have shape (V, 3), got {points.shape}")
    if not np.isfinite(points).all():
        raise ValueError(f"{name} contains NaN or infinite values")
    return np.asarray(points, dtype=np.float64)


def farthest_point_sampling(
    points: Float[np.ndarray, "V 3"] | Float[Tensor, "V 3"], n: int, *, seed: int = 0
) -> np.ndarray:
    """Indices (int64, shape ``[min(n, V)]``, all distinct) of ``n`` farthest-point samples.

    The first sample is the point farthest from a seeded random point; each next one is
    the point farthest from those chosen (greedy FPS).

    If the point set has fewer than ``n`` points, all of them are returned (in sampling
    order) and a warning is logged. Duplicate points are never picked twice.
    """
    pts = _as_points("points", points)
    if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"n must be a positive integer, got {n!r}")
    V = pts.shape[0]
    if V == 0:
        raise ValueError("points must hold at least one point, got 0")
    if V < n:
        log.warning("farthest_point_sampling: asked for %d samples of %d points; using %d", n, V, V)
        n = V
    rng = np.random.default_rng(seed)
    out = np.empty(n, dtype=np.int64)
    # start at the point farthest from a seeded random one (an extremity of the shape)
    # rather than at the random point itself: with few samples a random interior start
    # puts a node in an arbitrary spot mid-shape (on the twist bar with 3 nodes that turns
    # one side of the mid-section more than the other; see the candy-wrapper tests)
    probe = pts[int(rng.integers(V))]
    cur = int(np.argmax(((pts - probe) ** 2).sum(axis=1)))
    min_d2 = np.full(V, np.inf)
    for i in range(n):
        out[i] = cur
        d2 = ((pts - pts[cur]) ** 2).sum(axis=1)
        np.minimum(min_d2, d2, out=min_d2)
        min_d2[cur] = -1.0  # chosen points (and exact duplicates below) rank last
        cur = int(np.argmax(min_d2))
    return out


def covering_radius(
    points: Float[np.ndarray, "V 3"] | Float[Tensor, "V 3"], sample_index: np.ndarray
) -> float:
    """Largest Euclidean distance from any point to its nearest sample."""
    from scipy.spatial import cKDTree

    pts = _as_points("points", points)
    idx = np.asarray(sample_index, dtype=np.int64)
    if idx.ndim != 1 or idx.size == 0:
        raise ValueError(f"sample_index must be a non-empty 1-D index array, got {idx.shape}")
    d, _ = cKDTree(pts[idx]).query(pts, k=1)
    return float(np.max(d))


__all__ = ["covering_radius", "farthest_point_sampling"]
