"""Surface Gaussians follow their faces (paper §3.3, "Deformation of Surface Gaussians").

Gaussian g on face (a, b, c) with barycentrics π = (π_a, π_b, π_c), rest rotation q_g
(wxyz) and rest scales s_g (standard deviations along its local axes):

- centre: μ̃ = Σ_c π_c ṽ_c (the deformed vertices);
- rotation: Δq = exp(Σ_c π_c log R_{v_c}), q̃ = Δq ⊗ q_g;
- scale: ΔS = Σ_c π_c S_{v_c} and, per local axis k,
  s̃_k = ||ΔS R(q_g) e_k|| s_k.

The paper writes the scale update as "ΔS_g s_g". ΔS is a 3x3 strain in world axes, acting on
rest-pose vectors before the rotation (F = R S), while s_g is a 3-vector of scales along the
Gaussian's own axes, so the literal matrix-vector product mixes frames (the reference code
does exactly that, ``ΔS @ s``). We take the stretch of each of the Gaussian's rest axes
under ΔS instead: axis k of length s_k is the vector s_k R(q_g) e_k, and ΔS maps it to a
vector of length ||ΔS R(q_g) e_k|| s_k. This is exact when the rest axes are eigenvectors of
ΔS, reduces to s_g for ΔS = I, and is frame-independent; the off-diagonal (shearing) part
of ΔS R(q_g) that would also turn the axes is dropped, the rotation coming from R_v alone.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from jaxtyping import Float, Int
from torch import Tensor

from pipeline.conventions.rotations import (
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
    so3_exp_quat,
)
from pipeline.deform.errors import DeformError
from pipeline.deform.skinning import SkinnedVertices, blend_rows


@dataclass(frozen=True)
class DeformedGaussians:
    """Per-frame spatial state of the surface Gaussians (appearance stays with the model)."""

    means: Float[Tensor, "*T N 3"]
    quats_wxyz: Float[Tensor, "*T N 4"]
    scales: Float[Tensor, "*T N 3"]


def _check_binding(
    faces: Tensor, face_index: Tensor, barycentrics: Tensor, rest_quats: Tensor, rest_scales: Tensor
) -> None:
    for name, x, shape in (
        ("faces", faces, (None, 3)),
        ("face_index", face_index, (None,)),
        ("barycentrics", barycentrics, (None, 3)),
        ("rest_quats_wxyz", rest_quats, (None, 4)),
        ("rest_scales", rest_scales, (None, 3)),
    ):
        if not isinstance(x, Tensor):
            raise DeformError(f"{name} must be a torch.Tensor, got {type(x).__name__}")
        if x.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, x.shape)):
            raise DeformError(f"{name} must have shape {shape}, got {tuple(x.shape)}")
    N = face_index.shape[0]
    for name, x in (("barycentrics", barycentrics), ("rest_quats_wxyz", rest_quats)):
        if x.shape[0] != N:
            raise DeformError(f"{name} has {x.shape[0]} rows, face_index has {N}")
    if rest_scales.shape[0] != N:
        raise DeformError(f"rest_scales has {rest_scales.shape[0]} rows, face_index has {N}")
    if N and (int(face_index.min()) < 0 or int(face_index.max()) >= faces.shape[0]):
        raise DeformError(f"face_index must index faces in [0, {faces.shape[0]})")


def _axis_stretch(dS: Tensor, axes: Tensor) -> Tensor:
    """||ΔS a_k|| for the columns a_k of ``axes`` [N, 3, 3]; ΔS [*T, N, 3, 3] -> [*T, N, 3].

    Written out per component: batched 3x3 matmuls (and broadcast-and-sum) are 2-4x slower
    on CPU for ~10^5-10^6 Gaussians."""
    d = dS.flatten(-2).movedim(-1, 0)  # [9, *T, N], d[3 i + j] = ΔS_ij
    a = axes.flatten(-2).T  # [9, N], a[3 j + k] = (a_k)_j
    out = []
    for k in range(3):
        u = [d[3 * i] * a[k] + d[3 * i + 1] * a[3 + k] + d[3 * i + 2] * a[6 + k] for i in range(3)]
        out.append(torch.sqrt((u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).clamp_min(1e-30)))
    return torch.stack(out, dim=-1)


def gaussian_centres(
    verts: Float[Tensor, "*T V 3"],
    faces: Int[Tensor, "F 3"],
    face_index: Int[Tensor, " N"],
    barycentrics: Float[Tensor, "N 3"],
) -> Float[Tensor, "*T N 3"]:
    """Σ_c π_c v_c for each Gaussian's face corners."""
    corners = faces.to(verts.device)[face_index.to(verts.device)]  # [N, 3]
    return blend_rows(verts, corners, barycentrics.to(verts), 1)


def deform_surface_gaussians(
    skinned: SkinnedVertices,
    faces: Int[Tensor, "F 3"],
    face_index: Int[Tensor, " N"],
    barycentrics: Float[Tensor, "N 3"],
    rest_quats_wxyz: Float[Tensor, "N 4"],
    rest_scales: Float[Tensor, "N 3"],
) -> DeformedGaussians:
    """Move, turn and stretch surface Gaussians with the skinned vertices (all frames)."""
    if not isinstance(skinned, SkinnedVertices):
        raise DeformError(f"skinned must be SkinnedVertices, got {type(skinned).__name__}")
    _check_binding(faces, face_index, barycentrics, rest_quats_wxyz, rest_scales)
    ref = skinned.verts
    corners = faces.to(ref.device)[face_index.to(ref.device)]  # [N, 3]
    pi = barycentrics.to(ref)  # [N, 3]

    # one pass over the three corners for centre, rotation log and strain together
    feat = torch.cat([skinned.verts, skinned.rot_log, skinned.strain.flatten(-2)], dim=-1)
    blended = blend_rows(feat, corners, pi, 1)  # [*T, N, 15]
    means, omega = blended[..., :3], blended[..., 3:6]
    dS = blended[..., 6:].unflatten(-1, (3, 3))  # ΔS, [*T, N, 3, 3]

    q0 = quat_normalize(rest_quats_wxyz.to(ref))
    quats = quat_normalize(quat_multiply(so3_exp_quat(omega), q0.expand(*omega.shape[:-1], 4)))
    axes = quat_to_matrix(q0)  # [N, 3, 3], columns = the Gaussian's local axes
    scales = _axis_stretch(dS, axes) * rest_scales.to(ref)
    return DeformedGaussians(means=means, quats_wxyz=quats, scales=scales)
