"""A small triangle-mesh rasterizer for ground-truth renders (independent of pipeline.render).

Z-buffer, perspective-correct interpolation of vertex colours and vertex normals, Lambert
+ ambient shading from a light fixed to the camera, and anti-aliasing by supersampling
(``ss`` x ``ss`` samples per pixel, box filter), for any ``OrbitCamera`` or ``PinholeCamera``.

Conventions: pixel centres at integer + 0.5 (a sample of a supersampled pixel (i, j) sits
at (j + (b + 0.5) / ss, i + (a + 0.5) / ss)); a sample on a triangle edge counts as inside;
equal depths go to the lower face index. Triangles with a vertex closer than ``near`` to
the camera plane are skipped (no clipping: our objects sit 3.8 away). Faces seen from
behind are shaded with their normal flipped (two-sided lighting), so open surfaces render
too. Output is float32 RGBA with straight alpha: alpha = covered fraction of the samples,
RGB = mean shaded colour of the covered samples (0 where alpha = 0).

``rasterize`` (Numba, one thread) is the fast path; ``rasterize_reference`` (numpy, all
samples x all faces) is its slow twin, the spec the tests compare against.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

from pipeline.conventions import OrbitCamera, PinholeCamera
from pipeline.geometry.mesh_ops import vertex_normals
from pipeline.synthetic.errors import SyntheticError

# Direction towards the light in camera space (x right, y down, z forward): from near the
# camera, a little above and to the left, so the reference view is well lit everywhere.
DEFAULT_LIGHT_CAM = (-0.3, -0.4, -1.0)
DEFAULT_AMBIENT = 0.3
DEFAULT_SUPERSAMPLE = 3
NEAR = 1e-3

# Inputs may be numpy arrays or torch tensors (converted to float64 numpy).
Verts = Float[np.ndarray, "V 3"] | Float[Tensor, "V 3"]
Faces = Int[np.ndarray, "F 3"] | Int[Tensor, "F 3"]
Colors = Float[np.ndarray, "V 3"] | Float[Tensor, "V 3"]


@dataclass(frozen=True)
class Fragments:
    """Per-sample rasterization result at the supersampled resolution (H*ss, W*ss).

    ``face_id`` is -1 where no face covers the sample; ``bary`` holds perspective-correct
    barycentrics of the covering face; ``depth`` is camera z (inf where empty).
    """

    face_id: np.ndarray  # int32 [Hs, Ws]
    bary: np.ndarray  # float64 [Hs, Ws, 3]
    depth: np.ndarray  # float64 [Hs, Ws]


def _to_numpy(name: str, x, ndim_last: int, floating: bool = True) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        x = x.detach().cpu().numpy()
    if not isinstance(x, np.ndarray):
        raise SyntheticError(
            f"{name} must be a numpy array or torch.Tensor, got {type(x).__name__}"
        )
    if x.ndim != 2 or x.shape[1] != ndim_last:
        raise SyntheticError(f"{name} must have shape (N, {ndim_last}), got {tuple(x.shape)}")
    if floating:
        x = x.astype(np.float64, copy=False)
        if not np.isfinite(x).all():
            raise SyntheticError(f"{name} contains NaN or infinite values")
    elif not np.issubdtype(x.dtype, np.integer):
        raise SyntheticError(f"{name} must be an integer array, got {x.dtype}")
    return x


def _check_inputs(verts, faces, camera, supersample):
    v = _to_numpy("verts", verts, 3)
    f = _to_numpy("faces", faces, 3, floating=False).astype(np.int64, copy=False)
    if f.size and (f.min() < 0 or f.max() >= v.shape[0]):
        raise SyntheticError(
            f"faces index vertices outside [0, {v.shape[0]}): min {f.min()}, max {f.max()}"
        )
    if not isinstance(camera, OrbitCamera | PinholeCamera):
        raise SyntheticError(
            f"camera must be an OrbitCamera or a PinholeCamera, got {type(camera).__name__}"
        )
    if isinstance(supersample, bool) or not isinstance(supersample, int) or supersample < 1:
        raise SyntheticError(f"supersample must be a positive int, got {supersample!r}")
    return v, f


def project_to_samples(
    verts: Float[np.ndarray, "V 3"], camera: OrbitCamera | PinholeCamera, supersample: int
) -> tuple[Float[np.ndarray, "V 2"], Float[np.ndarray, " V"]]:
    """World vertices -> (xy [V, 2] in supersampled pixel units, camera depth z [V])."""
    M = camera.viewmat
    cam = verts @ M[:3, :3].T + M[:3, 3]
    z = cam[:, 2]
    K = camera.K
    safe = np.where(np.abs(z) < 1e-12, 1e-12, z)
    x = (K[0, 0] * cam[:, 0] / safe + K[0, 2]) * supersample
    y = (K[1, 1] * cam[:, 1] / safe + K[1, 2]) * supersample
    return np.stack([x, y], 1), z


@numba.njit(cache=True, nogil=True)
def _rasterize_kernel(xy, z, faces, width, height, near):  # pragma: no cover - compiled
    face_id = np.full((height, width), -1, dtype=np.int32)
    zbuf = np.full((height, width), np.inf)
    bary = np.zeros((height, width, 3))
    for f in range(faces.shape[0]):
        i0, i1, i2 = faces[f, 0], faces[f, 1], faces[f, 2]
        z0, z1, z2 = z[i0], z[i1], z[i2]
        if z0 <= near or z1 <= near or z2 <= near:
            continue
        x0, y0 = xy[i0, 0], xy[i0, 1]
        x1, y1 = xy[i1, 0], xy[i1, 1]
        x2, y2 = xy[i2, 0], xy[i2, 1]
        area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
        if area == 0.0 or not np.isfinite(area):
            continue
        xmin = max(int(math.ceil(min(x0, x1, x2) - 0.5)), 0)
        xmax = min(int(math.floor(max(x0, x1, x2) - 0.5)), width - 1)
        ymin = max(int(math.ceil(min(y0, y1, y2) - 0.5)), 0)
        ymax = min(int(math.floor(max(y0, y1, y2) - 0.5)), height - 1)
        inv_area = 1.0 / area
        for py in range(ymin, ymax + 1):
            cy = py + 0.5
            for px in range(xmin, xmax + 1):
                cx = px + 0.5
                e0 = ((x2 - x1) * (cy - y1) - (y2 - y1) * (cx - x1)) * inv_area
                e1 = ((x0 - x2) * (cy - y2) - (y0 - y2) * (cx - x2)) * inv_area
                e2 = ((x1 - x0) * (cy - y0) - (y1 - y0) * (cx - x0)) * inv_area
                if e0 < 0.0 or e1 < 0.0 or e2 < 0.0:
                    continue
                w0, w1, w2 = e0 / z0, e1 / z1, e2 / z2
                s = w0 + w1 + w2
                d = 1.0 / s
                if d < zbuf[py, px]:
                    zbuf[py, px] = d
                    face_id[py, px] = f
                    bary[py, px, 0] = w0 * d
                    bary[py, px, 1] = w1 * d
                    bary[py, px, 2] = w2 * d
    return face_id, bary, zbuf


def rasterize(
    verts: Verts,
    faces: Faces,
    camera: OrbitCamera | PinholeCamera,
    supersample: int = DEFAULT_SUPERSAMPLE,
) -> Fragments:
    """Z-buffer rasterization of a triangle mesh at (H*ss, W*ss) samples (Numba)."""
    v, f = _check_inputs(verts, faces, camera, supersample)
    xy, z = project_to_samples(v, camera, supersample)
    fid, bary, depth = _rasterize_kernel(
        np.ascontiguousarray(xy),
        np.ascontiguousarray(z),
        np.ascontiguousarray(f),
        camera.width * supersample,
        camera.height * supersample,
        NEAR,
    )
    return Fragments(fid, bary, depth)


def rasterize_reference(
    verts: Verts,
    faces: Faces,
    camera: OrbitCamera | PinholeCamera,
    supersample: int = DEFAULT_SUPERSAMPLE,
) -> Fragments:
    """Slow twin of ``rasterize``: every sample against every face, same arithmetic.

    Memory grows as samples x faces; meant for small images and meshes in tests.
    """
    v, f = _check_inputs(verts, faces, camera, supersample)
    xy, z = project_to_samples(v, camera, supersample)
    Ws, Hs = camera.width * supersample, camera.height * supersample
    cy, cx = np.meshgrid(np.arange(Hs) + 0.5, np.arange(Ws) + 0.5, indexing="ij")
    cx, cy = cx.reshape(-1, 1), cy.reshape(-1, 1)  # [S, 1]
    x0, y0 = xy[f[:, 0], 0], xy[f[:, 0], 1]
    x1, y1 = xy[f[:, 1], 0], xy[f[:, 1], 1]
    x2, y2 = xy[f[:, 2], 0], xy[f[:, 2], 1]
    z0, z1, z2 = z[f[:, 0]], z[f[:, 1]], z[f[:, 2]]
    area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)
    ok = (z0 > NEAR) & (z1 > NEAR) & (z2 > NEAR) & (area != 0.0) & np.isfinite(area)
    inv_area = 1.0 / np.where(ok, area, 1.0)
    e0 = ((x2 - x1) * (cy - y1) - (y2 - y1) * (cx - x1)) * inv_area
    e1 = ((x0 - x2) * (cy - y2) - (y0 - y2) * (cx - x2)) * inv_area
    e2 = ((x1 - x0) * (cy - y0) - (y1 - y0) * (cx - x0)) * inv_area
    inside = ok & (e0 >= 0) & (e1 >= 0) & (e2 >= 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        w0, w1, w2 = e0 / z0, e1 / z1, e2 / z2
        d = 1.0 / (w0 + w1 + w2)
    d = np.where(inside, d, np.inf)
    best = np.argmin(d, axis=1)  # ties -> the lowest face index, like the kernel
    rows = np.arange(best.shape[0])
    depth = d[rows, best]
    hit = np.isfinite(depth)
    fid = np.where(hit, best, -1).astype(np.int32)
    bary = np.stack([w0[rows, best], w1[rows, best], w2[rows, best]], 1) * depth[:, None]
    bary = np.where(hit[:, None], bary, 0.0)
    return Fragments(fid.reshape(Hs, Ws), bary.reshape(Hs, Ws, 3), depth.reshape(Hs, Ws))


def shade(
    frags: Fragments,
    verts: Verts,
    faces: Faces,
    colors: Colors,
    camera: OrbitCamera | PinholeCamera,
    *,
    supersample: int = DEFAULT_SUPERSAMPLE,
    light_dir_cam: tuple[float, float, float] = DEFAULT_LIGHT_CAM,
    ambient: float = DEFAULT_AMBIENT,
) -> Float[np.ndarray, "H W 4"]:
    """Fragments -> float32 RGBA [H, W, 4] (straight alpha, box-filtered supersamples).

    colour = albedo * (ambient + (1 - ambient) * max(0, n . l)) with n the interpolated,
    renormalised vertex normal in camera space (flipped on faces seen from behind) and l
    the unit direction towards the light, fixed in camera space.
    """
    v, f = _check_inputs(verts, faces, camera, supersample)
    c = _to_numpy("colors", colors, 3)
    if c.shape[0] != v.shape[0]:
        raise SyntheticError(f"colors must have one row per vertex ({v.shape[0]}), got {c.shape}")
    if not 0.0 <= ambient <= 1.0:
        raise SyntheticError(f"ambient must be in [0, 1], got {ambient!r}")
    light = np.asarray(light_dir_cam, dtype=np.float64)
    if light.shape != (3,) or not np.linalg.norm(light) > 0:
        raise SyntheticError(f"light_dir_cam must be a non-zero 3-vector, got {light_dir_cam!r}")
    light = light / np.linalg.norm(light)
    Hs, Ws = frags.face_id.shape
    if (Hs, Ws) != (camera.height * supersample, camera.width * supersample):
        raise SyntheticError(
            f"frags are {Ws}x{Hs}, expected {camera.width * supersample}x"
            f"{camera.height * supersample} for this camera and supersample"
        )

    vn = vertex_normals(torch.from_numpy(v), torch.from_numpy(f)).numpy()
    M = camera.viewmat
    vn_cam = vn @ M[:3, :3].T
    # two-sided: a face whose geometric normal points away from the camera is seen from behind
    a, b, cc = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    fn = np.cross(b - a, cc - a)
    back = np.einsum("ij,ij->i", fn, camera.position[None] - (a + b + cc) / 3.0) < 0

    rows, cols = np.nonzero(frags.face_id >= 0)
    fid = frags.face_id[rows, cols]
    w = frags.bary[rows, cols]  # [S, 3]
    vi = f[fid]  # [S, 3]
    albedo = np.einsum("sk,skc->sc", w, c[vi])
    n = np.einsum("sk,skc->sc", w, vn_cam[vi])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-20)
    n[back[fid]] *= -1.0
    lam = np.maximum(n @ light, 0.0)
    rgb_s = np.clip(albedo * (ambient + (1.0 - ambient) * lam)[:, None], 0.0, 1.0)

    # box filter: accumulate the covered samples of each output pixel
    ss = supersample
    H, W = camera.height, camera.width
    pix = (rows // ss) * W + cols // ss
    cov = np.bincount(pix, minlength=H * W).astype(np.float64)
    out = np.zeros((H, W, 4), dtype=np.float32)
    for k in range(3):
        total = np.bincount(pix, weights=rgb_s[:, k], minlength=H * W)
        out[..., k] = (total / np.maximum(cov, 1.0)).reshape(H, W)
    out[..., 3] = (cov / (ss * ss)).reshape(H, W)
    return out


def render_mesh(
    verts: Verts,
    faces: Faces,
    colors: Colors,
    camera: OrbitCamera | PinholeCamera,
    *,
    supersample: int = DEFAULT_SUPERSAMPLE,
    light_dir_cam: tuple[float, float, float] = DEFAULT_LIGHT_CAM,
    ambient: float = DEFAULT_AMBIENT,
    reference: bool = False,
) -> Float[np.ndarray, "H W 4"]:
    """Render a vertex-coloured mesh: float32 RGBA [H, W, 4], straight alpha.

    ``reference=True`` uses the slow numpy rasterizer (tests only).
    """
    raster = rasterize_reference if reference else rasterize
    frags = raster(verts, faces, camera, supersample)
    return shade(
        frags,
        verts,
        faces,
        colors,
        camera,
        supersample=supersample,
        light_dir_cam=light_dir_cam,
        ambient=ambient,
    )


def composite_on_white(rgba: Float[np.ndarray, "*B 4"]) -> Float[np.ndarray, "*B 3"]:
    """Straight-alpha RGBA [..., 4] -> RGB [..., 3] over a white background (float32)."""
    if not isinstance(rgba, np.ndarray) or rgba.shape[-1] != 4:
        shape = rgba.shape if isinstance(rgba, np.ndarray) else type(rgba).__name__
        raise SyntheticError(f"rgba must be a numpy array with last dimension 4, got {shape}")
    a = rgba[..., 3:4].astype(np.float32)
    return (rgba[..., :3] * a + (1.0 - a)).astype(np.float32)
