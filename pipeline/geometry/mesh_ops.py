"""Basic per-mesh quantities: face/vertex normals, areas, unique edges, face adjacency.

Torch functions are differentiable in the vertices; topology functions take faces only.
"""

from __future__ import annotations

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor


def _check_faces(faces: Tensor) -> None:
    if not isinstance(faces, Tensor) or faces.ndim != 2 or faces.shape[1] != 3:
        shape = tuple(faces.shape) if isinstance(faces, Tensor) else type(faces).__name__
        raise ValueError(f"faces must be an integer tensor of shape (F, 3), got {shape}")


def face_cross(verts: Float[Tensor, "*T V 3"], faces: Int[Tensor, "F 3"]) -> Tensor:
    """(b - a) x (c - a) per face: direction = normal, length = 2 * area. Shape [*T, F, 3]."""
    _check_faces(faces)
    a = verts[..., faces[:, 0], :]
    b = verts[..., faces[:, 1], :]
    c = verts[..., faces[:, 2], :]
    return torch.cross(b - a, c - a, dim=-1)


def face_normals(verts: Float[Tensor, "*T V 3"], faces: Int[Tensor, "F 3"]) -> Tensor:
    """Unit face normals (counter-clockwise faces point outwards). Shape [*T, F, 3]."""
    n = face_cross(verts, faces)
    return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)


def face_areas(verts: Float[Tensor, "*T V 3"], faces: Int[Tensor, "F 3"]) -> Tensor:
    """Triangle areas. Shape [*T, F]."""
    return 0.5 * face_cross(verts, faces).norm(dim=-1)


def vertex_normals(verts: Float[Tensor, "*T V 3"], faces: Int[Tensor, "F 3"]) -> Tensor:
    """Area-weighted unit vertex normals. Shape [*T, V, 3]."""
    fn = face_cross(verts, faces)  # area-weighted
    out = torch.zeros_like(verts)
    idx = faces.reshape(-1).to(verts.device)
    contrib = fn.unsqueeze(-2).expand(*fn.shape[:-1], 3, 3).reshape(*fn.shape[:-2], -1, 3)
    out = out.index_add(-2, idx, contrib)
    return out / out.norm(dim=-1, keepdim=True).clamp_min(1e-20)


def unique_edges(faces: Int[Tensor, "F 3"]) -> Int[Tensor, "E 2"]:
    """Undirected edges (i < j), sorted lexicographically."""
    _check_faces(faces)
    e = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]], dim=0)
    e = torch.sort(e, dim=1).values
    return torch.unique(e, dim=0)


def edge_face_adjacency(faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Interior edges and their two faces.

    Returns ``(edges [E, 2], face_pairs [E, 2])`` for every edge shared by exactly two faces
    (boundary and non-manifold edges are left out).
    """
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ValueError(f"faces must have shape (F, 3), got {f.shape}")
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=0)
    e.sort(axis=1)
    fid = np.tile(np.arange(len(f)), 3)
    order = np.lexsort((e[:, 1], e[:, 0]))
    e, fid = e[order], fid[order]
    same_next = np.all(e[1:] == e[:-1], axis=1)
    # keep runs of exactly two
    starts = np.flatnonzero(same_next)
    ok = np.ones(len(starts), dtype=bool)
    if len(starts):
        nxt = starts + 2
        ok &= ~((nxt < len(e)) & np.all(e[np.minimum(nxt, len(e) - 1)] == e[starts], axis=1))
        prv = starts - 1
        ok &= ~((prv >= 0) & np.all(e[np.maximum(prv, 0)] == e[starts], axis=1))
    starts = starts[ok]
    return e[starts], np.stack([fid[starts], fid[starts + 1]], axis=1)


def vertex_adjacency(faces: np.ndarray, n_verts: int) -> list[np.ndarray]:
    """One-ring neighbours of each vertex (sorted)."""
    f = np.asarray(faces, dtype=np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]], axis=0)
    e = np.concatenate([e, e[:, ::-1]], axis=0)
    e = np.unique(e, axis=0)
    splits = np.searchsorted(e[:, 0], np.arange(1, n_verts))
    return np.split(e[:, 1], splits)
