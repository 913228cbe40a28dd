"""Track loss: robust reprojection error of surface points against 2D tracks, and the
edge-strain penalty that makes foreshortening a turn rather than a squeeze.

**Track loss.** A track m was seeded on the reference frame at a pixel whose surface point
is face f_m at barycentrics b_m of the rest mesh; in frame t that point is
X_tm = Σ_k b_mk v_t[f_mk] on the skinned vertices. It projects to u_tm = π(X_tm) with the
reference camera. The loss is

    L = Σ_tm w_tm ρ_δ(‖u_tm − x_tm‖ / S) / Σ_tm w_tm

with x_tm the track's position, S the image side in pixels (so the loss does not change
with image size), ρ_δ the Huber function with threshold δ = huber_px / 256 (in image sides:
quadratic below δ, linear above, so a wrong track pulls with bounded force) and w_tm the
track's confidence times its visibility: the tracker's flag and a depth test of X_tm
against the rendered depth at its pixel (a point hidden behind another part of the current
estimate is not pulled, whatever the tracker says). Normalising by Σ w makes the weight
independent of the number of tracks.

**Strain.** Mean over edges and frames of ((‖e'‖ − ‖e‖) / ‖e‖)², the relative change of
each mesh edge's length: dimensionless, 0 for any rigid motion, independent of the mesh
resolution.

**Ball-averaged strain** (``ball_strain``): the signed relative change of the edges at
each vertex (their mean), averaged over the vertices within a rest-space ball around it,
then squared. A bend stretches the outer side of a part and compresses the inner one;
a ball as wide as the part holds both, and their strains cancel, so bending costs little.
A squeeze shortens the edges on both sides, which does not cancel. The per-edge strain
charges both alike.
"""

from __future__ import annotations

import numpy as np
import torch
from jaxtyping import Bool, Float, Int
from scipy.spatial import cKDTree
from torch import Tensor

from pipeline.losses.arap import cauchy
from pipeline.losses.errors import LossError


def surface_points(
    verts: Float[Tensor, "F V 3"], tri: Int[Tensor, "M 3"], bary: Float[Tensor, "M 3"]
) -> Float[Tensor, "F M 3"]:
    """Points at barycentrics ``bary`` of the triangles ``tri`` (vertex ids) in each frame."""
    return (verts[:, tri] * bary[None, :, :, None]).sum(-2)


def huber(r: Tensor, delta: float) -> Tensor:
    """Huber function of non-negative residuals: r²/2 below ``delta``, δ(r − δ/2) above."""
    return torch.where(r <= delta, 0.5 * r * r, delta * (r - 0.5 * delta))


@torch.no_grad()
def depth_visible(
    uv: Float[Tensor, "M 2"],
    z: Float[Tensor, " M"],
    depth: Float[Tensor, "H W"],
    alpha: Float[Tensor, "H W"],
    tol: float,
) -> Bool[Tensor, " M"]:
    """Whether each point is in front at its pixel: inside the image, the render covers the
    pixel (alpha > 0.5) and z <= rendered depth + tol. ``depth`` is the expected (alpha-
    normalised) depth of the render; not differentiated."""
    h, w = depth.shape
    j = torch.floor(uv[:, 0]).long()
    i = torch.floor(uv[:, 1]).long()
    inside = (j >= 0) & (j < w) & (i >= 0) & (i < h)
    jc, ic = j.clamp(0, w - 1), i.clamp(0, h - 1)
    d = depth[ic, jc]
    a = alpha[ic, jc]
    return inside & (a > 0.5) & (z <= d + tol)


