"""Per-edge cotangent weights w_ij = (cot α_ij + cot β_ij) / 2 (sparse, one per edge).

α_ij and β_ij are the angles opposite edge (i, j) in its two faces (one on a boundary).
Two modes:

- ``clamped`` (default): the weights of the mesh's own edges, computed here from corner
  angles, with negative totals (non-Delaunay edges, e.g. at slivers) clamped to 0 and
  degenerate (zero-area) faces contributing nothing. Works on any triangle soup.
- ``intrinsic_delaunay``: libigl's ``intrinsic_delaunay_cotmatrix``: the cotangent
  weights of the intrinsic Delaunay triangulation of the same surface, which are >= 0 by
  construction. Some of its edges are flipped ones, i.e. pairs of mesh vertices that are not
  joined by a mesh edge; they are returned like any other edge. Needs an edge-manifold mesh.

The weights are dimensionless; they match the off-diagonal of ``igl.cotmatrix`` (the
``clamped`` mode's reference in the tests).
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

CotangentMode = Literal["clamped", "intrinsic_delaunay"]


def _arrays(verts, faces) -> tuple[np.ndarray, np.ndarray]:
    if isinstance(verts, Tensor):
        verts = verts.detach().cpu().double().numpy()
    if isinstance(faces, Tensor):
        faces = faces.detach().cpu().numpy()
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"verts must have shape (V, 3), got {v.shape}")
    if not np.isfinite(v).all():
        raise ValueError("verts contains NaN or infinite values")
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces must be an integer array of shape (F, 3), got {f.shape} {f.dtype}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"faces index vertices outside [0, {len(v)}): {f.min()}..{f.max()}")
    return v, f.astype(np.int64)


def _accumulate(edges: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sum weights of repeated undirected edges; edges come back sorted with i < j."""
    e = np.sort(edges, axis=1)
    keep = e[:, 0] != e[:, 1]
    e, w = e[keep], w[keep]
    uniq, inv = np.unique(e, axis=0, return_inverse=True)
    total = np.zeros(len(uniq))
    np.add.at(total, inv.reshape(-1), w)
    return uniq, total


def _clamped(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    edges, cots = [], []
    for c in range(3):
        i, j, k = f[:, (c + 1) % 3], f[:, (c + 2) % 3], f[:, c]  # corner k faces edge (i, j)
        a, b = v[i] - v[k], v[j] - v[k]
        dot = (a * b).sum(1)
        cross = np.linalg.norm(np.cross(a, b), axis=1)
        scale = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
        ok = cross > 1e-12 * np.maximum(scale, 1e-300)
        cot = np.where(ok, dot / np.where(ok, cross, 1.0), 0.0)
        edges.append(np.stack([i, j], 1))
        cots.append(0.5 * cot)
    e, w = _accumulate(np.concatenate(edges), np.concatenate(cots))
    return e, np.maximum(w, 0.0)


def _intrinsic_delaunay(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    import igl
    import scipy.sparse as sp

    L = igl.intrinsic_delaunay_cotmatrix(v, f)[0]
    U = sp.triu(sp.csr_matrix(L), k=1).tocoo()
    e = np.stack([U.row, U.col], 1).astype(np.int64)
    w = np.asarray(U.data, dtype=np.float64)
    order = np.lexsort((e[:, 1], e[:, 0]))
    e, w = e[order], w[order]
    w = np.maximum(w, 0.0)  # round-off negatives of a Delaunay triangulation
    keep = w > 0
    return e[keep], w[keep]


def cotangent_edge_weights(
    verts: Float[np.ndarray, "V 3"] | Float[Tensor, "V 3"],
    faces: Int[np.ndarray, "F 3"] | Int[Tensor, "F 3"],
    *,
    mode: CotangentMode = "clamped",
) -> tuple[Int[np.ndarray, "E 2"], Float[np.ndarray, " E"]]:
    """Undirected edges ``(i < j)`` (sorted) and their cotangent weights (float64, >= 0)."""
    v, f = _arrays(verts, faces)
    match mode:
        case "clamped":
            return _clamped(v, f)
        case "intrinsic_delaunay":
            return _intrinsic_delaunay(v, f)
        case _:
            raise ValueError(f"mode must be 'clamped' or 'intrinsic_delaunay', got {mode!r}")


def cotangent_edge_weights_torch(
    verts: Float[Tensor, "V 3"],
    faces: Int[Tensor, "F 3"],
    *,
    mode: CotangentMode = "clamped",
) -> tuple[Int[Tensor, "E 2"], Float[Tensor, " E"]]:
    """As ``cotangent_edge_weights``, as tensors on ``verts``' device and dtype (constants)."""
    if not isinstance(verts, Tensor):
        raise TypeError(f"verts must be a torch.Tensor, got {type(verts).__name__}")
    e, w = cotangent_edge_weights(verts, faces, mode=mode)
    return (
        torch.as_tensor(e, dtype=torch.long, device=verts.device),
        torch.as_tensor(w, dtype=verts.dtype, device=verts.device),
    )
