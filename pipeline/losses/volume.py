"""Volume preservation: a squeeze loses volume, a turn does not.

One view cannot tell a part that turns away from the camera from one that gets thinner:
both narrow the silhouette and pull the front's texture together. The edge strain and ARAP
terms charge a squeeze relative to the rest mesh's own edges, so they charge a deep rest
shape less for the same squeeze, and they also charge the real surface strain of a bend. The
enclosed volume does neither: any rigid motion, a bend or a twist keeps it, a squeeze of
factor c scales it by c whatever the rest depth.

The mesh is cut into ``S`` segments (k-means clusters of the rest face centroids, seeded by
farthest points; ``S = 1`` is the whole closed mesh). Segment s's volume is the signed cone
volume of its faces seen from their own mean centroid a_s(t):

    V_s(t) = Σ_{f ∈ s} det(v0 − a_s, v1 − a_s, v2 − a_s) / 6

(for ``S = 1`` and a closed mesh this is the enclosed volume, and the apex cancels). a_s
moves with the segment, so a rigid motion of the segment keeps V_s exactly. The loss is

    L = mean_{t, s} ((V_s(t) − V_s(rest)) / (V_rest / S))²

normalised by the mean segment share of the total rest volume: dimensionless, independent
of the object's size and of the mesh resolution.
"""

from __future__ import annotations

import torch
from jaxtyping import Float, Int
from torch import Tensor

from pipeline.losses.errors import LossError


def volume_segments(
    verts: Float[Tensor, "V 3"], faces: Int[Tensor, "F 3"], n_segments: int, iters: int = 10
) -> Int[Tensor, " F"]:
    """Segment label of each face: ``n_segments`` k-means clusters of the face centroids,
    farthest-point initialised from face 0 (deterministic); 1 = every face in segment 0."""
    if n_segments < 1:
        raise LossError(f"n_segments must be >= 1, got {n_segments}")
    if faces.ndim != 2 or faces.shape[1] != 3 or faces.shape[0] < n_segments:
        raise LossError(f"faces must be [F >= {n_segments}, 3], got {tuple(faces.shape)}")
    c = verts[faces].mean(1)
    if n_segments == 1:
        return torch.zeros(faces.shape[0], dtype=torch.long, device=verts.device)
    picks = [0]
    d = (c - c[0]).norm(dim=-1)
    for _ in range(1, n_segments):
        i = int(d.argmax())
        picks.append(i)
        d = torch.minimum(d, (c - c[i]).norm(dim=-1))
    centres = c[picks].clone()
    for _ in range(iters):
        lab = torch.cdist(c, centres).argmin(1)
        sums = torch.zeros_like(centres).index_add_(0, lab, c)
        cnt = torch.zeros_like(c[:n_segments, 0]).index_add_(0, lab, torch.ones_like(c[:, 0]))
        keep = cnt > 0
        centres[keep] = sums[keep] / cnt[keep, None]
    return torch.cdist(c, centres).argmin(1)


def segment_volumes(
    verts: Float[Tensor, "T V 3"],
    faces: Int[Tensor, "F 3"],
    labels: Int[Tensor, " F"],
    n_segments: int,
) -> Float[Tensor, "T S"]:
    """Signed cone volume of each segment's faces from the segment's mean face centroid."""
    if verts.ndim != 3 or verts.shape[-1] != 3:
        raise LossError(f"verts must be [T, V, 3], got {tuple(verts.shape)}")
    if labels.shape != faces.shape[:1]:
        raise LossError(f"labels must be [F={faces.shape[0]}], got {tuple(labels.shape)}")
    T = verts.shape[0]
    tri = verts[:, faces]  # [T, F, 3, 3]
    cen = tri.mean(2)  # [T, F, 3]
    ones = torch.ones(faces.shape[0], device=verts.device, dtype=verts.dtype)
    cnt = torch.zeros(n_segments, device=verts.device, dtype=verts.dtype).index_add_(
        0, labels, ones
    )
    apex = torch.zeros(T, n_segments, 3, device=verts.device, dtype=verts.dtype)
    apex = apex.index_add(1, labels, cen) / cnt.clamp_min(1)[None, :, None]
    a = apex[:, labels]  # [T, F, 3]
    e0, e1, e2 = tri[:, :, 0] - a, tri[:, :, 1] - a, tri[:, :, 2] - a
    vol = (torch.cross(e0, e1, dim=-1) * e2).sum(-1) / 6.0  # [T, F]
    out = torch.zeros(T, n_segments, device=verts.device, dtype=verts.dtype)
    return out.index_add(1, labels, vol)


def volume_change(
    verts: Float[Tensor, "T V 3"],
    faces: Int[Tensor, "F 3"],
    labels: Int[Tensor, " F"],
    rest_volumes: Float[Tensor, " S"],
) -> Float[Tensor, ""]:
    """The loss of the module docstring: mean squared change of the segment volumes
    (``rest_volumes`` from :func:`segment_volumes` of the rest mesh), in units of the mean
    segment share of the rest volume."""
    n = rest_volumes.shape[0]
    total = rest_volumes.sum().abs()
    v = segment_volumes(verts, faces, labels, n)
    rel = (v - rest_volumes[None]) / (total / n).clamp_min(1e-30)
    return (rel * rel).mean()


def rest_volumes(
    rest: Float[Tensor, "V 3"], faces: Int[Tensor, "F 3"], labels: Int[Tensor, " F"], n: int
) -> Float[Tensor, " S"]:
    """Segment volumes of the rest mesh; a mesh that encloses no volume is an error."""
    v0 = segment_volumes(rest[None], faces, labels, n)[0]
    if not bool(v0.sum().abs() > 0):
        raise LossError("the rest mesh encloses no volume (an open or degenerate mesh)")
    return v0
