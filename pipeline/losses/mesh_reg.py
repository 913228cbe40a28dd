"""Mesh regularisers: normal consistency and Laplacian smoothing (uniform or cotangent).

Follows PyTorch3D's ``mesh_normal_consistency`` and ``mesh_laplacian_smoothing``: the
Laplacian weights are built once (uniform: from the topology; cotangent: from the current
vertices, without gradient) and the loss is the mean over vertices of
``|| sum_j w_ij v_j / sum_j w_ij - v_i ||``. Both are scale-dependent in world units; divide
by a reference edge length to make them resolution independent (the refine stage does).
"""

from __future__ import annotations

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

from pipeline.geometry.mesh_ops import edge_face_adjacency, face_normals


def _check(verts: Tensor, faces: Tensor) -> None:
    if not isinstance(verts, Tensor) or verts.ndim != 2 or verts.shape[1] != 3:
        raise ValueError(f"verts must be a tensor of shape (V, 3), got {_shape(verts)}")
    if not isinstance(faces, Tensor) or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be a tensor of shape (F, 3), got {_shape(faces)}")


def _shape(x) -> object:
    return tuple(x.shape) if hasattr(x, "shape") else type(x).__name__


def face_pairs(faces: Int[Tensor, "F 3"]) -> Int[Tensor, "E 2"]:
    """The two faces of every interior manifold edge (precompute once per topology)."""
    _, pairs = edge_face_adjacency(faces.detach().cpu().numpy())
    return torch.as_tensor(pairs, dtype=torch.long, device=faces.device)


def normal_consistency(
    verts: Float[Tensor, "V 3"],
    faces: Int[Tensor, "F 3"],
    pairs: Int[Tensor, "E 2"] | None = None,
) -> Float[Tensor, ""]:
    """Mean of ``1 - cos`` between the normals of faces sharing an edge (0 for a plane)."""
    _check(verts, faces)
    if pairs is None:
        pairs = face_pairs(faces)
    if pairs.numel() == 0:
        return verts.sum() * 0.0
    n = face_normals(verts, faces.long())
    cos = (n[pairs[:, 0]] * n[pairs[:, 1]]).sum(-1)
    return (1.0 - cos).mean()


def _sparse_rows(i: np.ndarray, j: np.ndarray, w: np.ndarray, n: int, like: Tensor) -> Tensor:
    idx = torch.as_tensor(np.stack([i, j]), dtype=torch.long, device=like.device)
    val = torch.as_tensor(w, dtype=like.dtype, device=like.device)
    return torch.sparse_coo_tensor(idx, val, (n, n), check_invariants=False).coalesce()


def uniform_laplacian(faces: Int[Tensor, "F 3"], n_verts: int) -> Tensor:
    """Sparse row-stochastic [V, V] matrix averaging each vertex's one-ring neighbours."""
    if not isinstance(faces, Tensor) or faces.ndim != 2 or faces.shape[1] != 3:
        raise ValueError(f"faces must be a tensor of shape (F, 3), got {_shape(faces)}")
    f = faces.detach().cpu().numpy().astype(np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    e = np.unique(np.concatenate([e, e[:, ::-1]]), axis=0)
    deg = np.bincount(e[:, 0], minlength=n_verts).astype(np.float64)
    w = 1.0 / deg[e[:, 0]]
    return _sparse_rows(e[:, 0], e[:, 1], w, n_verts, torch.zeros((), dtype=torch.float32))


def cot_weights(
    verts: Float[Tensor, "V 3"], faces: Int[Tensor, "F 3"]
) -> tuple[Float[Tensor, "F 3"], Int[Tensor, "F 3 2"]]:
    """Per face corner k: ``0.5 * cot`` of the angle at k and the edge opposite it."""
    _check(verts, faces)
    f = faces.long()
    out = []
    edges = []
    for k in range(3):
        i, j, o = f[:, (k + 1) % 3], f[:, (k + 2) % 3], f[:, k]
        a = verts[i] - verts[o]
        b = verts[j] - verts[o]
        cross = torch.cross(a, b, dim=-1).norm(dim=-1).clamp_min(1e-20)
        out.append(0.5 * (a * b).sum(-1) / cross)
        edges.append(torch.stack([i, j], dim=-1))
    return torch.stack(out, dim=1), torch.stack(edges, dim=1)


def cot_laplacian(verts: Float[Tensor, "V 3"], faces: Int[Tensor, "F 3"]) -> Tensor:
    """Sparse [V, V] cotangent weights ``w_ij = (cot a_ij + cot b_ij) / 2``, rows normalised to
    sum to 1 (rows summing to <= 0 are zeroed). Computed without gradient."""
    _check(verts, faces)
    with torch.no_grad():
        w, e = cot_weights(verts, faces)
        i = torch.cat([e[..., 0].reshape(-1), e[..., 1].reshape(-1)])
        j = torch.cat([e[..., 1].reshape(-1), e[..., 0].reshape(-1)])
        ww = torch.cat([w.reshape(-1), w.reshape(-1)])
        n = verts.shape[0]
        rows = torch.zeros(n, dtype=verts.dtype, device=verts.device).index_add_(0, i, ww)
        inv = torch.where(rows > 1e-12, 1.0 / rows.clamp_min(1e-12), torch.zeros_like(rows))
        L = torch.sparse_coo_tensor(
            torch.stack([i, j]), ww * inv[i], (n, n), check_invariants=False
        )
        return L.coalesce()


def laplacian_smoothing(verts: Float[Tensor, "V 3"], L: Tensor) -> Float[Tensor, ""]:
    """Mean over vertices of ``|| (L v)_i - v_i ||`` for a row-normalised weight matrix L."""
    if not isinstance(verts, Tensor) or verts.ndim != 2:
        raise ValueError(f"verts must be a tensor of shape (V, C), got {_shape(verts)}")
    if L.shape != (verts.shape[0], verts.shape[0]):
        raise ValueError(f"L must be [{verts.shape[0]}, {verts.shape[0]}], got {tuple(L.shape)}")
    Lm = L.to(dtype=verts.dtype, device=verts.device)
    delta = torch.sparse.mm(Lm, verts) - verts
    return delta.norm(dim=-1).mean()
