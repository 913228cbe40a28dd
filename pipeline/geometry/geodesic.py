"""Distances on a triangle mesh from a set of source vertices, and the k nearest sources.

Three metrics, one interface (``nearest_sources``):

- ``heat``: the heat method (potpourri3d ``MeshHeatMethodDistanceSolver``), one solve per
  source, on each connected component separately (the solver knows nothing of components
  and returns meaningless values on the others). ``robust=True`` runs it on an intrinsic
  Delaunay / tufted-cover triangulation, which keeps slivers and non-manifold spots sane.
- ``dijkstra``: shortest paths on the edge graph augmented with, for every interior edge,
  the link between the two vertices opposite it, and with links to every vertex within
  ``DIJKSTRA_RINGS`` topological rings (Euclidean lengths). The extra links let paths cut
  across faces instead of zig-zagging along edges; they never leave the surface's
  neighbourhood, so parts that are close in space but far along the surface stay far.
  Searches from each source stop at a radius (a few covering radii of the sources), and
  vertices with too few sources inside it are searched again from their side with a
  growing radius: the result is exact for this graph metric.
- ``euclidean``: straight-line distance (k-d tree), the ablation.

Vertices that cannot reach k sources along the surface (a component holding fewer than k
sources, or a vertex in no face) fall back to Euclidean nearest sources; the result marks
them and a warning says how many.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import numpy as np
import scipy.sparse as sp
from jaxtyping import Float, Int
from scipy.sparse.csgraph import connected_components, dijkstra
from scipy.spatial import cKDTree
from torch import Tensor

from pipeline.geometry.mesh_ops import edge_face_adjacency

log = logging.getLogger(__name__)

DistanceBackend = Literal["heat", "dijkstra", "euclidean"]
_CHUNK = 64  # sources per batch: bounds the dense [chunk, V] distance block
DIJKSTRA_RINGS = 3  # k-ring links of the Dijkstra graph (see augmented_edge_graph)


def _as_arrays(
    verts: np.ndarray | Tensor, faces: np.ndarray | Tensor | None
) -> tuple[np.ndarray, np.ndarray | None]:
    if isinstance(verts, Tensor):
        verts = verts.detach().cpu().numpy()
    if isinstance(faces, Tensor):
        faces = faces.detach().cpu().numpy()
    if not isinstance(verts, np.ndarray) or verts.ndim != 2 or verts.shape[1] != 3:
        got = verts.shape if isinstance(verts, np.ndarray) else type(verts).__name__
        raise ValueError(f"verts must be an array of shape (V, 3), got {got}")
    if not np.isfinite(verts).all():
        raise ValueError("verts contains NaN or infinite values")
    v = np.ascontiguousarray(verts, dtype=np.float64)
    if faces is None:
        return v, None
    if not isinstance(faces, np.ndarray) or faces.ndim != 2 or faces.shape[1] != 3:
        got = faces.shape if isinstance(faces, np.ndarray) else type(faces).__name__
        raise ValueError(f"faces must be an integer array of shape (F, 3), got {got}")
    if not np.issubdtype(faces.dtype, np.integer):
        raise ValueError(f"faces must hold integers, got dtype {faces.dtype}")
    f = np.ascontiguousarray(faces, dtype=np.int64)
    if f.size and (f.min() < 0 or f.max() >= len(v)):
        raise ValueError(f"faces index vertices outside [0, {len(v)}): {f.min()}..{f.max()}")
    return v, f


def _as_sources(sources: np.ndarray | Tensor, n_verts: int) -> np.ndarray:
    if isinstance(sources, Tensor):
        sources = sources.detach().cpu().numpy()
    s = np.asarray(sources)
    if s.ndim != 1 or s.size == 0 or not np.issubdtype(s.dtype, np.integer):
        raise ValueError(f"sources must be a non-empty 1-D integer array, got {s.shape} {s.dtype}")
    if s.min() < 0 or s.max() >= n_verts:
        raise ValueError(f"sources index vertices outside [0, {n_verts}): {s.min()}..{s.max()}")
    return s.astype(np.int64)


# ----------------------------------------------------------------------------- graphs


def augmented_edge_graph(
    verts: Float[np.ndarray, "V 3"] | Float[Tensor, "V 3"],
    faces: Int[np.ndarray, "F 3"] | Int[Tensor, "F 3"],
    *,
    opposite_links: bool = True,
    rings: int = 1,
) -> sp.csr_matrix:
    """Symmetric sparse graph: mesh edges + (optionally) opposite-corner links, Euclidean
    lengths. Duplicate pairs keep their shortest length.

    ``rings > 1`` also links every vertex to all vertices within that many topological rings
    (straight-line length). Longer links let shortest paths leave the edge directions, which
    cuts the metric's anisotropy: on an icosphere with 256 nodes the 4-nearest-node sets
    match exact great-circle ones for 84 % (edges + opposite corners), 95 % (2 rings) and
    98 % (3 rings) of vertices. Links stay on the mesh's topology, so parts that are close
    in space but far along the surface stay far.
    """
    v, f = _as_arrays(verts, faces)
    assert f is not None
    if not isinstance(rings, int) or rings < 1:
        raise ValueError(f"rings must be an integer >= 1, got {rings!r}")
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=0)
    if rings > 1 and len(f):
        n = len(v)
        a = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
        a = ((a + a.T) > 0).astype(np.float32)
        reach = a
        for _ in range(rings - 1):
            reach = ((reach @ a + reach) > 0).astype(np.float32)
        r = reach.tocoo()
        e = np.concatenate([e, np.stack([r.row, r.col], axis=1).astype(np.int64)], axis=0)
    if opposite_links and len(f):
        inner, pairs = edge_face_adjacency(f)
        if len(inner):
            fa, fb = f[pairs[:, 0]], f[pairs[:, 1]]
            opp_a = fa.sum(1) - inner.sum(1)
            opp_b = fb.sum(1) - inner.sum(1)
            e = np.concatenate([e, np.stack([opp_a, opp_b], axis=1)], axis=0)
    e = e[e[:, 0] != e[:, 1]]
    e = np.sort(e, axis=1)
    w = np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)
    order = np.lexsort((w, e[:, 1], e[:, 0]))
    e, w = e[order], w[order]
    first = np.ones(len(e), dtype=bool)
    first[1:] = np.any(e[1:] != e[:-1], axis=1)
    e, w = e[first], w[first]
    # zero-length edges would vanish from a sparse matrix: keep them as tiny lengths
    w = np.maximum(w, 1e-12)
    n = len(v)
    rows = np.concatenate([e[:, 0], e[:, 1]])
    cols = np.concatenate([e[:, 1], e[:, 0]])
    return sp.csr_matrix((np.concatenate([w, w]), (rows, cols)), shape=(n, n))


def component_labels(faces: np.ndarray | Tensor, n_verts: int) -> np.ndarray:
    """Connected component id per vertex (vertices in no face get their own component)."""
    _, f = _as_arrays(np.zeros((n_verts, 3)), faces)
    assert f is not None
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]]], axis=0)
    g = sp.csr_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_verts, n_verts))
    return connected_components(g, directed=False)[1]


# ------------------------------------------------------------------- full distance fields


def dijkstra_distances(
    verts: Float[np.ndarray, "V 3"] | Float[Tensor, "V 3"],
    faces: Int[np.ndarray, "F 3"] | Int[Tensor, "F 3"],
    sources: Int[np.ndarray, " S"] | Int[Tensor, " S"],
    *,
    limit: float = np.inf,
    opposite_links: bool = True,
    rings: int = DIJKSTRA_RINGS,
) -> Float[np.ndarray, "S V"]:
    """Graph distances from each source to every vertex (inf beyond ``limit``)."""
    v, f = _as_arrays(verts, faces)
    src = _as_sources(sources, len(v))
    g = augmented_edge_graph(v, f, opposite_links=opposite_links, rings=rings)
    return dijkstra(g, directed=True, indices=src, limit=limit)


class _HeatSolvers:
    """One potpourri3d heat solver per connected component that holds a source."""

    def __init__(
        self, v: np.ndarray, f: np.ndarray, sources: np.ndarray, t_coef: float, robust: bool
    ) -> None:
        import potpourri3d as pp3d

        self.n = len(v)
        self.labels = component_labels(f, len(v))
        face_label = self.labels[f[:, 0]] if len(f) else np.zeros(0, dtype=np.int64)
        self.solvers: dict[int, tuple] = {}
        for c in np.unique(self.labels[sources]):
            fc = f[face_label == c]
            if len(fc) == 0:
                continue  # an isolated vertex: reaches nothing but itself
            vid = np.unique(fc)
            local = np.full(len(v), -1, dtype=np.int64)
            local[vid] = np.arange(len(vid))
            solver = pp3d.MeshHeatMethodDistanceSolver(
                v[vid], local[fc], t_coef=t_coef, use_robust=robust
            )
            self.solvers[int(c)] = (solver, vid, local)

    def distance(self, s: int) -> np.ndarray:
        out = np.full(self.n, np.inf)
        entry = self.solvers.get(int(self.labels[s]))
        if entry is None:
            out[s] = 0.0
            return out
        solver, vid, local = entry
        out[vid] = np.maximum(solver.compute_distance(int(local[s])), 0.0)
        return out


def heat_distances(
    verts: Float[np.ndarray, "V 3"] | Float[Tensor, "V 3"],
    faces: Int[np.ndarray, "F 3"] | Int[Tensor, "F 3"],
    sources: Int[np.ndarray, " S"] | Int[Tensor, " S"],
    *,
    t_coef: float = 1.0,
    robust: bool = True,
) -> Float[np.ndarray, "S V"]:
    """Heat-method geodesic distances from each source (inf on other components)."""
    v, f = _as_arrays(verts, faces)
    assert f is not None
    src = _as_sources(sources, len(v))
    if not t_coef > 0:
        raise ValueError(f"t_coef must be > 0, got {t_coef!r}")
    hs = _HeatSolvers(v, f, src, t_coef, robust)
    return np.stack([hs.distance(int(s)) for s in src])


def euclidean_distances(
    verts: Float[np.ndarray, "V 3"] | Float[Tensor, "V 3"],
    sources: Int[np.ndarray, " S"] | Int[Tensor, " S"],
) -> Float[np.ndarray, "S V"]:
    """Straight-line distances from each source vertex to every vertex."""
    v, _ = _as_arrays(verts, None)
    src = _as_sources(sources, len(v))
    return np.linalg.norm(v[src][:, None, :] - v[None, :, :], axis=-1)


# ------------------------------------------------------------------ k nearest sources


@dataclass(frozen=True)
class NearestSources:
    """Per vertex, the k nearest sources by a metric, nearest first.

    ``index`` points into the ``sources`` array given (not into the vertices).
    ``fallback`` marks vertices whose neighbours came from Euclidean distance because the
    surface metric could not reach k sources from them.
    """

    index: Int[np.ndarray, "V k"]
    distance: Float[np.ndarray, "V k"]
    fallback: np.ndarray  # bool [V]
    backend: str


def _merge(
    best_d: np.ndarray, best_i: np.ndarray, block: np.ndarray, ids: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """Keep the k smallest of (best, block.T) per vertex. block: [C, V], ids: [C]."""
    d = np.concatenate([best_d, block.T], axis=1)
    i = np.concatenate([best_i, np.broadcast_to(ids, (d.shape[0], len(ids)))], axis=1)
    part = np.argpartition(d, k - 1, axis=1)[:, :k]
    return np.take_along_axis(d, part, 1), np.take_along_axis(i, part, 1)


def _sort_rows(d: np.ndarray, i: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Sort each row by (distance, index) so ties break the same way everywhere."""
    o1 = np.argsort(i, axis=1, kind="stable")
    d1, i1 = np.take_along_axis(d, o1, 1), np.take_along_axis(i, o1, 1)
    order = np.argsort(d1, axis=1, kind="stable")
    return np.take_along_axis(d1, order, 1), np.take_along_axis(i1, order, 1)


