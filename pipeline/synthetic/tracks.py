"""Ground-truth 2D tracks of surface points through an animated mesh, with visibility.

A track starts at a seed pixel position in one frame: the front-most surface point seen
there (a face and its barycentrics, found exactly at the sub-pixel position with the
rasterizer's arithmetic). The point then moves with the mesh (fixed face and barycentrics,
the same topology in every frame) and is projected with the camera in every frame.

Visibility in frame t: the point projects inside the image, its face is front-facing, and
no surface lies in front of it at its exact projected position: depth <= front-most depth
there + ``depth_tol``. The front-most depth is found like a z-buffer sample, but at the
point's own sub-pixel position rather than at the centre of its pixel: at a grazing angle
the surface depth changes by more than any sensible tolerance within half a pixel, so a
pixel-centre z-buffer would hide front points near silhouettes. At the exact position the
point's own face gives its depth back to rounding, so the tolerance only has to absorb
float rounding and ties on shared edges; the default, 1e-3 x the bounding-box diagonal of
the seed frame (about 1 mm for a 1 m object), is far above rounding (~1e-7 relative) and
far below any gap between distinct surfaces in our scenes (>= 0.02).

Pixel convention as in ``raster``: pixel (i, j) covers [j, j+1) x [i, i+1) and its centre
is (j + 0.5, i + 0.5); x to the right, y down. A seed at a pixel centre hits the same face
as ``rasterize(..., supersample=1)`` there.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import torch

from pipeline.conventions import OrbitCamera
from pipeline.synthetic.errors import SyntheticError
from pipeline.synthetic.raster import NEAR, project_to_samples

TILE = 8  # pixels per side of the screen tiles that bin the faces for point queries


@dataclass(frozen=True)
class SurfaceTracks:
    """Tracks of M surface points over T frames.

    Seeds that hit no surface have ``face`` -1, NaN ``xy`` / ``depth`` / ``bary`` and are
    never visible.
    """

    xy: np.ndarray  # float64 [T, M, 2] pixel coordinates (centres at integer + 0.5)
    visible: np.ndarray  # bool [T, M]
    face: np.ndarray  # int64 [M] face of the seed hit (-1: the seed missed the mesh)
    bary: np.ndarray  # float64 [M, 3] barycentrics of the point in its face (3D, not screen)
    depth: np.ndarray  # float64 [T, M] camera depth (camera-space z) of the point


@numba.njit(cache=True, nogil=True)
def _bin_faces(xy, z, faces, width, height, near, tile):  # pragma: no cover - compiled
    """Faces binned by the screen tiles their bounding box touches (CSR, face order kept)."""
    tw = (width + tile - 1) // tile
    th = (height + tile - 1) // tile
    nf = faces.shape[0]
    lo = np.full((nf, 4), -1, dtype=np.int64)  # tx0, tx1, ty0, ty1
    counts = np.zeros(tw * th + 1, dtype=np.int64)
    for f in range(nf):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        if z[i0] <= near or z[i1] <= near or z[i2] <= near:
            continue
        x0, x1, x2 = xy[i0, 0], xy[i1, 0], xy[i2, 0]
        y0, y1, y2 = xy[i0, 1], xy[i1, 1], xy[i2, 1]
        xmin, xmax = min(x0, x1, x2), max(x0, x1, x2)
        ymin, ymax = min(y0, y1, y2), max(y0, y1, y2)
        if not (np.isfinite(xmin) and np.isfinite(xmax) and np.isfinite(ymin)):
            continue
        if not np.isfinite(ymax) or xmax < 0 or ymax < 0 or xmin > width or ymin > height:
            continue
        tx0 = max(int(math.floor(xmin / tile)), 0)
        tx1 = min(int(math.floor(xmax / tile)), tw - 1)
        ty0 = max(int(math.floor(ymin / tile)), 0)
        ty1 = min(int(math.floor(ymax / tile)), th - 1)
        lo[f, 0], lo[f, 1], lo[f, 2], lo[f, 3] = tx0, tx1, ty0, ty1
        for ty in range(ty0, ty1 + 1):
            for tx in range(tx0, tx1 + 1):
                counts[ty * tw + tx + 1] += 1
    start = np.cumsum(counts)
    fill = start[:-1].copy()
    items = np.empty(start[-1], dtype=np.int64)
    for f in range(nf):
        if lo[f, 0] < 0:
            continue
        for ty in range(lo[f, 2], lo[f, 3] + 1):
            for tx in range(lo[f, 0], lo[f, 1] + 1):
                k = ty * tw + tx
                items[fill[k]] = f
                fill[k] += 1
    return start, items


@numba.njit(cache=True, nogil=True)
def _query_kernel(xy, z, faces, pts, start, items, width, height, tile):  # pragma: no cover
    """Front-most face at each point [M, 2] (screen units): face id, bary, depth.

    Same arithmetic and tie rule as ``raster._rasterize_kernel`` (edges inside, equal
    depths to the lower face index), evaluated at arbitrary positions.
    """
    m = pts.shape[0]
    tw = (width + tile - 1) // tile
    th = (height + tile - 1) // tile
    face_id = np.full(m, -1, dtype=np.int64)
    bary = np.zeros((m, 3))
    depth = np.full(m, np.inf)
    for q in range(m):
        cx, cy = pts[q, 0], pts[q, 1]
        if not (cx >= 0.0 and cx < width and cy >= 0.0 and cy < height):
            continue
        tx = min(int(cx // tile), tw - 1)
        ty = min(int(cy // tile), th - 1)
        k = ty * tw + tx
        for r in range(start[k], start[k + 1]):
            f = items[r]
            i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
            z0, z1, z2 = z[i0], z[i1], z[i2]
            x0, y0 = xy[i0, 0], xy[i0, 1]
            x1, y1 = xy[i1, 0], xy[i1, 1]
            x2, y2 = xy[i2, 0], xy[i2, 1]
            area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
            if area == 0.0 or not np.isfinite(area):
                continue
            inv_area = 1.0 / area
            e0 = ((x2 - x1) * (cy - y1) - (y2 - y1) * (cx - x1)) * inv_area
            e1 = ((x0 - x2) * (cy - y2) - (y0 - y2) * (cx - x2)) * inv_area
            e2 = ((x1 - x0) * (cy - y0) - (y1 - y0) * (cx - x0)) * inv_area
            if e0 < 0.0 or e1 < 0.0 or e2 < 0.0:
                continue
            w0, w1, w2 = e0 / z0, e1 / z1, e2 / z2
            d = 1.0 / (w0 + w1 + w2)
            if d < depth[q]:
                depth[q] = d
                face_id[q] = f
                bary[q, 0] = w0 * d
                bary[q, 1] = w1 * d
                bary[q, 2] = w2 * d
    return face_id, bary, depth


def front_surface_at(
    verts: np.ndarray, faces: np.ndarray, camera: OrbitCamera, points_xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The front-most surface at pixel positions [M, 2]: (face int64 [M] (-1: none),
    perspective-correct barycentrics [M, 3], camera depth [M] (inf: none)).

    Equals ``rasterize(verts, faces, camera, supersample=1)`` at pixel centres.
    """
    v = np.ascontiguousarray(verts, dtype=np.float64)
    f = np.ascontiguousarray(faces, dtype=np.int64)
    xy, z = project_to_samples(v, camera, 1)
    xy, z = np.ascontiguousarray(xy), np.ascontiguousarray(z)
    start, items = _bin_faces(xy, z, f, camera.width, camera.height, NEAR, TILE)
    pts = np.ascontiguousarray(points_xy, dtype=np.float64)
    return _query_kernel(xy, z, f, pts, start, items, camera.width, camera.height, TILE)


