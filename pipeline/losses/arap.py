"""As-rigid-as-possible energy with sparse cotangent weights and the skinning rotations.

Per frame, with rest vertices v, deformed vertices ṽ, vertex rotations R_v (from skinning:
R_v = exp(Σ w log R_p)) and rest-pose cotangent weights w_ij on the undirected edges:

    E = Σ_(i,j) w_ij (||(ṽ_i - ṽ_j) - R_i (v_i - v_j)||² + ||(ṽ_j - ṽ_i) - R_j (v_j - v_i)||²)
        / (2 Σ_(i,j) w_ij ||v_i - v_j||²)

The numerator is the paper's Σ_v Σ_{n ∈ one-ring(v)} ω_n ||(ṽ - ṽ_n) - R_v (v - v_n)||²
written once per edge. The denominator makes E dimensionless and independent of the mesh
resolution (both sums scale like the surface area for cotangent weights) and of the
object's size: a uniform scale by (1 + s) with R = I gives E = s². Weights are computed once,
at rest (``arap_weights``); ``arap_energy`` is batched over leading frame axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from jaxtyping import Float, Int
from torch import Tensor

from pipeline.geometry.cotangent import CotangentMode, cotangent_edge_weights_torch
from pipeline.losses.errors import LossError


@dataclass(frozen=True)
class ArapWeights:
    """Rest-pose data of the ARAP term: edges (i < j), their weights and rest vectors."""

    edges: Int[Tensor, "E 2"]
    weights: Float[Tensor, " E"]
    rest_edges: Float[Tensor, "E 3"]  # v_i - v_j at rest
    normaliser: Float[Tensor, ""]  # 2 Σ w ||v_i - v_j||²
    n_verts: int

    def to(self, device: torch.device | str, dtype: torch.dtype | None = None) -> ArapWeights:
        dt = dtype or self.weights.dtype
        return ArapWeights(
            self.edges.to(device),
            self.weights.to(device=device, dtype=dt),
            self.rest_edges.to(device=device, dtype=dt),
            self.normaliser.to(device=device, dtype=dt),
            self.n_verts,
        )


def arap_weights(
    rest_verts: Float[Tensor, "V 3"], faces: Int[Tensor, "F 3"], *, mode: CotangentMode = "clamped"
) -> ArapWeights:
    """Cotangent edge weights of the rest mesh (see ``pipeline.geometry.cotangent``)."""
    if not isinstance(rest_verts, Tensor) or rest_verts.ndim != 2 or rest_verts.shape[1] != 3:
        got = tuple(rest_verts.shape) if isinstance(rest_verts, Tensor) else type(rest_verts)
        raise LossError(f"rest_verts must be a tensor of shape (V, 3), got {got}")
    if not isinstance(faces, Tensor) or faces.ndim != 2 or faces.shape[1] != 3:
        got = tuple(faces.shape) if isinstance(faces, Tensor) else type(faces)
        raise LossError(f"faces must be an integer tensor of shape (F, 3), got {got}")
    rest = rest_verts.detach()
    edges, w = cotangent_edge_weights_torch(rest, faces, mode=mode)
    d = rest[edges[:, 0]] - rest[edges[:, 1]]
    norm = 2.0 * (w * (d * d).sum(-1)).sum()
    if not norm > 0:
        raise LossError("the rest mesh has no edge with positive cotangent weight")
    return ArapWeights(edges, w, d, norm, int(rest.shape[0]))


def _check(w: ArapWeights, verts: Tensor, rotations: Tensor) -> None:
    if not isinstance(w, ArapWeights):
        raise LossError(f"weights must be ArapWeights, got {type(w).__name__}")
    if not isinstance(verts, Tensor) or verts.ndim < 2 or verts.shape[-2:] != (w.n_verts, 3):
        got = tuple(verts.shape) if isinstance(verts, Tensor) else type(verts).__name__
        raise LossError(f"verts must have shape (*T, {w.n_verts}, 3), got {got}")
    if not isinstance(rotations, Tensor) or rotations.shape != (*verts.shape, 3):
        got = tuple(rotations.shape) if isinstance(rotations, Tensor) else type(rotations)
        raise LossError(f"rotations must have shape {(*verts.shape, 3)}, got {got}")


def cauchy(sq: Tensor, scale: float) -> Tensor:
    """Robust (Cauchy / Lorentzian) cost of squared residuals: c² log(1 + sq / c²). Equal to
    ``sq`` to first order below the scale c, growing only logarithmically above it, so a
    few edges may stretch a lot (a hinge, a gap the rest mesh closed) more cheaply than many
    edges a little (a squeezed part). ``scale`` <= 0 returns ``sq`` (quadratic)."""
    if scale <= 0:
        return sq
    c2 = scale * scale
    return c2 * torch.log1p(sq / c2)


def arap_energy(
    weights: ArapWeights,
    verts: Float[Tensor, "*T V 3"],
    rotations: Float[Tensor, "*T V 3 3"],
    robust: float = 0.0,
) -> Float[Tensor, "*T"]:
    """Normalised ARAP energy per frame (sparse, per edge). ``robust`` > 0 passes each
    edge's residual, relative to its rest length, through :func:`cauchy` with that scale
    (the energy is unchanged to first order for residuals well below it)."""
    _check(weights, verts, rotations)
    w = weights.to(verts.device, verts.dtype)
    i, j = w.edges[:, 0], w.edges[:, 1]
    d_new = verts[..., i, :] - verts[..., j, :]  # [*T, E, 3]
    e = w.rest_edges[:, None, :]  # R @ e written out: batched 3x3 matmuls are slow on CPU
    ri = d_new - (rotations[..., i, :, :] * e).sum(-1)
    rj = d_new - (rotations[..., j, :, :] * e).sum(-1)  # -((ṽ_j - ṽ_i) - R_j (v_j - v_i))
    per_edge = (ri * ri).sum(-1) + (rj * rj).sum(-1)
    if robust > 0:
        rest_sq = 2.0 * (w.rest_edges * w.rest_edges).sum(-1).clamp_min(1e-18)
        per_edge = rest_sq * cauchy(per_edge / rest_sq, robust)
    return (w.weights * per_edge).sum(-1) / w.normaliser


def arap_energy_dense(
    rest_verts: Float[Tensor, "V 3"],
    verts: Float[Tensor, "*T V 3"],
    rotations: Float[Tensor, "*T V 3 3"],
    W: Float[Tensor, "V V"],
) -> Float[Tensor, "*T"]:
    """Reference twin: Σ_i Σ_j W_ij ||(ṽ_i - ṽ_j) - R_i (v_i - v_j)||² / Σ W_ij ||v_i - v_j||²
    with a dense symmetric V x V weight matrix (zero diagonal). For small meshes and tests."""
    d = rest_verts[:, None, :] - rest_verts[None, :, :]  # [V, V, 3]
    dn = verts[..., :, None, :] - verts[..., None, :, :]  # [*T, V, V, 3]
    rd = torch.einsum("...iab,ijb->...ija", rotations, d)
    r = dn - rd
    num = (W * (r * r).sum(-1)).sum((-1, -2))
    return num / (W * (d * d).sum(-1)).sum()