def track_loss(
    uv: Float[Tensor, "F M 2"],
    target: Float[Tensor, "F M 2"],
    weight: Float[Tensor, "F M"],
    image_side: float,
    huber_px: float = 1.0,
) -> Tensor:
    """Confidence-weighted mean Huber reprojection error, in image sides (see module)."""
    if uv.shape != target.shape or uv.shape[:-1] != weight.shape:
        raise LossError(
            f"uv {tuple(uv.shape)}, target {tuple(target.shape)} and weight "
            f"{tuple(weight.shape)} must agree ([F, M, 2], [F, M, 2], [F, M])"
        )
    if image_side <= 0 or huber_px <= 0:
        raise LossError(f"image_side and huber_px must be > 0, got {image_side}, {huber_px}")
    w = torch.where(torch.isfinite(target).all(-1), weight, torch.zeros_like(weight))
    tgt = torch.nan_to_num(target, nan=0.0)
    diff = (uv - tgt) / image_side
    r = torch.sqrt((diff * diff).sum(-1) + 1e-18)
    # no weight at all gives 0 (0 / tiny), without a host sync in the training step
    return (w * huber(r, huber_px / 256.0)).sum() / w.sum().clamp_min(1e-12)


def edge_strain(
    verts: Float[Tensor, "F V 3"],
    edges: Int[Tensor, "E 2"],
    rest_len: Float[Tensor, " E"],
    robust: float = 0.0,
) -> Tensor:
    """Mean squared relative change of edge lengths over frames and edges (see module);
    ``robust`` > 0 passes each squared strain through ``arap.cauchy`` with that scale."""
    e = verts[:, edges[:, 0]] - verts[:, edges[:, 1]]
    length = torch.sqrt((e * e).sum(-1) + 1e-18)
    rel = (length - rest_len[None]) / rest_len.clamp_min(1e-12)[None]
    return cauchy(rel * rel, robust).mean()


def ball_average(rest_verts: Float[Tensor, "V 3"], radius: float) -> Float[Tensor, "V V"]:
    """The row-normalised (sparse) matrix that averages a per-vertex value over the
    vertices within ``radius`` of each vertex at rest (each row includes the vertex)."""
    if radius <= 0:
        raise LossError(f"radius must be > 0, got {radius}")
    pts = rest_verts.detach().cpu().double().numpy()
    pairs = cKDTree(pts).query_pairs(radius, output_type="ndarray")
    n = pts.shape[0]
    rows = np.concatenate([pairs[:, 0], pairs[:, 1], np.arange(n)])
    cols = np.concatenate([pairs[:, 1], pairs[:, 0], np.arange(n)])
    count = np.bincount(rows, minlength=n).astype(np.float64)
    vals = 1.0 / count[rows]
    idx = torch.as_tensor(np.stack([rows, cols]), dtype=torch.long)
    mat = torch.sparse_coo_tensor(
        idx, torch.as_tensor(vals, dtype=rest_verts.dtype), (n, n), check_invariants=True
    )
    return mat.coalesce().to(rest_verts.device)


def ball_strain(
    verts: Float[Tensor, "F V 3"],
    edges: Int[Tensor, "E 2"],
    rest_len: Float[Tensor, " E"],
    average: Float[Tensor, "V V"],
    robust: float = 0.0,
) -> Tensor:
    """Mean over frames and vertices of the squared ball-averaged signed strain (see
    module); ``average`` from ``ball_average``; ``robust`` as in ``edge_strain``."""
    n_frames, n_verts = verts.shape[0], verts.shape[1]
    e = verts[:, edges[:, 0]] - verts[:, edges[:, 1]]
    length = torch.sqrt((e * e).sum(-1) + 1e-18)
    rel = (length - rest_len[None]) / rest_len.clamp_min(1e-12)[None]  # [F, E]
    ends = torch.cat([edges[:, 0], edges[:, 1]])
    per_vertex = rel.new_zeros(n_frames, n_verts).index_add_(1, ends, torch.cat([rel, rel], 1))
    degree = torch.bincount(ends, minlength=n_verts).clamp_min(1).to(rel.dtype)
    per_vertex = per_vertex / degree[None]
    ball = torch.sparse.mm(average, per_vertex.T).T  # [F, V]
    return cauchy(ball * ball, robust).mean()