def _knn_blocks(n: int, k: int, blocks) -> tuple[np.ndarray, np.ndarray]:
    best_d = np.full((n, k), np.inf)
    best_i = np.full((n, k), -1, dtype=np.int64)
    for block, ids in blocks:
        best_d, best_i = _merge(best_d, best_i, block, ids, k)
    return best_d, best_i


def _nearest_dijkstra(
    v: np.ndarray, f: np.ndarray, src: np.ndarray, k: int, radius_factor: float
) -> tuple[np.ndarray, np.ndarray]:
    n = len(v)
    g = augmented_edge_graph(v, f, rings=DIJKSTRA_RINGS)
    d_cov, _ = cKDTree(v[src]).query(v, k=1)
    radius = radius_factor * max(float(d_cov.max()), 1e-12)

    def blocks(limit: float):
        for c0 in range(0, len(src), _CHUNK):
            ids = np.arange(c0, min(c0 + _CHUNK, len(src)))
            yield dijkstra(g, directed=True, indices=src[ids], limit=limit), ids

    # Exact for every vertex with >= k sources inside the radius. While many vertices
    # miss out (few sources, k close to their count), grow the radius of the source-side
    # searches; search the last few from their own side (the graph is symmetric).
    lim = radius
    while True:
        best_d, best_i = _knn_blocks(n, k, blocks(lim))
        todo = np.flatnonzero(~np.isfinite(best_d[:, -1]))
        if len(todo) <= len(src) or not np.isfinite(lim):
            break
        lim = lim * 4.0 if lim < 1e3 * radius else np.inf
    while len(todo):
        lim = lim * 2.0 if np.isfinite(lim) and lim < 1e3 * radius else np.inf
        for c0 in range(0, len(todo), _CHUNK):
            rows = todo[c0 : c0 + _CHUNK]
            dv = dijkstra(g, directed=True, indices=rows, limit=lim)[:, src]  # [C, S]
            part = np.argpartition(dv, k - 1, axis=1)[:, :k]
            best_d[rows] = np.take_along_axis(dv, part, 1)
            best_i[rows] = part
        todo = todo[~np.isfinite(best_d[todo, -1])]
        if not np.isfinite(lim):
            break
    return best_d, best_i


