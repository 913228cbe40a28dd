"""Mesh <-> image through a camera: silhouettes and colours sampled at projected vertices.

Pixel convention as in ``pipeline.conventions.cameras``: pixel (i, j) (row, column) has its
centre at (u, v) = (j + 0.5, i + 0.5).
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from pipeline.conventions.cameras import OrbitCamera


def project_np(verts: np.ndarray, camera: OrbitCamera) -> tuple[np.ndarray, np.ndarray]:
    """World points [V, 3] -> (pixel coords [V, 2], camera depth [V]) in float64."""
    v = np.asarray(verts, dtype=np.float64)
    if v.ndim != 2 or v.shape[1] != 3:
        raise ValueError(f"verts must have shape (V, 3), got {v.shape}")
    M = camera.viewmat
    K = camera.K
    cam = v @ M[:3, :3].T + M[:3, 3]
    z = cam[:, 2]
    safe = np.where(np.abs(z) < 1e-12, 1e-12, z)
    uv = np.stack([K[0, 0] * cam[:, 0] / safe + K[0, 2], K[1, 1] * cam[:, 1] / safe + K[1, 2]], 1)
    return uv, z


def mesh_silhouette(verts: np.ndarray, faces: np.ndarray, camera: OrbitCamera) -> np.ndarray:
    """Boolean [H, W] mask of the pixels whose centres lie inside a projected triangle
    (edge-function test per triangle over its pixel bounding box; ties count as inside)."""
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
    uv, z = project_np(verts, camera)
    H, W = camera.height, camera.width
    out = np.zeros((H, W), bool)
    tris = uv[f[(z[f] > 0).all(axis=1)]]  # [F, 3, 2]
    lo = np.clip(np.floor(tris.min(1) - 0.5).astype(np.int64), 0, [W - 1, H - 1])
    hi = np.clip(np.ceil(tris.max(1) - 0.5).astype(np.int64), -1, [W - 1, H - 1])
    for t, (x0, y0), (x1, y1) in zip(tris, lo, hi):
        if x1 < x0 or y1 < y0:
            continue
        px = np.arange(x0, x1 + 1) + 0.5
        py = np.arange(y0, y1 + 1)[:, None] + 0.5
        inside = None
        area = (t[1, 0] - t[0, 0]) * (t[2, 1] - t[0, 1]) - (t[1, 1] - t[0, 1]) * (t[2, 0] - t[0, 0])
        if area == 0:
            continue
        for k in range(3):
            a, b = t[k], t[(k + 1) % 3]
            e = (b[0] - a[0]) * (py - a[1]) - (b[1] - a[1]) * (px - a[0])
            e = e * np.sign(area) >= 0
            inside = e if inside is None else inside & e
        out[y0 : y1 + 1, x0 : x1 + 1] |= inside
    return out


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    a, b = np.asarray(a, bool), np.asarray(b, bool)
    if a.shape != b.shape:
        raise ValueError(f"masks must have the same shape, got {a.shape} and {b.shape}")
    union = np.logical_or(a, b).sum()
    return 1.0 if union == 0 else float(np.logical_and(a, b).sum() / union)


def extend_foreground(image: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Copy of ``image`` where each background pixel takes its nearest foreground colour."""
    m = np.asarray(mask) > 0.5
    if m.shape != image.shape[:2]:
        raise ValueError(f"mask shape {m.shape} does not match image {image.shape[:2]}")
    if not m.any():
        return image.copy()
    _, (iy, ix) = ndimage.distance_transform_edt(~m, return_indices=True)
    return image[iy, ix]


def sample_vertex_colors(
    verts: np.ndarray, camera: OrbitCamera, image: np.ndarray, mask: np.ndarray | None = None
) -> np.ndarray:
    """Colour [V, 3] of each vertex from the pixel it projects to (bilinear).

    With a mask, colours come only from foreground pixels (background pixels are replaced by
    their nearest foreground colour first), so rim vertices do not pick up the background.
    Vertices hidden behind the front surface get the colour of the front point on the same
    ray: a mirrored fill that is exact for the symmetric inflated meshes.
    """
    img = np.asarray(image, dtype=np.float32)
    if img.ndim != 3 or img.shape[2] != 3:
        raise ValueError(f"image must have shape (H, W, 3), got {img.shape}")
    if img.shape[:2] != (camera.height, camera.width):
        raise ValueError(
            f"image is {img.shape[1]}x{img.shape[0]} but the camera is "
            f"{camera.width}x{camera.height}"
        )
    if mask is not None:
        img = extend_foreground(img, mask)
    uv, _ = project_np(verts, camera)
    x = np.clip(uv[:, 0] - 0.5, 0, img.shape[1] - 1)
    y = np.clip(uv[:, 1] - 0.5, 0, img.shape[0] - 1)
    out = np.stack([ndimage.map_coordinates(img[..., c], [y, x], order=1) for c in range(3)], 1)
    return np.clip(out, 0.0, 1.0)
