"""CPU fast path: Numba projection + tile rasteriser inside one ``torch.autograd.Function``.

Forward: project (float64), sort visible Gaussians by depth, bin them into 16x16 tiles,
rasterise, recording each composited (pixel, Gaussian) with its exp(power) when a gradient
is needed. Backward: the hand-written rasteriser backward replays that record back to front
(to the screen-space parameters), then the hand-written projection backward gives means,
quaternions and scales. The record lives in pooled buffers (``_StreamPool``). The torch twin of
each step lives in ``projection.py`` / ``reference.py``; tests compare values and gradients.
"""

from __future__ import annotations

import sys
import threading

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from pipeline.render.projection import CameraArrays
from pipeline.render.types import ALPHA_MAX, EPS2D, NEAR_PLANE, T_MIN, TILE

_kernels = None


def _k():
    """The kernel module, imported (and compiled or loaded from cache) on first use."""
    global _kernels
    if _kernels is None:
        from pipeline.render import cpu_kernels

        if cpu_kernels.TILE != TILE:
            raise RuntimeError("cpu_kernels.TILE must equal pipeline.render.types.TILE")
        _kernels = cpu_kernels
    return _kernels


def _f64(t: Tensor) -> np.ndarray:
    return np.ascontiguousarray(t.detach().numpy(), dtype=np.float64)


def _cam_vector(cam: CameraArrays) -> np.ndarray:
    v = np.empty(16)
    v[0:9] = cam.viewmat[:3, :3].reshape(-1)
    v[9:12] = cam.viewmat[:3, 3]
    v[12:16] = (cam.fx, cam.fy, cam.cx, cam.cy)
    return v


class _StreamPool:
    """Reusable buffers for the forward's contribution stream (see ``rasterize_fwd``) and
    the backward's per-entry gradient rows.

    The stream is laid out by an upper bound (~2.5x the contributions) and rewritten every
    render; fresh buffers would cost a page fault and zeroing per touched page every time
    (~40-80 ms at 100k Gaussians / 512²). A buffer set is handed out again only when
    nothing but the pool refers to it (the autograd graph that saved it is gone), and at
    most ``keep`` sets are kept (the graph of the previous step is often still alive).
    """

    def __init__(self, keep: int = 2) -> None:
        self.keep = keep
        self.sets: list[tuple[np.ndarray, ...]] = []
        self.lock = threading.Lock()

    def acquire(self, n_stream: int, n_rec: int, n_col: int) -> tuple[np.ndarray, ...]:
        """(pixel index, exp(power), entry begin, entry end, gradient rows [n_rec * n_col])."""
        with self.lock:
            return self._acquire(n_stream, n_rec, n_col)

    def _acquire(self, n_stream: int, n_rec: int, n_col: int) -> tuple[np.ndarray, ...]:
        sizes = (n_stream, n_stream, n_rec, n_rec, n_rec * n_col)
        free = [i for i, s in enumerate(self.sets) if sys.getrefcount(s[0]) <= _POOL_REFS]
        for i in free:
            s = self.sets[i]
            if all(a.shape[0] >= n for a, n in zip(s, sizes)):
                return tuple(a[:n] for a, n in zip(s, sizes))
        # grow with headroom so that slowly changing scenes keep reusing the set
        grown = [int(n * 1.25) + 4096 for n in sizes]
        new = tuple(
            np.empty(n, dt)
            for n, dt in zip(grown, (np.uint8, np.float64, np.int64, np.int64, np.float64))
        )
        if free:
            self.sets[free[0]] = new  # replace a free set that is too small
        elif len(self.sets) < self.keep:
            self.sets.append(new)
        return tuple(a[:n] for a, n in zip(new, sizes))


# references to a pooled array that nobody else holds: the pool's tuple + getrefcount's
# argument (a slice handed out keeps its base alive, so it counts as a reference)
_POOL_REFS = 2
_STREAMS = _StreamPool()


