"""Rotations: unit quaternions (wxyz), rotation matrices, so(3) log/exp, polar decomposition.

All functions are batched over leading dimensions, differentiable, and work in float32 and
float64. Rotation matrices act on column vectors: x' = R @ x. Quaternion q = (w, x, y, z)
rotates v by q v q*; composition q1 ⊗ q2 applies q2 first.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor


def _check_last(name: str, t: Tensor, n: int) -> None:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.shape[-1] != n:
        raise ValueError(f"{name} must have last dimension {n}, got shape {tuple(t.shape)}")


def _check_mat(name: str, t: Tensor) -> None:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.shape[-2:] != (3, 3):
        raise ValueError(f"{name} must end in (3, 3), got shape {tuple(t.shape)}")


def quat_identity(*shape: int, dtype=torch.float32, device=None) -> Float[Tensor, "*B 4"]:
    q = torch.zeros(*shape, 4, dtype=dtype, device=device)
    q[..., 0] = 1.0
    return q


def quat_multiply(q1_wxyz: Float[Tensor, "*B 4"], q2_wxyz: Float[Tensor, "*B 4"]) -> Tensor:
    """Hamilton product q1 ⊗ q2 (apply q2, then q1)."""
    _check_last("q1_wxyz", q1_wxyz, 4)
    _check_last("q2_wxyz", q2_wxyz, 4)
    w1, x1, y1, z1 = q1_wxyz.unbind(-1)
    w2, x2, y2, z2 = q2_wxyz.unbind(-1)
    return torch.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        dim=-1,
    )


def quat_conjugate(q_wxyz: Float[Tensor, "*B 4"]) -> Float[Tensor, "*B 4"]:
    _check_last("q_wxyz", q_wxyz, 4)
    return q_wxyz * q_wxyz.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_normalize(q_wxyz: Float[Tensor, "*B 4"], eps: float = 1e-12) -> Float[Tensor, "*B 4"]:
    _check_last("q_wxyz", q_wxyz, 4)
    return q_wxyz / q_wxyz.norm(dim=-1, keepdim=True).clamp_min(eps)


def quat_canonical(q_wxyz: Float[Tensor, "*B 4"]) -> Float[Tensor, "*B 4"]:
    """The representative with w >= 0 (q and -q are the same rotation)."""
    _check_last("q_wxyz", q_wxyz, 4)
    return torch.where(q_wxyz[..., :1] < 0, -q_wxyz, q_wxyz)


def quat_rotate(q_wxyz: Float[Tensor, "*B 4"], v: Float[Tensor, "*B 3"]) -> Float[Tensor, "*B 3"]:
    """Rotate vectors by unit quaternions: v' = q v q*."""
    _check_last("q_wxyz", q_wxyz, 4)
    _check_last("v", v, 3)
    w = q_wxyz[..., :1]
    u = q_wxyz[..., 1:]
    uv = torch.cross(u.expand_as(v), v, dim=-1)
    return v + 2.0 * (w * uv + torch.cross(u.expand_as(v), uv, dim=-1))


def quat_to_matrix(q_wxyz: Float[Tensor, "*B 4"]) -> Float[Tensor, "*B 3 3"]:
    """Unit quaternion -> rotation matrix (the quaternion is normalised first)."""
    _check_last("q_wxyz", q_wxyz, 4)
    w, x, y, z = quat_normalize(q_wxyz).unbind(-1)
    m = torch.stack(
        [
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ],
        dim=-1,
    )
    return m.reshape(*q_wxyz.shape[:-1], 3, 3)


