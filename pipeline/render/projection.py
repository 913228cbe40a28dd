"""Camera parsing (all backends) and the torch EWA projection of 3D Gaussians (reference).

``project_gaussians`` is the torch (autograd) twin of ``cpu_kernels.project_fwd`` and
``project_bwd``. Both work in float64 whatever the input dtype, so the non-differentiable
decisions derived from
the projection (alpha thresholds, integer pixel boxes, depth order, and the per-pixel
threshold tests of the rasterisers) agree between backends except within ~1e-15 of a
boundary, and the images agree to float32 rounding.

Spec (as 3DGS / gsplat "classic"):
- camera space x right, y down, z forward; cull ``z < NEAR_PLANE``;
- ``Σ = R S Sᵀ Rᵀ`` from the (normalised) wxyz quaternion and the scales (std devs);
- ``Σ₂ = J W Σ Wᵀ Jᵀ + EPS2D·I`` with the perspective Jacobian ``J`` evaluated at the mean,
  its x/z and y/z clamped to 1.3x the frustum (gsplat's limits) so off-screen Gaussians stay
  bounded;
- a Gaussian covers pixel p iff p's centre lies in its box and
  ``power = -½ dᵀ Σ₂⁻¹ d >= power_min = -ln(255·opacity)``, which is exactly
  ``opacity·exp(power) >= 1/255``; the box is the bounding box of that ellipse.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

from pipeline.conventions.rotations import quat_to_matrix
from pipeline.render.types import EPS2D, NEAR_PLANE, RenderError


@dataclass(frozen=True)
class CameraArrays:
    """A pinhole camera reduced to what the renderer needs (float64 numpy)."""

    viewmat: np.ndarray  # 4x4 world -> camera (OpenCV axes)
    K: np.ndarray  # 3x3 intrinsics, no skew
    width: int
    height: int

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])


def camera_arrays(camera: object) -> CameraArrays:
    """Accept an ``OrbitCamera`` or any object with ``viewmat`` (4x4), ``K`` (3x3),
    ``width`` and ``height`` (numpy arrays or tensors; camera gradients are not supported)."""
    for attr in ("viewmat", "K", "width", "height"):
        if not hasattr(camera, attr):
            raise RenderError(
                f"camera must have viewmat, K, width and height; {type(camera).__name__} "
                f"has no {attr!r}"
            )
    width, height = camera.width, camera.height  # type: ignore[attr-defined]
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, int | np.integer) or v < 1:
            raise RenderError(f"camera.{name} must be an int >= 1, got {v!r}")
    mats = {}
    for name, shape in (("viewmat", (4, 4)), ("K", (3, 3))):
        m = getattr(camera, name)
        if isinstance(m, Tensor):
            m = m.detach().cpu().double().numpy()
        m = np.asarray(m, dtype=np.float64)
        if m.shape != shape:
            raise RenderError(f"camera.{name} must have shape {shape}, got {m.shape}")
        if not np.isfinite(m).all():
            raise RenderError(f"camera.{name} contains NaN or infinite values")
        mats[name] = m
    K = mats["K"]
    if K[0, 1] != 0 or K[1, 0] != 0 or not np.array_equal(K[2], [0.0, 0.0, 1.0]):
        raise RenderError(f"camera.K must be a pinhole matrix without skew, got {K.tolist()}")
    if not (K[0, 0] > 0 and K[1, 1] > 0):
        raise RenderError(f"camera.K focal lengths must be positive, got {K[0, 0]}, {K[1, 1]}")
    return CameraArrays(mats["viewmat"], K, int(width), int(height))


@dataclass(frozen=True)
class Projected:
    """Screen-space Gaussians. Tensors are [N, ...] over all input Gaussians; culled ones
    have empty boxes and do not appear in ``order``."""

    means2d: Float[Tensor, "N 2"]  # pixel coordinates (float64, differentiable)
    conics: Float[Tensor, "N 3"]  # (a, b, c) of Σ₂⁻¹ = [[a, b], [b, c]] (float64, diff.)
    depths: Float[Tensor, " N"]  # camera-space z (float64, differentiable)
    power_min: Float[Tensor, " N"]  # -ln(255·opacity), +inf if opacity is 0 (float64)
    boxes: Int[Tensor, "N 4"]  # int32 (x0, x1, y0, y1): half-open pixel index ranges
    order: Int[Tensor, " M"]  # int64 indices of visible Gaussians, front to back (stable)


def project_gaussians(
    means: Float[Tensor, "N 3"],
    quats_wxyz: Float[Tensor, "N 4"],
    scales: Float[Tensor, "N 3"],
    opacities: Float[Tensor, " N"],
    cam: CameraArrays,
) -> Projected:
    """Torch (autograd) projection, computed in float64 whatever the input dtype."""
    means, quats_wxyz, scales = means.double(), quats_wxyz.double(), scales.double()
    device = means.device
    W, H = cam.width, cam.height
    V = torch.as_tensor(cam.viewmat, dtype=torch.float64, device=device)
    R, t = V[:3, :3], V[:3, 3]
    pc = means @ R.T + t
    x, y, z = pc.unbind(-1)
    in_front = z >= NEAR_PLANE
    zs = torch.where(in_front, z, torch.ones_like(z))  # finite maths for culled ones
    fx, fy, cx, cy = cam.fx, cam.fy, cam.cx, cam.cy
    rz = 1.0 / zs
    u = fx * x * rz + cx
    v = fy * y * rz + cy

    # Jacobian at the mean, with x/z, y/z clamped as in gsplat's persp_proj.
    lim_x_pos = (W - cx) / fx + 0.3 * (0.5 * W / fx)
    lim_x_neg = cx / fx + 0.3 * (0.5 * W / fx)
    lim_y_pos = (H - cy) / fy + 0.3 * (0.5 * H / fy)
    lim_y_neg = cy / fy + 0.3 * (0.5 * H / fy)
    xr = torch.clamp(x * rz, -lim_x_neg, lim_x_pos)
    yr = torch.clamp(y * rz, -lim_y_neg, lim_y_pos)
    zero = torch.zeros_like(zs)
    J = torch.stack([fx * rz, zero, -fx * xr * rz, zero, fy * rz, -fy * yr * rz], dim=-1).reshape(
        -1, 2, 3
    )

    # Σ₂ = (J R Rq S)(J R Rq S)ᵀ + EPS2D·I: positive definite by construction.
    M = quat_to_matrix(quats_wxyz) * scales[:, None, :]  # Rq S
    A = (J @ R) @ M  # [N, 2, 3]
    s00 = (A[:, 0] * A[:, 0]).sum(-1) + EPS2D
    s01 = (A[:, 0] * A[:, 1]).sum(-1)
    s11 = (A[:, 1] * A[:, 1]).sum(-1) + EPS2D
    det = s00 * s11 - s01 * s01  # >= EPS2D² > 0
    conics = torch.stack([s11 / det, -s01 / det, s00 / det], dim=-1)
    means2d = torch.stack([u, v], dim=-1)

    with torch.no_grad():
        op = opacities.detach().double()
        power_min = -torch.log(255.0 * op)  # +inf for zero opacity
        boxes, visible = _pixel_boxes(means2d.detach(), conics.detach(), power_min, W, H)
        visible &= in_front & ~(255.0 * op < 1.0)
        boxes[~visible] = 0
        idx = torch.nonzero(visible).squeeze(1)
        order = idx[torch.argsort(z.detach()[idx], stable=True)]
    return Projected(means2d, conics, z, power_min, boxes, order)


def _pixel_boxes(
    means2d: Tensor, conics: Tensor, power_min: Tensor, W: int, H: int
) -> tuple[Tensor, Tensor]:
    """Integer pixel ranges whose centres (i + 0.5) lie inside the ellipse
    ``a dx² + 2b dx dy + c dy² <= 2·(-power_min)``, slightly padded against rounding."""
    m = means2d.double()
    a, b, c = conics.double().unbind(-1)
    r2 = (-2.0 * power_min.double()).clamp_min(0.0)
    r2 = torch.where(torch.isfinite(r2), r2, torch.zeros_like(r2))
    det = (a * c - b * b).clamp_min(1e-300)
    hx = torch.sqrt(r2 * c / det) * (1 + 1e-4) + 1e-4
    hy = torch.sqrt(r2 * a / det) * (1 + 1e-4) + 1e-4
    lim = float(max(W, H) + 2)
    x0 = torch.ceil((m[:, 0] - hx - 0.5).clamp(-1.0, lim)).clamp(0, W)
    x1 = (torch.floor((m[:, 0] + hx - 0.5).clamp(-2.0, lim)) + 1).clamp(0, W)
    y0 = torch.ceil((m[:, 1] - hy - 0.5).clamp(-1.0, lim)).clamp(0, H)
    y1 = (torch.floor((m[:, 1] + hy - 0.5).clamp(-2.0, lim)) + 1).clamp(0, H)
    boxes = torch.stack([x0, x1, y0, y1], dim=-1).to(torch.int32)
    finite = torch.isfinite(m).all(-1) & torch.isfinite(hx) & torch.isfinite(hy)
    visible = finite & (boxes[:, 0] < boxes[:, 1]) & (boxes[:, 2] < boxes[:, 3])
    return boxes, visible


def pixel_power(px_center: Tensor, py_center: Tensor, means2d: Tensor, conics: Tensor) -> Tensor:
    """``-½ dᵀ Σ₂⁻¹ d`` at pixel centres (the operation order of the Numba kernels)."""
    dx = px_center - means2d[..., 0]
    dy = py_center - means2d[..., 1]
    a, b, c = conics[..., 0], conics[..., 1], conics[..., 2]
    return -0.5 * (a * dx * dx + c * dy * dy) - b * dx * dy


__all__ = [
    "CameraArrays",
    "Projected",
    "camera_arrays",
    "pixel_power",
    "project_gaussians",
]