class _RenderCPU(torch.autograd.Function):
    @staticmethod
    def forward(  # type: ignore[override]
        ctx,
        means: Tensor,
        quats: Tensor,
        scales: Tensor,
        opacities: Tensor,
        colors: Tensor,
        cam: CameraArrays,
        background: np.ndarray,
    ):
        k = _k()
        W, H = cam.width, cam.height
        m, q, s, o, c = (_f64(t) for t in (means, quats, scales, opacities, colors))
        camv = _cam_vector(cam)
        params, boxes, visible = k.project_fwd(m, q, s, o, camv, W, H, NEAR_PLANE, EPS2D)
        order = k.depth_order(params, visible)
        # gather the visible Gaussians into depth order: tile lists then read forward
        params_r, boxes_r, colors_r = k.gather_ranked(params, boxes, c, order)
        tiles_x = (W + TILE - 1) // TILE
        tiles_y = (H + TILE - 1) // TILE
        offsets, entries = k.bin_tiles(boxes_r, tiles_x, tiles_y)
        # the backward replays the forward's contributions; record them only if needed
        record = any(ctx.needs_input_grad[:5])
        if record:
            stream_start = k.stream_capacity(boxes_r, offsets, entries, tiles_x)
            n_stream, n_rec = int(stream_start[-1]), entries.shape[0]
        else:
            stream_start, n_stream, n_rec = np.zeros(offsets.shape[0], np.int64), 0, 0
        *stream, grad_rows = _STREAMS.acquire(n_stream, n_rec, k.N_GEOM + colors.shape[1])
        rgb, depth, trans, _last, used = k.rasterize_fwd(
            params_r,
            colors_r,
            boxes_r,
            offsets,
            entries,
            background,
            W,
            H,
            tiles_x,
            ALPHA_MAX,
            T_MIN,
            record,
            stream_start,
            *stream,
        )
        if record:
            ctx.saved = (
                (m, q, s, camv, visible, order),
                (params_r, colors_r, offsets, entries, trans, used, stream, grad_rows),
            )
        ctx.meta = (W, H, tiles_x, background, colors.dtype)
        dt = colors.dtype
        return (
            torch.from_numpy(rgb).to(dt),
            torch.from_numpy(1.0 - trans)[..., None].to(dt),
            torch.from_numpy(depth)[..., None].to(dt),
        )

    @staticmethod
    def backward(ctx, g_rgb: Tensor, g_alpha: Tensor, g_depth: Tensor):  # type: ignore[override]
        k = _k()
        (m, q, s, camv, visible, order), raster = ctx.saved
        params_r, colors_r, offsets, entries, trans, used, stream, grad_rows = raster
        W, H, tiles_x, background, dt = ctx.meta
        row_start = np.zeros(used.shape[0] + 1, np.int64)
        np.cumsum(used, out=row_start[1:])
        n_col = k.N_GEOM + colors_r.shape[1]
        by_rank = np.zeros((order.shape[0], n_col))
        # one thread runs the tiles in order: rows go straight into their ranks (same bits)
        direct = k.nb.get_num_threads() == 1
        per_entry = k.rasterize_bwd(
            params_r,
            colors_r,
            offsets,
            entries,
            background,
            W,
            H,
            tiles_x,
            ALPHA_MAX,
            trans,
            row_start,
            *stream,
            _f64(g_rgb),
            _f64(g_depth[..., 0]),
            _f64(g_alpha[..., 0]),
            grad_rows,
            direct,
            by_rank,
        )
        if not direct:
            k.sum_entry_rows(per_entry, row_start, offsets, entries, by_rank)
        del per_entry
        g2d = k.scatter_ranks(by_rank, order, m.shape[0])
        g_means, g_quats, g_scales = k.project_bwd(m, q, s, camv, W, H, EPS2D, visible, g2d)
        out = [
            torch.from_numpy(a).to(dt)
            for a in (g_means, g_quats, g_scales, g2d[:, 5], g2d[:, k.N_GEOM :])
        ]
        return (*out, None, None)


def render_cpu(
    means: Float[Tensor, "N 3"],
    quats_wxyz: Float[Tensor, "N 4"],
    scales: Float[Tensor, "N 3"],
    opacities: Float[Tensor, " N"],
    colors: Float[Tensor, "N C"],
    cam: CameraArrays,
    background: Float[Tensor, " C"] | None,
) -> tuple[Float[Tensor, "H W C"], Float[Tensor, "H W 1"], Float[Tensor, "H W 1"]]:
    """(rgb, alpha, depth) images, same semantics and dtype as the reference."""
    bg = (
        np.zeros(colors.shape[1])
        if background is None
        else np.ascontiguousarray(background.detach().cpu().numpy(), dtype=np.float64)
    )
    return _RenderCPU.apply(means, quats_wxyz, scales, opacities, colors, cam, bg)
