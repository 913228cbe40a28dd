"""Screened Poisson surface reconstruction on a regular grid (Kazhdan & Hoppe 2013, in
its simplest form): oriented points -> a closed, outward triangle mesh.

No maintained, permissively licensed PyPI package does this without a large dependency
(pymeshlab is GPL-3, wrong for an Apache-2.0 project; open3d is MIT but ~400 MB with many
dependencies; ``pypoisson2``, BSD bindings of Kazhdan's PoissonRecon, is one sdist-only
release whose native library is built by a manual CMake step), so it is written here with
scipy's sparse solver and scikit-image's marching cubes. Coarse meshes need a few thousand
faces, so a uniform grid (no octree) of ``grid`` cells across the points is enough.

The indicator chi (1 inside, 0 outside) lives on the grid nodes. With G the forward
differences along the grid edges (in units of the cell h), V the points' inward normals
splatted onto the nodes (trilinear weights, each point weighted by the surface area it
stands for, estimated from its k nearest neighbours) and averaged onto the edges, and S the
trilinear interpolation at the points, chi minimises

    || G chi - h V ||^2 + screen * sum_i (a_i / h^2) (S chi - 1/2)_i^2,

with chi = 0 on the grid's border (so the surface closes inside the grid). The normal
equations are sparse, symmetric positive definite and solved by conjugate gradients with a
Jacobi preconditioner, started from the solution on a grid half as fine. The surface is the
level of chi's median at the points (Kazhdan's choice, robust to the splat's blur),
extracted by marching cubes; only its largest connected piece is kept.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp
from scipy import ndimage
from scipy.sparse.linalg import cg
from scipy.spatial import cKDTree

from pipeline.geometry import remesh

log = logging.getLogger(__name__)


class PoissonError(ValueError):
    """The points cannot be reconstructed (too few, not finite, degenerate extent)."""


@dataclass(frozen=True)
class PoissonResult:
    verts: np.ndarray  # float64 [V, 3]
    faces: np.ndarray  # int64 [F, 3], outward CCW
    info: dict = field(default_factory=dict)


def _check_points(points: np.ndarray, normals: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    p = np.asarray(points, np.float64)
    n = np.asarray(normals, np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise PoissonError(f"points must have shape (M, 3), got {p.shape}")
    if n.shape != p.shape:
        raise PoissonError(f"normals must have the points' shape {p.shape}, got {n.shape}")
    if len(p) < 16:
        raise PoissonError(f"need at least 16 points, got {len(p)}")
    if not (np.isfinite(p).all() and np.isfinite(n).all()):
        raise PoissonError("points or normals contain NaN or infinite values")
    norm = np.linalg.norm(n, axis=1, keepdims=True)
    if (norm < 1e-12).any():
        raise PoissonError("normals must be non-zero")
    return p, n / norm


def point_areas(points: np.ndarray, k: int = 8) -> np.ndarray:
    """Surface area each point stands for: pi r_k^2 / k, r_k the distance to its k-th
    nearest neighbour (duplicated views of one surface share the area between them)."""
    k = min(k, len(points) - 1)
    d, _ = cKDTree(points).query(points, k=k + 1)
    r = np.maximum(d[:, -1], 1e-12)
    return np.pi * r**2 / k


def _trilinear(x: np.ndarray, shape: tuple[int, int, int]) -> tuple[np.ndarray, np.ndarray]:
    """(node indices [M, 8], weights [M, 8]) of continuous grid coordinates ``x`` [M, 3]."""
    base = np.clip(np.floor(x).astype(np.int64), 0, np.array(shape) - 2)
    t = x - base
    idx, w = [], []
    for dx in (0, 1):
        for dy in (0, 1):
            for dz in (0, 1):
                i = np.ravel_multi_index((base[:, 0] + dx, base[:, 1] + dy, base[:, 2] + dz), shape)
                wx = t[:, 0] if dx else 1 - t[:, 0]
                wy = t[:, 1] if dy else 1 - t[:, 1]
                wz = t[:, 2] if dz else 1 - t[:, 2]
                idx.append(i)
                w.append(wx * wy * wz)
    return np.stack(idx, 1), np.stack(w, 1)


def _difference(shape: tuple[int, int, int], axis: int) -> sp.csr_matrix:
    """Forward differences along ``axis`` between neighbouring nodes: [E, N]."""
    n = int(np.prod(shape))
    ids = np.arange(n).reshape(shape)
    lo = np.take(ids, np.arange(shape[axis] - 1), axis=axis).ravel()
    hi = np.take(ids, np.arange(1, shape[axis]), axis=axis).ravel()
    e = np.arange(len(lo))
    rows = np.concatenate([e, e])
    cols = np.concatenate([hi, lo])
    vals = np.concatenate([np.ones(len(e)), -np.ones(len(e))])
    return sp.csr_matrix((vals, (rows, cols)), shape=(len(e), n))


def _edge_average(shape: tuple[int, int, int], axis: int) -> sp.csr_matrix:
    d = _difference(shape, axis)
    return abs(d) * 0.5


def solve_indicator(
    points: np.ndarray,
    normals: np.ndarray,
    areas: np.ndarray,
    origin: np.ndarray,
    h: float,
    shape: tuple[int, int, int],
    *,
    screen: float = 4.0,
    x0: np.ndarray | None = None,
    tol: float = 1e-6,
    maxiter: int = 2000,
) -> tuple[np.ndarray, dict]:
    """The indicator chi [*shape] on the grid ``origin + h * (i, j, k)``; see the module
    docstring. ``normals`` point outwards."""
    n_nodes = int(np.prod(shape))
    x = (points - origin) / h
    idx, w = _trilinear(x, shape)
    # inward normal times area, per node (its density per cell volume is V h^3)
    field = np.zeros((n_nodes, 3))
    contrib = -normals * areas[:, None]
    for c in range(3):
        np.add.at(field[:, c], idx.ravel(), (w * contrib[:, c : c + 1]).ravel())
    field /= h**3
    blocks_g, blocks_v = [], []
    for axis in range(3):
        blocks_g.append(_difference(shape, axis))
        blocks_v.append(_edge_average(shape, axis) @ field[:, axis] * h)
    G = sp.vstack(blocks_g).tocsr()
    hv = np.concatenate(blocks_v)
    S = sp.csr_matrix(
        (w.ravel(), (np.repeat(np.arange(len(points)), 8), idx.ravel())),
        shape=(len(points), n_nodes),
    )
    sw = screen * areas / h**2
    A = (G.T @ G + S.T @ sp.diags(sw) @ S).tocsr()
    b = G.T @ hv + S.T @ (0.5 * sw)
    # chi = 0 on the border: solve for the interior nodes only
    interior = np.zeros(shape, bool)
    interior[1:-1, 1:-1, 1:-1] = True
    inner = np.flatnonzero(interior.ravel())
    A_in = A[inner][:, inner]
    b_in = b[inner]
    diag = A_in.diagonal()
    M = sp.diags(1.0 / np.where(diag > 0, diag, 1.0))
    start = None if x0 is None else x0.ravel()[inner]
    iters = [0]

    def count(_: np.ndarray) -> None:
        iters[0] += 1

    sol, status = cg(A_in, b_in, x0=start, rtol=tol, maxiter=maxiter, M=M, callback=count)
    chi = np.zeros(n_nodes)
    chi[inner] = sol
    return chi.reshape(shape), {"cg_iterations": iters[0], "cg_status": int(status)}


def poisson_surface(
    points: np.ndarray,
    normals: np.ndarray,
    *,
    grid: int = 64,
    screen: float = 4.0,
    pad_cells: int = 4,
    min_component_fraction: float = 0.0,
) -> PoissonResult:
    """Closed, outward mesh of the surface the oriented points sample. ``grid``: cells
    across the points' longest extent; ``screen``: weight of the points' own position
    (0 = plain Poisson)."""
    from skimage import measure

    if grid < 8:
        raise PoissonError(f"grid must be >= 8, got {grid}")
    if not screen >= 0:
        raise PoissonError(f"screen must be >= 0, got {screen}")
    t0 = time.perf_counter()
    p, n = _check_points(points, normals)
    lo, hi = p.min(0), p.max(0)
    extent = float((hi - lo).max())
    if not extent > 0:
        raise PoissonError("the points have zero extent")
    areas = point_areas(p)
    info: dict = {"points": len(p)}
    prev: tuple[np.ndarray, np.ndarray, float] | None = None
    levels = [max(8, grid // 2), grid] if grid >= 32 else [grid]
    for g in levels:
        h = extent / g
        origin = 0.5 * (lo + hi) - h * (np.ceil((hi - lo) / (2 * h)) + pad_cells)
        sx, sy, sz = (int(s) for s in np.ceil((hi - lo) / h) + 2 * pad_cells + 2)
        x0 = None
        if prev is not None:
            # the coarser level's chi at these nodes (trilinear): the CG start
            chi0, origin0, h0 = prev
            ii = np.stack(
                np.meshgrid(np.arange(sx), np.arange(sy), np.arange(sz), indexing="ij"), -1
            )
            xs = (origin + h * ii.reshape(-1, 3) - origin0) / h0
            x0 = ndimage.map_coordinates(chi0, xs.T, order=1, mode="constant", cval=0.0)
        chi, solve_info = solve_indicator(
            p, n, areas, origin, h, (sx, sy, sz), screen=screen, x0=x0
        )
        prev = (chi, origin, h)
        info[f"grid_{g}"] = {"shape": [sx, sy, sz], **solve_info}
    t1 = time.perf_counter()
    at_points = ndimage.map_coordinates(chi, ((p - origin) / h).T, order=1)
    iso = float(np.median(at_points))
    if not chi.min() < iso < chi.max():
        raise PoissonError(f"the indicator has no level {iso:.3g} inside the grid")
    mv, mf, _, _ = measure.marching_cubes(chi.astype(np.float32), iso, spacing=(h, h, h))
    verts = origin + mv
    faces = np.asarray(mf, np.int64)
    verts, faces = remesh.remove_unreferenced(verts, faces)
    verts, faces = largest_component(verts, faces, min_component_fraction)
    faces = remesh.orient_outward(verts, faces)
    info.update(
        iso=iso,
        cell=h,
        marching_cubes_faces=len(mf),
        seconds={"solve": t1 - t0, "total": time.perf_counter() - t0},
    )
    log.debug("poisson: %s", info)
    return PoissonResult(verts, faces, info)


def largest_component(
    verts: np.ndarray, faces: np.ndarray, min_fraction: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """The connected piece with the most faces (and any other with at least
    ``min_fraction`` of all faces, when > 0)."""
    import trimesh

    tm = trimesh.Trimesh(verts, faces, process=False)
    labels = trimesh.graph.connected_component_labels(tm.face_adjacency, node_count=len(faces))
    counts = np.bincount(labels)
    keep = labels == int(np.argmax(counts))
    if min_fraction > 0:
        keep |= counts[labels] >= min_fraction * len(faces)
    return remesh.remove_unreferenced(verts, faces[keep])
