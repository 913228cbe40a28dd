"""Skinning: node transforms -> vertex positions, rotations and strains (pure functions).

For vertex v with node neighbours p_k (k < K) and weights w_k (Σ w = 1), node transforms
(R_k, S_k, t_k, η_k) (see ``transforms.py``), all batched over the transforms' leading
frame axes ``*T``:

- LBS, node-centred: v' = Σ w_k (R_k S̄_k (v - p_k) + p_k + t_k), computed as the blended
  affine map (Σ w A_k) v + Σ w b_k with A_k = R_k S̄_k, b_k = p_k + t_k - A_k p_k.
- DQS: each node's rigid part x -> R_k (x - p_k) + p_k + t_k = R_k x + (p_k + t_k - R_k p_k)
  as a unit dual quaternion; per vertex, flip each into the hemisphere of the
  highest-weight one, blend with w, normalise, apply to v (strain is ignored).
- hybrid (the paper's adaptive hybrid skinning): S̄_k = (1 - η_k) S_k + η_k I,
  η_v = Σ w_k η_k, v' = (1 - η_v) LBS(S̄) + η_v DQS.
- vertex rotation R_v = exp(Σ w_k log R_k) (kept as its so(3) vector ``rot_log``) and
  strain S_v = Σ w_k S̄_k.

``skin`` dispatches on the mode so that the three agree on everything downstream:
``lbs`` uses S̄ = S and η_v = 0, ``dqs`` uses S̄ = I and η_v = 1, ``hybrid`` the network's
η. Hence hybrid with η ≡ 0 is lbs and hybrid with η ≡ 1 is dqs, positions and strains alike.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch
from jaxtyping import Float
from torch import Tensor

from pipeline.conventions.dualquat import dq_blend, dq_from_quat_t, dq_transform_points
from pipeline.conventions.rotations import quat_log, quat_normalize, quat_rotate, so3_exp
from pipeline.deform.errors import DeformError
from pipeline.deform.transforms import NodeTransforms
from pipeline.structures import DeformationGraph

SkinningMode = Literal["lbs", "dqs", "hybrid"]


@dataclass(frozen=True)
class SkinnedVertices:
    """Deformed vertices with their blended rotation (so(3) vector) and strain."""

    verts: Float[Tensor, "*T V 3"]
    rot_log: Float[Tensor, "*T V 3"]
    strain: Float[Tensor, "*T V 3 3"]
    eta: Float[Tensor, "*T V"]

    def rotation_matrices(self) -> Float[Tensor, "*T V 3 3"]:
        return so3_exp(self.rot_log)


def _check(rest_verts: Tensor, graph: DeformationGraph, tf: NodeTransforms) -> None:
    if not isinstance(graph, DeformationGraph):
        raise DeformError(f"graph must be a DeformationGraph, got {type(graph).__name__}")
    if not isinstance(tf, NodeTransforms):
        raise DeformError(f"tf must be NodeTransforms, got {type(tf).__name__}")
    if not isinstance(rest_verts, Tensor) or rest_verts.ndim != 2 or rest_verts.shape[1] != 3:
        got = tuple(rest_verts.shape) if isinstance(rest_verts, Tensor) else type(rest_verts)
        raise DeformError(f"rest_verts must be a tensor of shape (V, 3), got {got}")
    if rest_verts.shape[0] != graph.neighbors.shape[0]:
        raise DeformError(
            f"rest_verts has {rest_verts.shape[0]} vertices but the graph has "
            f"{graph.neighbors.shape[0]}"
        )
    if tf.n_nodes != graph.n_nodes:
        raise DeformError(f"tf has {tf.n_nodes} nodes but the graph has {graph.n_nodes}")


def _gather(x: Tensor, nbr: Tensor, n_trailing: int) -> Tensor:
    """x: [*T, P, *E] (len(E) = n_trailing) -> [*T, V, K, *E] at the neighbour indices."""
    dim = x.ndim - 1 - n_trailing
    out = x.index_select(dim, nbr.reshape(-1))
    return out.reshape(*x.shape[:dim], *nbr.shape, *x.shape[dim + 1 :])


def blend_rows(x: Tensor, index: Tensor, weights: Tensor, n_trailing: int) -> Tensor:
    """Σ_c weights[:, c] * x[..., index[:, c], *E]: x [*T, P, *E], index/weights [M, C]
    -> [*T, M, *E]. One index_select per column, so no [*T, M, C, *E] intermediate (3-5x
    faster than gather-then-sum on CPU, forward and backward)."""
    dim = x.ndim - 1 - n_trailing
    shape = (-1, *([1] * n_trailing))
    out = weights[:, 0].reshape(shape) * x.index_select(dim, index[:, 0])
    for c in range(1, index.shape[1]):
        out = out + weights[:, c].reshape(shape) * x.index_select(dim, index[:, c])
    return out


def _graph_on(graph: DeformationGraph, ref: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    nbr = graph.neighbors.to(ref.device)
    w = graph.weights.to(device=ref.device, dtype=ref.dtype)
    p = graph.node_positions.to(device=ref.device, dtype=ref.dtype)
    return nbr, w, p


def effective_strain(tf: NodeTransforms) -> Float[Tensor, "*T P 3 3"]:
    """S̄ = (1 - η) S + η I."""
    eta = tf.eta[..., None, None]
    eye = torch.eye(3, dtype=tf.S.dtype, device=tf.S.device)
    return (1.0 - eta) * tf.S + eta * eye


def lbs(
    rest_verts: Float[Tensor, "V 3"],
    graph: DeformationGraph,
    tf: NodeTransforms,
    *,
    strain: Float[Tensor, "*T P 3 3"] | None = None,
) -> Float[Tensor, "*T V 3"]:
    """Node-centred linear blend skinning with strain ``strain`` (default ``tf.S``)."""
    _check(rest_verts, graph, tf)
    S = tf.S if strain is None else strain
    if S.shape != tf.S.shape:
        raise DeformError(f"strain must have shape {tuple(tf.S.shape)}, got {tuple(S.shape)}")
    nbr, w, p = _graph_on(graph, tf.t)
    A = tf.rotation_matrices() @ S  # [*T, P, 3, 3]
    b = p + tf.t - (A @ p[..., None])[..., 0]  # [*T, P, 3]
    A_v = blend_rows(A, nbr, w, 2)  # [*T, V, 3, 3]
    b_v = blend_rows(b, nbr, w, 1)  # [*T, V, 3]
    v = rest_verts.to(b_v)
    return (A_v * v[:, None, :]).sum(-1) + b_v  # A_v v, without batched 3x3 matmuls


def node_dual_quats(graph: DeformationGraph, tf: NodeTransforms) -> Float[Tensor, "*T P 8"]:
    """Each node's rigid part x -> R (x - p) + p + t as a unit dual quaternion."""
    _, _, p = _graph_on(graph, tf.t)
    q = quat_normalize(tf.quat_wxyz)  # so the result (and its gradient) ignores |q|
    trans = p + tf.t - quat_rotate(q, p.expand_as(tf.t))
    return dq_from_quat_t(q, trans)


