"""Coarse mesh by silhouette inflation: a closed, outward-oriented mesh from one mask.

Steps: signed distance d to the silhouette boundary (pixels) -> height field
``h = inflation * sqrt(d * d_max)`` inside (the steep rim makes the silhouette the contour
generator) -> the closed volume ``|z| < h(u, v)`` (front mirrored to the back), written as
the implicit ``d - z^2 / (inflation^2 d_max) > 0`` and sampled on a
grid of ``grid`` cells across the object -> marching cubes (scikit-image) -> unprojection
from the camera -> Taubin smoothing -> quadric decimation -> outward CCW faces.

Unprojection keeps the silhouette exact under perspective: a grid point (u, v, z) maps to
the world point on the ray through pixel (u, v) whose distance from the camera is
``D - z * D / f`` (``D`` camera distance, ``f`` focal length in px: one pixel at the
origin's depth spans ``D / f`` world units), so z = 0 is the plane through the origin and
positive z points towards the camera.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
from scipy import ndimage

from pipeline.conventions.cameras import OrbitCamera
from pipeline.geometry import remesh

log = logging.getLogger(__name__)


class InflateError(ValueError):
    """The silhouette cannot be inflated (empty, or too small for the grid)."""


@dataclass(frozen=True)
class InflateResult:
    verts: np.ndarray  # float64 [V, 3], world frame
    faces: np.ndarray  # int64 [F, 3], CCW seen from outside
    info: dict = field(default_factory=dict)


def signed_distance_2d(mask: np.ndarray) -> np.ndarray:
    """Signed distance (px) to the boundary between foreground and background pixels:
    positive inside, negative outside, about zero on the boundary."""
    m = np.asarray(mask, dtype=bool)
    inside = ndimage.distance_transform_edt(m)
    outside = ndimage.distance_transform_edt(~m)
    return np.where(m, inside - 0.5, 0.5 - outside).astype(np.float64)


def height_field(mask: np.ndarray, inflation: float = 1.0) -> np.ndarray:
    """``inflation * sqrt(d * d_max)`` inside the silhouette, the (negative) signed distance
    outside, so the zero level of ``field - |z|`` is the inflated surface."""
    sd = signed_distance_2d(mask)
    dmax = float(sd.max())
    if dmax <= 0:
        raise InflateError("mask is empty")
    h = inflation * np.sqrt(np.clip(sd, 0.0, None) * dmax)
    return np.where(sd > 0, h, sd)


def _keep_main_regions(m: np.ndarray, min_fraction: float = 0.01) -> np.ndarray:
    lab, n = ndimage.label(m)
    if n <= 1:
        return m
    sizes = ndimage.sum_labels(np.ones_like(lab), lab, index=np.arange(1, n + 1))
    keep = np.flatnonzero(sizes >= min_fraction * sizes.sum()) + 1
    return np.isin(lab, keep)


def unproject_grid(
    u: np.ndarray, v: np.ndarray, z_px: np.ndarray, camera: OrbitCamera
) -> np.ndarray:
    """Pixel (u, v) plus an offset z_px (pixels at the origin's depth, + towards the camera)
    -> world points [N, 3]."""
    f = camera.focal
    D = camera.distance
    zc = D - z_px * (D / f)
    xc = (u - camera.width / 2) / f * zc
    yc = (v - camera.height / 2) / f * zc
    cam = np.stack([xc, yc, zc, np.ones_like(zc)], axis=1)
    return (cam @ camera.c2w.T)[:, :3]


def inflate_silhouette(
    mask: np.ndarray,
    camera: OrbitCamera,
    *,
    grid: int = 112,
    inflation: float = 1.0,
    smooth_iters: int = 12,
    target_faces: int = 4000,
    decimation: remesh.DecimationMethod = "shortest_edge",
) -> InflateResult:
    """Watertight outward mesh whose projection through ``camera`` covers ``mask``."""
    from skimage import measure

    m = np.asarray(mask)
    if m.ndim != 2:
        raise ValueError(f"mask must be a 2D array, got shape {m.shape}")
    if m.shape != (camera.height, camera.width):
        raise ValueError(
            f"mask is {m.shape[1]}x{m.shape[0]} but the camera is {camera.width}x{camera.height}"
        )
    if grid < 8:
        raise ValueError(f"grid must be >= 8, got {grid}")
    if not inflation > 0:
        raise ValueError(f"inflation must be > 0, got {inflation}")
    t0 = time.perf_counter()
    m = _keep_main_regions(m > 0.5)
    if m.sum() < 9:
        raise InflateError(f"mask has only {int(m.sum())} foreground pixels")
    sd = signed_distance_2d(m)
    dmax = float(sd.max())

    ys, xs = np.nonzero(m)
    x0, x1, y0, y1 = xs.min(), xs.max() + 1, ys.min(), ys.max() + 1
    cell = max(x1 - x0, y1 - y0) / float(grid)
    pad = 2.5 * cell
    us = np.arange(x0 - pad, x1 + pad + cell, cell)  # pixel-coordinate sample positions
    vs = np.arange(y0 - pad, y1 + pad + cell, cell)
    V, U = np.meshgrid(vs, us, indexing="ij")
    sd_grid = ndimage.map_coordinates(sd, [V - 0.5, U - 0.5], order=1, mode="nearest")
    zmax = inflation * dmax + 2.5 * cell
    zs = np.arange(-zmax, zmax + cell, cell)
    # |z| < h = a sqrt(sd dmax)  <=>  sd - z^2 / (a^2 dmax) > 0; this form is linear in sd,
    # so marching cubes places the rim as accurately as the 2D signed distance allows.
    vol = sd_grid[:, :, None] - (zs**2)[None, None, :] / (inflation**2 * dmax)
    vol = vol.astype(np.float32)
    vol[[0, -1]] = vol[:, [0, -1]] = vol[:, :, [0, -1]] = -cell  # closed at the grid edge
    t1 = time.perf_counter()
    mv, mf, _, _ = measure.marching_cubes(vol, 0.0, spacing=(cell, cell, cell))
    t2 = time.perf_counter()
    world = unproject_grid(us[0] + mv[:, 1], vs[0] + mv[:, 0], zs[0] + mv[:, 2], camera)
    faces = np.asarray(mf, dtype=np.int64)
    if remesh.signed_volume(world, faces) < 0:  # scikit-image's winding depends on axes
        faces = faces[:, ::-1].copy()
    world, faces = remesh.remove_unreferenced(world, faces)
    n_mc = len(faces)
    world = remesh.taubin_smooth(world, faces, iterations=smooth_iters)
    t3 = time.perf_counter()
    world, faces = remesh.decimate(world, faces, target_faces, decimation)
    t4 = time.perf_counter()
    faces = remesh.orient_outward(world, faces)
    info = {
        "cell_px": cell,
        "grid_shape": list(vol.shape),
        "marching_cubes_faces": n_mc,
        "faces": len(faces),
        "verts": len(world),
        "watertight": remesh.is_watertight(faces),
        "seconds": {
            "field": t1 - t0,
            "marching_cubes": t2 - t1,
            "smooth": t3 - t2,
            "decimate": t4 - t3,
            "total": time.perf_counter() - t0,
        },
    }
    log.debug("inflate: %s", info)
    return InflateResult(world, faces, info)
