"""Pure-torch rasteriser: the spec the fast paths are tested against (values and gradients).

For every pixel, the Gaussians whose box contains the pixel centre and whose alpha there
is at least 1/255 are taken front to back (depth, then index) and composited:

    alpha_i = min(ALPHA_MAX, opacity_i · exp(power_i))
    T_i     = prod_{j<i} (1 - alpha_j)          (over the Gaussians actually composited)
    C       = sum_i alpha_i T_i c_i + T_final · background

Compositing stops at the first Gaussian that would take the transmittance below T_MIN; that
Gaussian and all behind it are left out (3DGS's rule). Differentiable through autograd.

Everything is computed in float64 and cast to the caller's dtype at the end. Memory: the
(Gaussian, pixel) pairs are built once, then composited in chunks of pixels laid
out as a dense [pixels, depth-slots] block, so a chunk costs at most ``chunk_elems`` slots.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from pipeline.render.projection import Projected, pixel_power
from pipeline.render.types import ALPHA_MAX, T_MIN

DEFAULT_CHUNK_ELEMS = 1 << 22


def pixel_pairs(proj: Projected, width: int, height: int) -> tuple[Tensor, Tensor, Tensor]:
    """All (pixel, Gaussian) pairs with alpha >= 1/255, sorted by pixel then depth rank.

    Returns ``pix`` (flat pixel index y·W + x), ``gid`` (Gaussian index) and ``slot``
    (position of the pair in its pixel's front-to-back list), all int64.
    """
    device = proj.means2d.device
    order = proj.order
    G = int(order.shape[0])
    if G == 0:
        e = torch.zeros(0, dtype=torch.long, device=device)
        return e, e, e
    b = proj.boxes[order].long()
    bw = b[:, 1] - b[:, 0]
    area = bw * (b[:, 3] - b[:, 2])
    rank = torch.repeat_interleave(torch.arange(G, device=device), area)
    start = torch.cumsum(area, 0) - area
    local = torch.arange(rank.shape[0], device=device) - start[rank]
    px = b[rank, 0] + local % bw[rank]
    py = b[rank, 2] + local // bw[rank]
    gid = order[rank]
    dtype = proj.means2d.dtype
    with torch.no_grad():
        p = pixel_power(px.to(dtype) + 0.5, py.to(dtype) + 0.5, proj.means2d[gid], proj.conics[gid])
        keep = p >= proj.power_min[gid]
    px, py, gid, rank = px[keep], py[keep], gid[keep], rank[keep]
    pix = py * width + px
    perm = torch.argsort(pix * G + rank)  # keys are unique
    pix, gid = pix[perm], gid[perm]
    counts = torch.bincount(pix, minlength=width * height)
    seg_start = torch.cumsum(counts, 0) - counts
    slot = torch.arange(pix.shape[0], device=device) - seg_start[pix]
    return pix, gid, slot


def rasterize_reference(
    proj: Projected,
    opacities: Float[Tensor, " N"],
    colors: Float[Tensor, "N C"],
    width: int,
    height: int,
    background: Float[Tensor, " C"] | None,
    chunk_elems: int = DEFAULT_CHUNK_ELEMS,
) -> tuple[Float[Tensor, "H W C"], Float[Tensor, "H W 1"], Float[Tensor, "H W 1"]]:
    """(rgb, alpha, depth) images in the dtype of ``colors``; see the module docstring.

    Computed in float64 (like the CPU kernels), cast to the caller's dtype at the end.
    """
    out_dtype = colors.dtype
    colors, opacities = colors.double(), opacities.double()
    if background is not None:
        background = background.double()
    dtype, device = colors.dtype, colors.device
    C = colors.shape[1]
    P = width * height
    pix, gid, slot = pixel_pairs(proj, width, height)
    counts = torch.bincount(pix, minlength=P)
    kmax = int(counts.max()) if pix.numel() else 0
    chunk = max(1, min(P, chunk_elems // max(kmax, 1)))
    seg_end = torch.cumsum(counts, 0).cpu()

    rgb_parts, depth_parts, trans_parts = [], [], []
    for p0 in range(0, P, chunk):
        p1 = min(P, p0 + chunk)
        n = p1 - p0
        a = int(seg_end[p0 - 1]) if p0 > 0 else 0
        e = int(seg_end[p1 - 1])
        if e == a:
            rgb_parts.append(torch.zeros(n, C, dtype=dtype, device=device))
            depth_parts.append(torch.zeros(n, dtype=dtype, device=device))
            trans_parts.append(torch.ones(n, dtype=dtype, device=device))
            continue
        g = gid[a:e]
        row = pix[a:e] - p0
        col = slot[a:e]
        k = int(col.max()) + 1
        pxc = (pix[a:e] % width).to(dtype) + 0.5
        pyc = (pix[a:e] // width).to(dtype) + 0.5
        power = pixel_power(pxc, pyc, proj.means2d[g], proj.conics[g])
        alpha = torch.clamp(opacities[g] * torch.exp(power), max=ALPHA_MAX)
        dense = torch.zeros(n, k, dtype=dtype, device=device).index_put((row, col), alpha)
        with torch.no_grad():
            # Front-to-back prefix that keeps the transmittance >= T_MIN (a prefix, since
            # the running product only decreases).
            keep = torch.cumprod(1.0 - dense, dim=1) >= T_MIN
        dense = dense * keep
        t_after = torch.cumprod(1.0 - dense, dim=1)
        t_before = torch.cat([torch.ones_like(t_after[:, :1]), t_after[:, :-1]], dim=1)
        w = (dense * t_before)[row, col]
        rgb_parts.append(
            torch.zeros(n, C, dtype=dtype, device=device).index_add(0, row, w[:, None] * colors[g])
        )
        depth_parts.append(
            torch.zeros(n, dtype=dtype, device=device).index_add(0, row, w * proj.depths[g])
        )
        trans_parts.append(t_after[:, -1])

    rgb = torch.cat(rgb_parts, 0)
    trans = torch.cat(trans_parts, 0)
    depth = torch.cat(depth_parts, 0)
    if background is not None:
        rgb = rgb + trans[:, None] * background
    return (
        rgb.reshape(height, width, C).to(out_dtype),
        (1.0 - trans).reshape(height, width, 1).to(out_dtype),
        depth.reshape(height, width, 1).to(out_dtype),
    )