def dqs(
    rest_verts: Float[Tensor, "V 3"], graph: DeformationGraph, tf: NodeTransforms
) -> Float[Tensor, "*T V 3"]:
    """Dual-quaternion skinning of the node transforms' rigid parts (hemispheres aligned)."""
    _check(rest_verts, graph, tf)
    nbr, w, _ = _graph_on(graph, tf.t)
    dq = _gather(node_dual_quats(graph, tf), nbr, 1)  # [*T, V, K, 8]
    blended = dq_blend(w.expand(dq.shape[:-1]), dq)  # [*T, V, 8]
    v = rest_verts.to(blended).expand(*blended.shape[:-1], 3)
    return dq_transform_points(blended, v)


def hybrid(
    rest_verts: Float[Tensor, "V 3"], graph: DeformationGraph, tf: NodeTransforms
) -> Float[Tensor, "*T V 3"]:
    """Adaptive hybrid skinning: (1 - η_v) LBS(S̄) + η_v DQS (the positions of ``skin``)."""
    return skin(rest_verts, graph, tf, "hybrid").verts


def vertex_blend(
    graph: DeformationGraph, x: Float[Tensor, "*T P *E"], n_trailing: int = 0
) -> Float[Tensor, "*T V *E"]:
    """Σ_k w_k x[nbr_k] for a per-node quantity x with ``n_trailing`` axes after P."""
    dim = x.ndim - 1 - n_trailing
    if dim < 0 or x.shape[dim] != graph.n_nodes:
        raise DeformError(
            f"x must have its node axis (size {graph.n_nodes}) before {n_trailing} trailing "
            f"axes, got shape {tuple(x.shape)}"
        )
    nbr, w, _ = _graph_on(graph, x)
    return blend_rows(x, nbr, w, n_trailing)


def vertex_rotation_log(graph: DeformationGraph, tf: NodeTransforms) -> Float[Tensor, "*T V 3"]:
    """so(3) vector of R_v = exp(Σ w log R_p)."""
    return vertex_blend(graph, quat_log(tf.quat_wxyz), 1)  # log angles in [0, π]


def vertex_strain(graph: DeformationGraph, strain: Float[Tensor, "*T P 3 3"]) -> Tensor:
    """S_v = Σ w S̄_p, shape [*T, V, 3, 3]."""
    return vertex_blend(graph, strain, 2)


def skin(
    rest_verts: Float[Tensor, "V 3"],
    graph: DeformationGraph,
    tf: NodeTransforms,
    mode: SkinningMode = "hybrid",
) -> SkinnedVertices:
    """Positions, rotations and strains of all vertices for ``mode`` (lbs | dqs | hybrid)."""
    _check(rest_verts, graph, tf)
    lead = tf.frame_shape
    V = rest_verts.shape[0]
    match mode:
        case "lbs":
            strain = tf.S
            verts = lbs(rest_verts, graph, tf)
            eta_v = tf.t.new_zeros(*lead, V)
        case "dqs":
            eye = torch.eye(3, dtype=tf.S.dtype, device=tf.S.device)
            strain = eye.expand_as(tf.S)
            verts = dqs(rest_verts, graph, tf)
            eta_v = tf.t.new_ones(*lead, V)
        case "hybrid":
            strain = effective_strain(tf)
            eta_v = vertex_blend(graph, tf.eta)
            v_lbs = lbs(rest_verts, graph, tf, strain=strain)
            v_dqs = dqs(rest_verts, graph, tf)
            verts = (1.0 - eta_v[..., None]) * v_lbs + eta_v[..., None] * v_dqs
        case _:
            raise DeformError(f"mode must be 'lbs', 'dqs' or 'hybrid', got {mode!r}")
    return SkinnedVertices(
        verts=verts,
        rot_log=vertex_rotation_log(graph, tf),
        strain=vertex_strain(graph, strain),
        eta=eta_v,
    )