def matrix_to_quat(R: Float[Tensor, "*B 3 3"]) -> Float[Tensor, "*B 4"]:
    """Rotation matrix -> unit quaternion with w >= 0.

    Shepperd's method: of the four algebraically equal formulas, each element uses the one
    whose divisor is largest, which keeps it accurate near 180° rotations.
    """
    _check_mat("R", R)
    m = R
    m00, m11, m22 = m[..., 0, 0], m[..., 1, 1], m[..., 2, 2]
    trace = m00 + m11 + m22
    # 4 * (component)^2 for w, x, y, z
    sq = torch.stack(
        [1 + trace, 1 + m00 - m11 - m22, 1 - m00 + m11 - m22, 1 - m00 - m11 + m22], dim=-1
    )
    r = torch.sqrt(sq.clamp_min(1e-12))  # r_k = 2 |component_k|
    d21 = m[..., 2, 1] - m[..., 1, 2]
    d02 = m[..., 0, 2] - m[..., 2, 0]
    d10 = m[..., 1, 0] - m[..., 0, 1]
    s01 = m[..., 0, 1] + m[..., 1, 0]
    s02 = m[..., 0, 2] + m[..., 2, 0]
    s12 = m[..., 1, 2] + m[..., 2, 1]
    cands = torch.stack(
        [
            torch.stack([r[..., 0] ** 2, d21, d02, d10], -1) / (2 * r[..., 0:1]),
            torch.stack([d21, r[..., 1] ** 2, s01, s02], -1) / (2 * r[..., 1:2]),
            torch.stack([d02, s01, r[..., 2] ** 2, s12], -1) / (2 * r[..., 2:3]),
            torch.stack([d10, s02, s12, r[..., 3] ** 2], -1) / (2 * r[..., 3:4]),
        ],
        dim=-2,
    )
    best = sq.argmax(dim=-1)
    q = torch.gather(cands, -2, best[..., None, None].expand(*best.shape, 1, 4)).squeeze(-2)
    return quat_canonical(quat_normalize(q))


def _sinc_half(theta: Tensor) -> Tensor:
    """sin(theta/2) / theta, exact near 0 (Taylor) and safe for autograd."""
    small = theta < 1e-4
    safe = torch.where(small, torch.ones_like(theta), theta)
    return torch.where(small, 0.5 - theta * theta / 48.0, torch.sin(0.5 * safe) / safe)


def so3_exp_quat(omega: Float[Tensor, "*B 3"]) -> Float[Tensor, "*B 4"]:
    """Axis-angle vector -> unit quaternion (wxyz)."""
    _check_last("omega", omega, 3)
    theta2 = (omega * omega).sum(-1)
    small = theta2 < 1e-8
    theta = torch.sqrt(torch.where(small, torch.ones_like(theta2), theta2))
    theta = torch.where(small, torch.sqrt(theta2.clamp_min(0.0)).detach(), theta)
    k = torch.where(small, 0.5 - theta2 / 48.0, _sinc_half(theta))
    w = torch.where(small, 1.0 - theta2 / 8.0, torch.cos(0.5 * theta))
    return torch.cat([w[..., None], omega * k[..., None]], dim=-1)


def quat_log(q_wxyz: Float[Tensor, "*B 4"]) -> Float[Tensor, "*B 3"]:
    """Unit quaternion -> axis-angle vector with angle in [0, pi] (q and -q agree)."""
    _check_last("q_wxyz", q_wxyz, 4)
    q = quat_canonical(quat_normalize(q_wxyz))
    w = q[..., 0]
    v = q[..., 1:]
    n2 = (v * v).sum(-1)
    small = n2 < 1e-10
    n = torch.sqrt(torch.where(small, torch.ones_like(n2), n2))
    # angle = 2 atan2(|v|, w); factor = angle / |v|, with its series near 0 (w ~ 1).
    factor_big = 2.0 * torch.atan2(n, w) / n
    w_safe = torch.where(small, w, torch.ones_like(w)).clamp_min(1e-6)
    factor_small = 2.0 / w_safe * (1.0 - n2 / (3.0 * w_safe * w_safe))
    factor = torch.where(small, factor_small, factor_big)
    return v * factor[..., None]


def so3_exp(omega: Float[Tensor, "*B 3"]) -> Float[Tensor, "*B 3 3"]:
    """Axis-angle vector -> rotation matrix."""
    return quat_to_matrix(so3_exp_quat(omega))


def so3_log(R: Float[Tensor, "*B 3 3"]) -> Float[Tensor, "*B 3"]:
    """Rotation matrix -> axis-angle vector (angle in [0, pi]); stable near 0 and near pi."""
    return quat_log(matrix_to_quat(R))


def polar_decompose(F: Float[Tensor, "*B 3 3"]) -> tuple[Tensor, Tensor]:
    """F = R @ S with R a proper rotation (det +1) and S symmetric.

    For det F > 0, S is positive semi-definite (the usual polar decomposition); for
    reflections the sign is put into S so that R stays a rotation.
    """
    _check_mat("F", F)
    U, sigma, Vh = torch.linalg.svd(F)
    det = torch.det(U @ Vh)
    d = torch.ones_like(sigma)
    d = torch.cat([d[..., :2], torch.where(det < 0, -1.0, 1.0).to(sigma.dtype)[..., None]], -1)
    D = torch.diag_embed(d)
    R = U @ D @ Vh
    S = Vh.transpose(-1, -2) @ torch.diag_embed(d * sigma) @ Vh
    return R, S
