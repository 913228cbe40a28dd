"""Exact closest points on triangle meshes (pure numpy/scipy).

:func:`closest_point_on_triangles` solves one point against one triangle per row (Ericson's
Voronoi-region test, vectorised); :func:`closest_surface_point` finds, for each query
point, the nearest point on a whole mesh (KD-tree candidates, each solved exactly) and
returns it as a :class:`SurfaceTie` (face, barycentrics, distance) that can be placed on
other vertex positions of the same mesh. A mesh without faces is :class:`EmptyMeshError`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


class EmptyMeshError(ValueError):
    """The mesh has no faces to tie points to."""


def closest_point_on_triangles(
    p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
) -> np.ndarray:
    """Barycentrics [N, 3] (of a, b, c) of the exact closest point to ``p`` on each triangle
    (a[i], b[i], c[i]); all [N, 3] float64. Ericson's Voronoi-region test (Real-Time Collision
    Detection, 5.1.5), vectorised; a degenerate triangle falls to an edge or vertex region."""
    p, a, b, c = (np.asarray(x, np.float64) for x in (p, a, b, c))
    ab, ac = b - a, c - a
    ap, bp, cp = p - a, p - b, p - c

    def dot(x, y):
        return np.einsum("ij,ij->i", x, y)

    d1, d2 = dot(ab, ap), dot(ac, ap)
    d3, d4 = dot(ab, bp), dot(ac, bp)
    d5, d6 = dot(ab, cp), dot(ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2

    def ratio(num, den):
        return num / np.where(den == 0, 1.0, den)

    n = len(p)
    # interior first, then the regions in reverse order of Ericson's tests, so that the
    # first test that holds wins
    den = va + vb + vc
    v, w = ratio(vb, den), ratio(vc, den)
    bary = np.stack([1 - v - w, v, w], axis=1)
    regions = [
        # edge BC
        (
            (va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0),
            lambda t: np.stack([np.zeros(n), 1 - t, t], 1),
            ratio(d4 - d3, (d4 - d3) + (d5 - d6)),
        ),
        # edge AC
        (
            (vb <= 0) & (d2 >= 0) & (d6 <= 0),
            lambda t: np.stack([1 - t, np.zeros(n), t], 1),
            ratio(d2, d2 - d6),
        ),
        # vertex C
        ((d6 >= 0) & (d5 <= d6), lambda t: np.tile([0.0, 0.0, 1.0], (n, 1)), None),
        # edge AB
        (
            (vc <= 0) & (d1 >= 0) & (d3 <= 0),
            lambda t: np.stack([1 - t, t, np.zeros(n)], 1),
            ratio(d1, d1 - d3),
        ),
        # vertex B
        ((d3 >= 0) & (d4 <= d3), lambda t: np.tile([0.0, 1.0, 0.0], (n, 1)), None),
        # vertex A
        ((d1 <= 0) & (d2 <= 0), lambda t: np.tile([1.0, 0.0, 0.0], (n, 1)), None),
    ]
    for mask, make, t in regions:
        bary = np.where(mask[:, None], make(t), bary)
    return bary


@dataclass(frozen=True)
class SurfaceTie:
    """Closest points on a triangle mesh: per query point its face, barycentrics and
    distance. ``at(verts)`` places the same surface points on other vertex positions."""

    face: np.ndarray  # [N] int64
    bary: np.ndarray  # [N, 3] float64
    distance: np.ndarray  # [N] float64
    faces: np.ndarray  # [F, 3] int64, the mesh's

    def at(self, verts: np.ndarray) -> np.ndarray:
        """The tied points on vertices ``verts`` [..., V, 3] -> [..., N, 3]."""
        tri = np.asarray(verts, np.float64)[..., self.faces[self.face], :]  # [..., N, 3, 3]
        return np.einsum("...nkd,nk->...nd", tri, self.bary)


def closest_surface_point(
    points: np.ndarray, verts: np.ndarray, faces: np.ndarray, chunk: int = 200_000
) -> SurfaceTie:
    """The exact closest point on the triangle mesh (``verts`` [V, 3], ``faces`` [F, 3]) to
    each of ``points`` [N, 3]. Candidates: every face whose centroid lies within
    (distance to the nearest mesh vertex) + (largest centroid-to-corner radius) of the
    point, which contains every face at least as close as that vertex; each candidate is
    solved exactly and the nearest kept (the lowest face index on a tie)."""
    from scipy.spatial import cKDTree

    pts = np.asarray(points, np.float64).reshape(-1, 3)
    v = np.asarray(verts, np.float64)
    f = np.asarray(faces, np.int64)
    if len(f) == 0:
        raise EmptyMeshError("the mesh has no faces to tie points to")
    tri = v[f]  # [F, 3, 3]
    centroid = tri.mean(1)
    radius = float(np.linalg.norm(tri - centroid[:, None], axis=-1).max())
    used = np.unique(f)
    ub, _ = cKDTree(v[used]).query(pts)
    cand = cKDTree(centroid).query_ball_point(pts, ub * (1 + 1e-9) + radius + 1e-12)
    counts = np.array([len(c) for c in cand], np.int64)
    qi = np.repeat(np.arange(len(pts)), counts)
    fi = np.concatenate([np.sort(np.asarray(c, np.int64)) for c in cand])
    best_d = np.full(len(pts), np.inf)
    best_f = np.zeros(len(pts), np.int64)
    best_b = np.zeros((len(pts), 3))
    for s in range(0, len(qi), chunk):
        q, fc = qi[s : s + chunk], fi[s : s + chunk]
        t = tri[fc]
        bary = closest_point_on_triangles(pts[q], t[:, 0], t[:, 1], t[:, 2])
        d = np.linalg.norm(np.einsum("nkd,nk->nd", t, bary) - pts[q], axis=1)
        # the nearest candidate per point, the first (lowest face) among equals
        order = np.lexsort((fc, d, q))
        q_o = q[order]
        first = np.ones(len(q_o), bool)
        first[1:] = q_o[1:] != q_o[:-1]
        sel = order[first]
        better = d[sel] < best_d[q[sel]]
        upd = sel[better]
        best_d[q[upd]], best_f[q[upd]], best_b[q[upd]] = d[upd], fc[upd], bary[upd]
    return SurfaceTie(best_f, best_b, best_d, f)