def _verts_frames(verts) -> np.ndarray:
    if isinstance(verts, torch.Tensor):
        verts = verts.detach().cpu().numpy()
    if not isinstance(verts, np.ndarray):
        raise SyntheticError(
            f"verts must be a numpy array or torch.Tensor, got {type(verts).__name__}"
        )
    if verts.ndim != 3 or verts.shape[2] != 3 or verts.shape[0] < 1:
        raise SyntheticError(f"verts must have shape (T >= 1, V, 3), got {tuple(verts.shape)}")
    v = verts.astype(np.float64)
    if not np.isfinite(v).all():
        raise SyntheticError("verts contains NaN or infinite values")
    return v


def surface_tracks(
    verts,
    faces,
    camera: OrbitCamera,
    seeds_xy,
    *,
    frames_to_seed: int = 0,
    depth_tol: float | None = None,
) -> SurfaceTracks:
    """Track the surface points seen at ``seeds_xy`` in frame ``frames_to_seed`` over all frames.

    verts: [T, V, 3] (numpy or torch) with fixed topology ``faces`` [F, 3]; seeds_xy: [M, 2]
    pixel coordinates (x right, y down, pixel centres at integer + 0.5) in the seed frame.
    ``depth_tol`` (world units) defaults to 1e-3 x the seed frame's bounding-box diagonal.
    """
    v = _verts_frames(verts)
    if isinstance(faces, torch.Tensor):
        faces = faces.detach().cpu().numpy()
    f = np.asarray(faces)
    if f.ndim != 2 or f.shape[1] != 3 or not np.issubdtype(f.dtype, np.integer):
        raise SyntheticError(f"faces must be an integer array of shape (F, 3), got {f.shape}")
    f = f.astype(np.int64)
    if f.size and (f.min() < 0 or f.max() >= v.shape[1]):
        raise SyntheticError(f"faces index vertices outside [0, {v.shape[1]})")
    if not isinstance(camera, OrbitCamera):
        raise SyntheticError(f"camera must be an OrbitCamera, got {type(camera).__name__}")
    if isinstance(seeds_xy, torch.Tensor):
        seeds_xy = seeds_xy.detach().cpu().numpy()
    seeds = np.asarray(seeds_xy, dtype=np.float64)
    if seeds.ndim != 2 or seeds.shape[1] != 2 or not np.isfinite(seeds).all():
        raise SyntheticError(f"seeds_xy must be finite with shape (M, 2), got {seeds.shape}")
    T = v.shape[0]
    k = frames_to_seed
    if isinstance(k, bool) or not isinstance(k, int | np.integer) or not 0 <= k < T:
        raise SyntheticError(f"frames_to_seed must be an int in [0, {T}), got {k!r}")
    if depth_tol is None:
        depth_tol = 1e-3 * float(np.linalg.norm(v[k].max(0) - v[k].min(0)))
    elif not (depth_tol >= 0 and math.isfinite(depth_tol)):
        raise SyntheticError(f"depth_tol must be a finite number >= 0, got {depth_tol!r}")

    face, bary, _ = front_surface_at(v[k], f, camera, seeds)
    hit = face >= 0
    bary = np.where(hit[:, None], bary, np.nan)
    M = seeds.shape[0]
    xy = np.full((T, M, 2), np.nan)
    depth = np.full((T, M), np.nan)
    visible = np.zeros((T, M), dtype=bool)
    tri_idx = f[face[hit]]  # [Mh, 3]
    b = bary[hit]
    eye = camera.position
    for t in range(T):
        tri = v[t][tri_idx]  # [Mh, 3, 3]
        p = np.einsum("mk,mkc->mc", b, tri)
        pxy, pz = project_to_samples(p, camera, 1)
        xy[t, hit], depth[t, hit] = pxy, pz
        normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        front = np.einsum("mc,mc->m", normal, eye[None] - p) > 0
        inside = (pxy[:, 0] >= 0) & (pxy[:, 0] < camera.width)
        inside &= (pxy[:, 1] >= 0) & (pxy[:, 1] < camera.height)
        _, _, zfront = front_surface_at(v[t], f, camera, pxy)
        visible[t, hit] = inside & front & (pz > NEAR) & (pz <= zfront + depth_tol)
    return SurfaceTracks(xy=xy, visible=visible, face=face, bary=bary, depth=depth)


def seed_grid(mask, stride: int) -> np.ndarray:
    """Pixel centres (x, y) [M, 2] float64 of a regular grid inside ``mask`` [H, W].

    Grid pixels are (i, j) = (stride // 2 + a * stride, stride // 2 + b * stride); those with
    ``mask[i, j]`` are returned in row-major order as (j + 0.5, i + 0.5).
    """
    if isinstance(mask, torch.Tensor):
        mask = mask.detach().cpu().numpy()
    m = np.asarray(mask)
    if m.ndim != 2:
        raise SyntheticError(f"mask must have shape (H, W), got {m.shape}")
    if isinstance(stride, bool) or not isinstance(stride, int | np.integer) or stride < 1:
        raise SyntheticError(f"stride must be a positive int, got {stride!r}")
    o = stride // 2
    sub = m[o::stride, o::stride].astype(bool)
    i, j = np.nonzero(sub)
    return np.stack([o + j * stride + 0.5, o + i * stride + 0.5], 1).astype(np.float64)
