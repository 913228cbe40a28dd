"""Mesh clean-up for coarse meshes: Taubin smoothing, decimation, orientation, components.

Pure numpy/scipy functions on (verts [V, 3] float64, faces [F, 3] int64) arrays. Decimation
is libigl's shortest-edge collapse (``igl.decimate``, the default: it keeps the edges near one
length, so a cylinder stays a tube of small triangles that can bend) or its quadric edge
collapse (``igl.qslim``: fewer faces for the same shape error, but along a cylinder it leaves
needle triangles as long as the body; falls back to shortest-edge when it cannot reach the
target).
"""

from __future__ import annotations

import logging
from typing import Literal, get_args

import numpy as np
import scipy.sparse as sp

log = logging.getLogger(__name__)


def _check(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v = np.asarray(verts, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"verts must have shape (V, 3), got {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"faces index outside [0, {len(v)}): min {f.min()}, max {f.max()}")
    return v, f


def uniform_adjacency(faces: np.ndarray, n_verts: int) -> sp.csr_matrix:
    """Symmetric 0/1 vertex adjacency matrix of the mesh edges."""
    f = np.asarray(faces, dtype=np.int64)
    i = np.concatenate([f[:, 0], f[:, 1], f[:, 2], f[:, 1], f[:, 2], f[:, 0]])
    j = np.concatenate([f[:, 1], f[:, 2], f[:, 0], f[:, 0], f[:, 1], f[:, 2]])
    A = sp.csr_matrix((np.ones(len(i)), (i, j)), shape=(n_verts, n_verts))
    A.data[:] = 1.0
    return A


def taubin_smooth(
    verts: np.ndarray,
    faces: np.ndarray,
    iterations: int = 10,
    lamb: float = 0.5,
    mu: float = -0.53,
) -> np.ndarray:
    """Taubin's lambda|mu smoothing with uniform weights: removes marching-cubes staircase
    noise without the shrinkage of plain Laplacian smoothing. Returns new vertices."""
    v, f = _check(verts, faces)
    if iterations < 0:
        raise ValueError(f"iterations must be >= 0, got {iterations}")
    if not (0 < lamb < -mu):
        raise ValueError(f"need 0 < lamb < -mu, got lamb={lamb}, mu={mu}")
    A = uniform_adjacency(f, len(v))
    deg = np.asarray(A.sum(axis=1)).ravel()
    deg[deg == 0] = 1.0
    W = sp.diags(1.0 / deg) @ A  # row-stochastic neighbour average
    out = v.copy()
    for _ in range(iterations):
        out = out + lamb * (W @ out - out)
        out = out + mu * (W @ out - out)
    return out


def signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    """Signed enclosed volume (positive for a closed mesh with outward CCW faces)."""
    v, f = _check(verts, faces)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def orient_outward(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Faces with consistent winding whose normals point outwards (per connected piece)."""
    import trimesh

    v, f = _check(verts, faces)
    tm = trimesh.Trimesh(v, f, process=False)
    trimesh.repair.fix_winding(tm)
    out = np.asarray(tm.faces, dtype=np.int64).copy()
    labels = trimesh.graph.connected_component_labels(tm.face_adjacency, node_count=len(out))
    for lab in np.unique(labels):
        sel = labels == lab
        if signed_volume(v, out[sel]) < 0:
            out[sel] = out[sel][:, ::-1]
    return out


def remove_unreferenced(verts: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    v, f = _check(verts, faces)
    used = np.unique(f)
    remap = -np.ones(len(v), dtype=np.int64)
    remap[used] = np.arange(len(used))
    return v[used], remap[f]


def drop_small_components(
    verts: np.ndarray, faces: np.ndarray, min_fraction: float = 0.01
) -> tuple[np.ndarray, np.ndarray]:
    """Remove connected pieces with fewer than ``min_fraction`` of the faces."""
    import trimesh

    v, f = _check(verts, faces)
    tm = trimesh.Trimesh(v, f, process=False)
    labels = trimesh.graph.connected_component_labels(tm.face_adjacency, node_count=len(f))
    counts = np.bincount(labels)
    keep = counts[labels] >= max(1, min_fraction * len(f))
    return remove_unreferenced(v, f[keep])


DecimationMethod = Literal["shortest_edge", "qslim"]
DECIMATION_METHODS: tuple[DecimationMethod, ...] = get_args(DecimationMethod)


def decimate(
    verts: np.ndarray,
    faces: np.ndarray,
    target_faces: int,
    method: DecimationMethod = "shortest_edge",
) -> tuple[np.ndarray, np.ndarray]:
    """Collapse edges until about ``target_faces`` faces remain (no-op if already fewer);
    ``method``: see the module docstring."""
    import igl

    v, f = _check(verts, faces)
    if target_faces < 4:
        raise ValueError(f"target_faces must be >= 4, got {target_faces}")
    if method not in DECIMATION_METHODS:
        raise ValueError(f"method must be one of {DECIMATION_METHODS}, got {method!r}")
    if len(f) <= target_faces:
        return v, f
    V = np.asfortranarray(v)
    F = np.asfortranarray(f.astype(np.int32))
    if method == "shortest_edge":
        U, G, _, _ = igl.decimate(V, F, int(target_faces))
        return remove_unreferenced(np.asarray(U, np.float64), np.asarray(G, np.int64))
    U, G, _, _ = igl.qslim(V, F, int(target_faces))
    if len(G) > 1.1 * target_faces or len(G) == 0:
        log.debug("qslim stopped at %d faces; trying shortest-edge decimation", len(G))
        U, G, _, _ = igl.decimate(V, F, int(target_faces))
    return remove_unreferenced(np.asarray(U, np.float64), np.asarray(G, np.int64))


def is_watertight(faces: np.ndarray) -> bool:
    """Every edge shared by exactly two faces, used once in each direction."""
    f = np.asarray(faces, dtype=np.int64)
    directed = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    und = np.sort(directed, axis=1)
    _, counts = np.unique(und, axis=0, return_counts=True)
    if not np.all(counts == 2):
        return False
    _, dcounts = np.unique(directed, axis=0, return_counts=True)
    return bool(np.all(dcounts == 1))
