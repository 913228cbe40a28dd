"""SuGaR binding: flat Gaussians attached to mesh faces, and their conversion to free ones.

Gaussian g sits on face ``face_index[g]`` at barycentrics ``barycentrics[g]`` (6 per face at
``BINDING_BARYCENTRICS``). Its frame is ``[n, t1, t2]`` (columns): the face normal and the
face's in-plane axes ``e1 = normalize(b - a)``, ``e2 = n x e1`` rotated in-plane by
``inplane_angle``; its scales are ``[thickness, exp(log_scales)]`` along those axes. Positions
and frames follow the vertices, so the same function serves the static refinement (learnable
vertices) and the dynamic stage (deformed vertices). Pure torch, differentiable in the
vertices and in every Gaussian attribute.
"""

from __future__ import annotations

import math

import torch
from jaxtyping import Float, Int
from torch import Tensor

from pipeline.conventions.rotations import matrix_to_quat
from pipeline.structures import BINDING_BARYCENTRICS, Gaussians, SurfaceGaussians, TriMesh


def _check_vf(verts: Tensor, faces: Tensor) -> None:
    if not isinstance(verts, Tensor) or verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(
            f"verts must be a tensor of shape (V, 3), got {getattr(verts, 'shape', verts)}"
        )
    if not isinstance(faces, Tensor) or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(
            f"faces must be a tensor of shape (F, 3), got {getattr(faces, 'shape', faces)}"
        )


def face_frames(
    verts: Float[Tensor, "V 3"], faces: Int[Tensor, "F 3"]
) -> tuple[Float[Tensor, "F 3"], Float[Tensor, "F 3"], Float[Tensor, "F 3"]]:
    """Unit (normal, e1, e2) per face, right-handed: n x e1 = e2."""
    _check_vf(verts, faces)
    a, b, c = verts[faces[:, 0]], verts[faces[:, 1]], verts[faces[:, 2]]
    n = torch.cross(b - a, c - a, dim=-1)
    n = n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)
    e1 = b - a
    e1 = e1 / e1.norm(dim=-1, keepdim=True).clamp_min(1e-20)
    e2 = torch.cross(n, e1, dim=-1)
    return n, e1, e2


def bind_surface_gaussians(
    mesh: TriMesh,
    *,
    opacity: float = 0.95,
    thickness: float = 1e-3,
    scale_factor: float = 0.5,
) -> SurfaceGaussians:
    """6 Gaussians per face at the fixed barycentrics, colours interpolated from the vertex
    colours (grey without them), in-plane scales ``scale_factor * sqrt(area / 6)`` so the six
    tile the face, angle 0, opacity ``opacity``."""
    if not isinstance(mesh, TriMesh):
        raise TypeError(f"mesh must be a TriMesh, got {type(mesh).__name__}")
    if not 0 < opacity < 1:
        raise ValueError(f"opacity must be in (0, 1), got {opacity}")
    if not thickness > 0:
        raise ValueError(f"thickness must be > 0, got {thickness}")
    if not scale_factor > 0:
        raise ValueError(f"scale_factor must be > 0, got {scale_factor}")
    v = mesh.verts.detach()
    f = mesh.faces.long()
    F = f.shape[0]
    k = len(BINDING_BARYCENTRICS)
    bary = torch.as_tensor(BINDING_BARYCENTRICS, dtype=v.dtype, device=v.device)
    face_index = torch.arange(F, device=v.device).repeat_interleave(k)
    barycentrics = bary.repeat(F, 1)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * torch.cross(b - a, c - a, dim=-1).norm(dim=-1)
    s = scale_factor * torch.sqrt(area / k).clamp_min(1e-6)
    log_scales = torch.log(s).repeat_interleave(k)[:, None].repeat(1, 2)
    if mesh.vert_colors is not None:
        vc = mesh.vert_colors.detach().to(v.dtype)
        colors = (vc[f][face_index] * barycentrics[:, :, None]).sum(1)
    else:
        colors = torch.full((F * k, 3), 0.5, dtype=v.dtype, device=v.device)
    logit = math.log(opacity / (1 - opacity))
    return SurfaceGaussians(
        face_index=face_index,
        barycentrics=barycentrics,
        inplane_angle=torch.zeros(F * k, dtype=v.dtype, device=v.device),
        log_scales=log_scales,
        opacity_logit=torch.full((F * k,), logit, dtype=v.dtype, device=v.device),
        colors=colors,
        thickness=float(thickness),
    )


def surface_gaussians_to_gaussians(
    verts: Float[Tensor, "V 3"], faces: Int[Tensor, "F 3"], surface_gaussians: SurfaceGaussians
) -> Gaussians:
    """Free Gaussians (renderer input) of surface-bound ones on the mesh ``(verts, faces)``."""
    _check_vf(verts, faces)
    sg = surface_gaussians
    if not isinstance(sg, SurfaceGaussians):
        raise TypeError(f"surface_gaussians must be SurfaceGaussians, got {type(sg).__name__}")
    if sg.n and int(sg.face_index.max()) >= faces.shape[0]:
        raise ValueError(
            f"surface_gaussians.face_index reaches face {int(sg.face_index.max())} but the "
            f"mesh has {faces.shape[0]} faces"
        )
    fi = sg.face_index.long()
    f = faces.long()[fi]  # [N, 3]
    dtype = verts.dtype
    bary = sg.barycentrics.to(dtype)
    corners = verts[f]  # [N, 3, 3]
    means = (corners * bary[:, :, None]).sum(1)
    n, e1, e2 = face_frames(verts, faces.long())
    n, e1, e2 = n[fi], e1[fi], e2[fi]
    ang = sg.inplane_angle.to(dtype)
    cos, sin = torch.cos(ang)[:, None], torch.sin(ang)[:, None]
    t1 = cos * e1 + sin * e2
    t2 = cos * e2 - sin * e1
    R = torch.stack([n, t1, t2], dim=-1)  # columns: local axes in world coordinates
    quats = matrix_to_quat(R)
    thick = torch.full((sg.n, 1), sg.thickness, dtype=dtype, device=verts.device)
    scales = torch.cat([thick, torch.exp(sg.log_scales.to(dtype))], dim=1)
    opacities = torch.sigmoid(sg.opacity_logit.to(dtype))
    return Gaussians(means, quats, scales, opacities, sg.colors.to(dtype))


def bake_vertex_colors(
    n_verts: int, faces: Int[Tensor, "F 3"], surface_gaussians: SurfaceGaussians
) -> Float[Tensor, "V C"]:
    """Per-vertex colour: Gaussian colours averaged with their barycentric weights."""
    sg = surface_gaussians
    f = faces.long()[sg.face_index.long()]  # [N, 3]
    w = sg.barycentrics.detach()
    col = sg.colors.detach()
    acc = torch.zeros(n_verts, col.shape[1], dtype=col.dtype, device=col.device)
    wsum = torch.zeros(n_verts, dtype=col.dtype, device=col.device)
    for j in range(3):
        acc.index_add_(0, f[:, j], col * w[:, j : j + 1])
        wsum.index_add_(0, f[:, j], w[:, j])
    return acc / wsum.clamp_min(1e-12)[:, None]