def _nearest_heat(
    v: np.ndarray, f: np.ndarray, src: np.ndarray, k: int, t_coef: float, robust: bool
) -> tuple[np.ndarray, np.ndarray]:
    hs = _HeatSolvers(v, f, src, t_coef, robust)

    def blocks():
        for c0 in range(0, len(src), _CHUNK):
            ids = np.arange(c0, min(c0 + _CHUNK, len(src)))
            yield np.stack([hs.distance(int(src[j])) for j in ids]), ids

    return _knn_blocks(len(v), k, blocks())


def nearest_sources(
    verts: Float[np.ndarray, "V 3"] | Float[Tensor, "V 3"],
    faces: Int[np.ndarray, "F 3"] | Int[Tensor, "F 3"],
    sources: Int[np.ndarray, " S"] | Int[Tensor, " S"],
    k: int,
    *,
    backend: DistanceBackend = "heat",
    heat_t_coef: float = 1.0,
    heat_robust: bool = True,
    dijkstra_radius_factor: float = 3.0,
) -> NearestSources:
    """The ``k`` nearest sources of every vertex by the chosen metric, nearest first.

    ``heat_t_coef`` scales the heat method's diffusion time (t = coef * mean edge length²;
    smaller is sharper but noisier). ``dijkstra_radius_factor`` sets the first search radius
    in units of the sources' Euclidean covering radius (only speed depends on it).
    """
    v, f = _as_arrays(verts, faces)
    assert f is not None
    src = _as_sources(sources, len(v))
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or k < 1:
        raise ValueError(f"k must be a positive integer, got {k!r}")
    if k > len(src):
        raise ValueError(f"k must be <= the number of sources ({len(src)}), got {k}")
    if not dijkstra_radius_factor > 0:
        raise ValueError(f"dijkstra_radius_factor must be > 0, got {dijkstra_radius_factor!r}")
    if not heat_t_coef > 0:
        raise ValueError(f"heat_t_coef must be > 0, got {heat_t_coef!r}")
    match backend:
        case "heat":
            d, i = _nearest_heat(v, f, src, k, heat_t_coef, heat_robust)
        case "dijkstra":
            d, i = _nearest_dijkstra(v, f, src, k, dijkstra_radius_factor)
        case "euclidean":
            d, i = cKDTree(v[src]).query(v, k=k)
            d, i = d.reshape(len(v), k), i.reshape(len(v), k).astype(np.int64)
        case _:
            raise ValueError(f"backend must be 'heat', 'dijkstra' or 'euclidean', got {backend!r}")
    fallback = ~np.isfinite(d[:, -1])
    if fallback.any():
        log.warning(
            "nearest_sources(%s): %d of %d vertices reach fewer than %d sources along the "
            "surface; using Euclidean neighbours for them",
            backend,
            int(fallback.sum()),
            len(v),
            k,
        )
        de, ie = cKDTree(v[src]).query(v[fallback], k=k)
        d[fallback] = de.reshape(-1, k)
        i[fallback] = ie.reshape(-1, k)
    d, i = _sort_rows(d, i)
    return NearestSources(index=i.astype(np.int64), distance=d, fallback=fallback, backend=backend)
