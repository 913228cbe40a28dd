"""Unit dual quaternions for rigid transforms (DQS, Kavan et al. 2008).

A dual quaternion is stored as a tensor ``[..., 8]``: real part (wxyz) then dual part
(wxyz). For a rigid transform x -> R x + t: real = q(R), dual = 0.5 * (0, t) ⊗ real.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from pipeline.conventions.rotations import (
    matrix_to_quat,
    quat_conjugate,
    quat_multiply,
    quat_rotate,
    quat_to_matrix,
)


def _check8(name: str, t: Tensor) -> None:
    if not isinstance(t, Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.shape[-1] != 8:
        raise ValueError(f"{name} must have last dimension 8, got shape {tuple(t.shape)}")


def dq_from_quat_t(q_wxyz: Float[Tensor, "*B 4"], t: Float[Tensor, "*B 3"]) -> Tensor:
    """Unit quaternion + translation -> dual quaternion [..., 8]."""
    t_q = torch.cat([torch.zeros_like(t[..., :1]), t], dim=-1)
    dual = 0.5 * quat_multiply(t_q, q_wxyz)
    return torch.cat([q_wxyz, dual], dim=-1)


def dq_from_rt(R: Float[Tensor, "*B 3 3"], t: Float[Tensor, "*B 3"]) -> Float[Tensor, "*B 8"]:
    """Rotation matrix + translation -> dual quaternion [..., 8]."""
    return dq_from_quat_t(matrix_to_quat(R), t)


def dq_to_quat_t(dq: Float[Tensor, "*B 8"]) -> tuple[Tensor, Tensor]:
    """Dual quaternion -> (unit quaternion wxyz, translation). Normalises first."""
    _check8("dq", dq)
    dq = dq_normalize(dq)
    real, dual = dq[..., :4], dq[..., 4:]
    t = 2.0 * quat_multiply(dual, quat_conjugate(real))[..., 1:]
    return real, t


def dq_to_rt(dq: Float[Tensor, "*B 8"]) -> tuple[Tensor, Tensor]:
    """Dual quaternion -> (rotation matrix, translation)."""
    q, t = dq_to_quat_t(dq)
    return quat_to_matrix(q), t


def dq_normalize(dq: Float[Tensor, "*B 8"], eps: float = 1e-12) -> Float[Tensor, "*B 8"]:
    """Divide by the norm of the real part (the dual norm's scalar part)."""
    _check8("dq", dq)
    n = dq[..., :4].norm(dim=-1, keepdim=True).clamp_min(eps)
    return dq / n


def dq_blend(
    weights: Float[Tensor, "*B K"], dqs: Float[Tensor, "*B K 8"], pivot: Tensor | None = None
) -> Float[Tensor, "*B 8"]:
    """Weighted blend of K dual quaternions per item, normalised.

    Each dual quaternion is flipped into the hemisphere of a pivot (by default the
    highest-weight one of the same item) before blending, so q and -q blend alike.
    """
    _check8("dqs", dqs)
    if weights.shape != dqs.shape[:-1]:
        raise ValueError(
            f"weights must have shape {tuple(dqs.shape[:-1])} to match dqs, "
            f"got {tuple(weights.shape)}"
        )
    if pivot is None:
        idx = weights.argmax(dim=-1)
        pivot = torch.gather(
            dqs[..., :4], -2, idx[..., None, None].expand(*idx.shape, 1, 4)
        )  # [..., 1, 4]
    else:
        pivot = pivot[..., None, :4]
    sign = torch.where((dqs[..., :4] * pivot).sum(-1) < 0, -1.0, 1.0).to(dqs.dtype)
    blended = ((weights * sign)[..., None] * dqs).sum(dim=-2)
    return dq_normalize(blended)


def dq_transform_points(dq: Float[Tensor, "*B 8"], points: Float[Tensor, "*B 3"]) -> Tensor:
    """Apply the rigid transform of a (normalised) dual quaternion to points."""
    q, t = dq_to_quat_t(dq)
    return quat_rotate(q, points) + t
