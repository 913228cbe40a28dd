"""Numba kernels of the CPU renderer: projection, tile binning, rasterisation, backwards.

Imported lazily by ``pipeline.render.cpu`` (importing numba costs ~0.5 s). Every kernel is
compiled once and cached on disk (``cache=True``; ``NUMBA_CACHE_DIR`` moves the cache).
All arithmetic is float64 whatever the caller's dtype: the keep/skip decisions (power
threshold, boxes, depth order) are then the reference's up to ~1e-15, so both backends
composite the same (Gaussian, pixel) pairs. ``exp`` is a vectorisable polynomial
(``exp_nonpos``, relative error <= 2e-14), not libm's.

Data layout:
- ``cam`` float64 [16]: R (9, row-major), t (3), fx, fy, cx, cy;
- ``params`` [N, 8]: (mx, my, a, b, c, opacity, power_min, depth) per Gaussian, where
  (a, b, c) is the conic Σ₂⁻¹ = [[a, b], [b, c]] and power_min = -ln(255·opacity);
- ``boxes`` [N, 4] int32 half-open pixel index ranges (x0, x1, y0, y1);
- the rasteriser sees the visible Gaussians gathered into depth order (rows of ``params``,
  ``colors`` and ``boxes`` are ranks), so a tile list is an increasing run of ranks and its
  reads go forward through memory;
- tile lists: ``offsets`` [tiles + 1], ``entries`` [E] ranks front to back.

Rasterisation walks each tile Gaussian by Gaussian, visiting only the pixels of the
Gaussian's box inside the tile. Pixels carry a transmittance, rows a bit mask of their
live pixels and a count of them (rows without any are skipped), and a tile stops when all
its pixels are done. Per (Gaussian, row) the 16 columns' powers and exp are evaluated at
once (vectorised), and only the pixels that are live, inside the box and above the 1/255
threshold are then visited (bit tricks, no per-pixel branches). The forward records every
composited (entry, pixel) with its exp(power) (a "contribution stream"); the backward
replays that stream entry by entry, back to front, recovering T_i = T_{i+1} / (1 - alpha_i)
from the final transmittance, without evaluating boxes, thresholds or exp again. Gradients
go into one row per processed tile entry (no write races), summed per Gaussian by
``sum_entry_rows`` (or added in place when one thread runs the tiles in order): results do
not depend on the thread count.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np
from llvmlite import binding as llvm_binding
from llvmlite import ir as llir
from numba.core import cgutils
from numba.core import types as nbtypes
from numba.extending import intrinsic

# llvm.prefetch is overloaded on the pointer type: opaque pointers from LLVM 15 on
_PREFETCH = "llvm.prefetch.p0" if llvm_binding.llvm_version_info >= (15,) else "llvm.prefetch.p0i8"


@intrinsic
def prefetch_row(typingctx, arr, idx):  # pragma: no cover - compiled
    """A prefetch hint (read, keep in all cache levels) for row ``idx`` of an array: the
    rasterisers ask for the next tile entry's rows while they work on the current one,
    whose pixels take far longer than the cache miss (~10-15 % of both kernels)."""

    def codegen(context, builder, sig, args):
        aryty = sig.args[0]
        ary = context.make_array(aryty)(context, builder, args[0])
        stride = cgutils.unpack_tuple(builder, ary.strides, aryty.ndim)[0]
        base = builder.ptrtoint(ary.data, llir.IntType(64))
        ptr = builder.inttoptr(
            builder.add(base, builder.mul(args[1], stride)), llir.IntType(8).as_pointer()
        )
        i32 = llir.IntType(32)
        fnty = llir.FunctionType(llir.VoidType(), [ptr.type, i32, i32, i32])
        fn = cgutils.get_or_insert_function(builder.module, fnty, _PREFETCH)
        builder.call(fn, [ptr, llir.Constant(i32, 0), llir.Constant(i32, 3), llir.Constant(i32, 1)])
        return context.get_dummy_value()

    return nbtypes.none(arr, nbtypes.int64), codegen


TILE = 16
TILE_PIX = TILE * TILE
TILE_SHIFT = 4  # log2(TILE): a tile pixel index is row << TILE_SHIFT | column
N_GEOM = 7  # per-entry gradient columns before the colours: mx, my, a, b, c, opacity, depth


@nb.njit(cache=True, inline="always")
def _fov_limits(cam, width, height):  # pragma: no cover - compiled
    """Bounds on x/z and y/z (1.3x the half field of view) for the Jacobian's clamp."""
    fx, fy, cx, cy = cam[12], cam[13], cam[14], cam[15]
    lxp = (width - cx) / fx + 0.3 * (0.5 * width / fx)
    lxn = cx / fx + 0.3 * (0.5 * width / fx)
    lyp = (height - cy) / fy + 0.3 * (0.5 * height / fy)
    lyn = cy / fy + 0.3 * (0.5 * height / fy)
    return lxp, lxn, lyp, lyn


@nb.njit(cache=True, inline="always")
def _to_camera(cam, means, i):  # pragma: no cover - compiled
    m0, m1, m2 = means[i, 0], means[i, 1], means[i, 2]
    x = cam[0] * m0 + cam[1] * m1 + cam[2] * m2 + cam[9]
    y = cam[3] * m0 + cam[4] * m1 + cam[5] * m2 + cam[10]
    z = cam[6] * m0 + cam[7] * m1 + cam[8] * m2 + cam[11]
    return x, y, z


@nb.njit(cache=True, inline="always")
def _jacobian_times_view(cam, x, rz, y, lxp, lxn, lyp, lyn):  # pragma: no cover - compiled
    """(x/z, y/z) clamped, then T = J R (2x3, row-major): the projection's Jacobian at the
    clamped point times the view rotation."""
    fx, fy = cam[12], cam[13]
    xr = min(max(x * rz, -lxn), lxp)
    yr = min(max(y * rz, -lyn), lyp)
    j00 = fx * rz
    j02 = -fx * xr * rz
    j11 = fy * rz
    j12 = -fy * yr * rz
    t00 = j00 * cam[0] + j02 * cam[6]
    t01 = j00 * cam[1] + j02 * cam[7]
    t02 = j00 * cam[2] + j02 * cam[8]
    t10 = j11 * cam[3] + j12 * cam[6]
    t11 = j11 * cam[4] + j12 * cam[7]
    t12 = j11 * cam[5] + j12 * cam[8]
    return xr, yr, t00, t01, t02, t10, t11, t12


@nb.njit(cache=True, inline="always")
def _conic(t00, t01, t02, t10, t11, t12, q, s0, s1, s2, eps2d):  # pragma: no cover - compiled
    """B = T Rq and A = B diag(s) (2x3, row-major; ``q`` is ``_quat_matrix``'s 9-tuple),
    then the conic (a, b, c) of Σ₂ = A Aᵀ + eps2d I. Returns B (6), A (6), a, b, c flat:
    nested tuples trip numba's parfor analysis."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = q
    b00 = t00 * r00 + t01 * r10 + t02 * r20
    b01 = t00 * r01 + t01 * r11 + t02 * r21
    b02 = t00 * r02 + t01 * r12 + t02 * r22
    b10 = t10 * r00 + t11 * r10 + t12 * r20
    b11 = t10 * r01 + t11 * r11 + t12 * r21
    b12 = t10 * r02 + t11 * r12 + t12 * r22
    a00, a01, a02 = b00 * s0, b01 * s1, b02 * s2
    a10, a11, a12 = b10 * s0, b11 * s1, b12 * s2
    s00 = a00 * a00 + a01 * a01 + a02 * a02 + eps2d
    s01 = a00 * a10 + a01 * a11 + a02 * a12
    s11 = a10 * a10 + a11 * a11 + a12 * a12 + eps2d
    det = s00 * s11 - s01 * s01
    return (
        b00, b01, b02, b10, b11, b12,
        a00, a01, a02, a10, a11, a12,
        s11 / det, -s01 / det, s00 / det,
    )  # fmt: skip


@nb.njit(cache=True, parallel=True)
def project_fwd(means, quats, scales, opacities, cam, width, height, near, eps2d):
    """Screen-space parameters, boxes and a visibility flag per Gaussian (float64)."""
    n = means.shape[0]
    params = np.zeros((n, 8))
    boxes = np.zeros((n, 4), np.int32)
    visible = np.zeros(n, np.bool_)
    fx, fy, cx, cy = cam[12], cam[13], cam[14], cam[15]
    lxp, lxn, lyp, lyn = _fov_limits(cam, width, height)
    lim = float(max(width, height) + 2)
    for i in nb.prange(n):
        x, y, z = _to_camera(cam, means, i)
        params[i, 7] = z
        opa = opacities[i]
        params[i, 5] = opa
        params[i, 6] = -math.log(255.0 * opa) if opa > 0 else np.inf
        if z < near or opa * 255.0 < 1.0:
            continue
        rz = 1.0 / z
        u = fx * x * rz + cx
        v = fy * y * rz + cy
        _, _, t00, t01, t02, t10, t11, t12 = _jacobian_times_view(cam, x, rz, y, lxp, lxn, lyp, lyn)
        s0, s1, s2 = scales[i, 0], scales[i, 1], scales[i, 2]
        cov = _conic(t00, t01, t02, t10, t11, t12, _quat_matrix(quats, i), s0, s1, s2, eps2d)
        ca, cb, cc = cov[12], cov[13], cov[14]
        params[i, 0] = u
        params[i, 1] = v
        params[i, 2] = ca
        params[i, 3] = cb
        params[i, 4] = cc
        r2 = -2.0 * params[i, 6]
        detc = max(ca * cc - cb * cb, 1e-300)
        hx = math.sqrt(r2 * cc / detc) * (1 + 1e-4) + 1e-4
        hy = math.sqrt(r2 * ca / detc) * (1 + 1e-4) + 1e-4
        if not (math.isfinite(u) and math.isfinite(v) and math.isfinite(hx) and math.isfinite(hy)):
            continue
        bx0 = min(max(math.ceil(min(max(u - hx - 0.5, -1.0), lim)), 0), width)
        bx1 = min(max(math.floor(min(max(u + hx - 0.5, -2.0), lim)) + 1, 0), width)
        by0 = min(max(math.ceil(min(max(v - hy - 0.5, -1.0), lim)), 0), height)
        by1 = min(max(math.floor(min(max(v + hy - 0.5, -2.0), lim)) + 1, 0), height)
        if bx0 < bx1 and by0 < by1:
            boxes[i, 0] = bx0
            boxes[i, 1] = bx1
            boxes[i, 2] = by0
            boxes[i, 3] = by1
            visible[i] = True
    return params, boxes, visible


@nb.njit(cache=True, inline="always")
def _quat_matrix(quats, i):  # pragma: no cover - compiled
    qw, qx, qy, qz = quats[i, 0], quats[i, 1], quats[i, 2], quats[i, 3]
    inv = 1.0 / math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
    w, x, y, z = qw * inv, qx * inv, qy * inv, qz * inv
    return (
        1 - 2 * (y * y + z * z),
        2 * (x * y - w * z),
        2 * (x * z + w * y),
        2 * (x * y + w * z),
        1 - 2 * (x * x + z * z),
        2 * (y * z - w * x),
        2 * (x * z - w * y),
        2 * (y * z + w * x),
        1 - 2 * (x * x + y * y),
    )


@nb.njit(cache=True, parallel=True)
def project_bwd(means, quats, scales, cam, width, height, eps2d, visible, g2d):
    """Gradients of means, quats and scales from those of (mx, my, a, b, c, depth).

    ``g2d`` has columns (mx, my, a, b, c, -, depth) as produced by ``scatter_ranks``.
    Recomputes the forward per Gaussian, then applies the chain rule by hand.
    """
    n = means.shape[0]
    g_means = np.zeros((n, 3))
    g_quats = np.zeros((n, 4))
    g_scales = np.zeros((n, 3))
    fx, fy = cam[12], cam[13]
    lxp, lxn, lyp, lyn = _fov_limits(cam, width, height)
    for i in nb.prange(n):
        if not visible[i]:
            continue
        x, y, z = _to_camera(cam, means, i)
        rz = 1.0 / z
        xs = x * rz
        ys = y * rz
        in_x = 1.0 if (-lxn <= xs <= lxp) else 0.0
        in_y = 1.0 if (-lyn <= ys <= lyp) else 0.0
        xr, yr, t00, t01, t02, t10, t11, t12 = _jacobian_times_view(
            cam, x, rz, y, lxp, lxn, lyp, lyn
        )
        qw, qx, qy, qz = quats[i, 0], quats[i, 1], quats[i, 2], quats[i, 3]
        qn = math.sqrt(qw * qw + qx * qx + qy * qy + qz * qz)
        w, qx_, qy_, qz_ = qw / qn, qx / qn, qy / qn, qz / qn
        q = _quat_matrix(quats, i)
        r00, r01, r02, r10, r11, r12, r20, r21, r22 = q
        s0, s1, s2 = scales[i, 0], scales[i, 1], scales[i, 2]
        # B = T Rq (2x3), A = B S
        b00, b01, b02, b10, b11, b12, a00, a01, a02, a10, a11, a12, ca, cb, cc = _conic(
            t00, t01, t02, t10, t11, t12, q, s0, s1, s2, eps2d
        )
        g_u, g_v = g2d[i, 0], g2d[i, 1]
        g_ca, g_cb, g_cc = g2d[i, 2], g2d[i, 3], g2d[i, 4]
        g_zd = g2d[i, 6]
        # conic -> 2D covariance (s01 appears twice in the symmetric matrix)
        g_s00 = -(g_ca * ca * ca + g_cb * ca * cb + g_cc * cb * cb)
        g_s11 = -(g_ca * cb * cb + g_cb * cb * cc + g_cc * cc * cc)
        g_s01 = -(2.0 * g_ca * ca * cb + g_cb * (ca * cc + cb * cb) + 2.0 * g_cc * cb * cc)
        # covariance -> A rows
        ga00 = 2.0 * g_s00 * a00 + g_s01 * a10
        ga01 = 2.0 * g_s00 * a01 + g_s01 * a11
        ga02 = 2.0 * g_s00 * a02 + g_s01 * a12
        ga10 = 2.0 * g_s11 * a10 + g_s01 * a00
        ga11 = 2.0 * g_s11 * a11 + g_s01 * a01
        ga12 = 2.0 * g_s11 * a12 + g_s01 * a02
        # A = B S: scales
        g_scales[i, 0] = ga00 * b00 + ga10 * b10
        g_scales[i, 1] = ga01 * b01 + ga11 * b11
        g_scales[i, 2] = ga02 * b02 + ga12 * b12
        gb00, gb01, gb02 = ga00 * s0, ga01 * s1, ga02 * s2
        gb10, gb11, gb12 = ga10 * s0, ga11 * s1, ga12 * s2
        # B = T Rq: gRq = Tᵀ gB, gT = gB Rqᵀ
        g00 = t00 * gb00 + t10 * gb10
        g01 = t00 * gb01 + t10 * gb11
        g02 = t00 * gb02 + t10 * gb12
        g10 = t01 * gb00 + t11 * gb10
        g11 = t01 * gb01 + t11 * gb11
        g12 = t01 * gb02 + t11 * gb12
        g20 = t02 * gb00 + t12 * gb10
        g21 = t02 * gb01 + t12 * gb11
        g22 = t02 * gb02 + t12 * gb12
        gt00 = gb00 * r00 + gb01 * r01 + gb02 * r02
        gt01 = gb00 * r10 + gb01 * r11 + gb02 * r12
        gt02 = gb00 * r20 + gb01 * r21 + gb02 * r22
        gt10 = gb10 * r00 + gb11 * r01 + gb12 * r02
        gt11 = gb10 * r10 + gb11 * r11 + gb12 * r12
        gt12 = gb10 * r20 + gb11 * r21 + gb12 * r22
        # rotation matrix -> normalised quaternion -> raw quaternion
        gw = 2.0 * (-qz_ * g01 + qy_ * g02 + qz_ * g10 - qx_ * g12 - qy_ * g20 + qx_ * g21)
        gx = 2.0 * (
            qy_ * g01
            + qz_ * g02
            + qy_ * g10
            - 2.0 * qx_ * g11
            - w * g12
            + qz_ * g20
            + w * g21
            - 2.0 * qx_ * g22
        )
        gy = 2.0 * (
            -2.0 * qy_ * g00
            + qx_ * g01
            + w * g02
            + qx_ * g10
            + qz_ * g12
            - w * g20
            + qz_ * g21
            - 2.0 * qy_ * g22
        )
        gz = 2.0 * (
            -2.0 * qz_ * g00
            - w * g01
            + qx_ * g02
            + w * g10
            - 2.0 * qz_ * g11
            + qy_ * g12
            + qx_ * g20
            + qy_ * g21
        )
        dot = w * gw + qx_ * gx + qy_ * gy + qz_ * gz
        g_quats[i, 0] = (gw - w * dot) / qn
        g_quats[i, 1] = (gx - qx_ * dot) / qn
        g_quats[i, 2] = (gy - qy_ * dot) / qn
        g_quats[i, 3] = (gz - qz_ * dot) / qn
        # T = J R: gJ = gT Rᵀ (only the four non-zero entries of J matter)
        gj00 = gt00 * cam[0] + gt01 * cam[1] + gt02 * cam[2]
        gj02 = gt00 * cam[6] + gt01 * cam[7] + gt02 * cam[8]
        gj11 = gt10 * cam[3] + gt11 * cam[4] + gt12 * cam[5]
        gj12 = gt10 * cam[6] + gt11 * cam[7] + gt12 * cam[8]
        g_xr = -gj02 * fx * rz
        g_yr = -gj12 * fy * rz
        g_rz = (
            gj00 * fx
            + gj11 * fy
            - gj02 * fx * xr
            - gj12 * fy * yr
            + g_u * fx * x
            + g_v * fy * y
            + g_xr * x * in_x
            + g_yr * y * in_y
        )
        g_x = g_u * fx * rz + g_xr * rz * in_x
        g_y = g_v * fy * rz + g_yr * rz * in_y
        g_z = g_zd - g_rz * rz * rz
        # camera point -> world mean: g_m = Rᵀ g_p
        g_means[i, 0] = cam[0] * g_x + cam[3] * g_y + cam[6] * g_z
        g_means[i, 1] = cam[1] * g_x + cam[4] * g_y + cam[7] * g_z
        g_means[i, 2] = cam[2] * g_x + cam[5] * g_y + cam[8] * g_z
    return g_means, g_quats, g_scales


@nb.njit(cache=True)
def depth_order(params, visible):  # pragma: no cover - compiled
    """Visible Gaussian ids sorted by depth, ties by id: a stable LSD radix sort on the
    bit patterns of the (positive, >= near plane) float64 depths."""
    cur = np.nonzero(visible)[0].astype(np.int64)
    n = cur.shape[0]
    keys = np.ascontiguousarray(params[:, 7]).view(np.uint64)[cur]
    tmp = np.empty_like(cur)
    ktmp = np.empty_like(keys)
    counts = np.zeros(257, np.int64)
    for shift in range(0, 64, 8):
        counts[:] = 0
        sh = np.uint64(shift)
        for i in range(n):
            counts[((keys[i] >> sh) & np.uint64(255)) + 1] += 1
        if counts.max() == n:
            continue  # every key has the same digit here
        for d in range(256):
            counts[d + 1] += counts[d]
        for i in range(n):
            d = (keys[i] >> sh) & np.uint64(255)
            j = counts[d]
            tmp[j] = cur[i]
            ktmp[j] = keys[i]
            counts[d] = j + 1
        cur, tmp = tmp, cur
        keys, ktmp = ktmp, keys
    return cur


@nb.njit(cache=True)
def bin_tiles(boxes, tiles_x, tiles_y):  # pragma: no cover - compiled
    """Per-tile lists of rows of ``boxes`` (already in depth order), front to back."""
    n_tiles = tiles_x * tiles_y
    counts = np.zeros(n_tiles + 1, np.int64)
    for g in range(boxes.shape[0]):
        for ty in range(boxes[g, 2] // TILE, (boxes[g, 3] - 1) // TILE + 1):
            for tx in range(boxes[g, 0] // TILE, (boxes[g, 1] - 1) // TILE + 1):
                counts[ty * tiles_x + tx + 1] += 1
    offsets = np.cumsum(counts)
    cursor = offsets[:-1].copy()
    entries = np.empty(offsets[-1], np.int32)
    for g in range(boxes.shape[0]):
        for ty in range(boxes[g, 2] // TILE, (boxes[g, 3] - 1) // TILE + 1):
            for tx in range(boxes[g, 0] // TILE, (boxes[g, 1] - 1) // TILE + 1):
                t = ty * tiles_x + tx
                entries[cursor[t]] = g
                cursor[t] += 1
    return offsets, entries


@nb.njit(cache=True, parallel=True)
def gather_ranked(params, boxes, colors, order):  # pragma: no cover - compiled
    """Rows of ``params``, ``boxes`` and ``colors`` in depth order (rank r = ``order[r]``)."""
    n = order.shape[0]
    C = colors.shape[1]
    p_r = np.empty((n, params.shape[1]))
    b_r = np.empty((n, 4), np.int32)
    c_r = np.empty((n, C))
    for r in nb.prange(n):
        g = order[r]
        for j in range(params.shape[1]):
            p_r[r, j] = params[g, j]
        for j in range(4):
            b_r[r, j] = boxes[g, j]
        for j in range(C):
            c_r[r, j] = colors[g, j]
    return p_r, b_r, c_r


@nb.njit(cache=True, parallel=True)
def stream_capacity(boxes, offsets, entries, tiles_x):  # pragma: no cover - compiled
    """Per tile, where its contribution stream starts: an upper bound of the (pixel, entry)
    contributions of every tile (the area of each entry's box inside the tile), as
    cumulative offsets [tiles + 1]."""
    n_tiles = offsets.shape[0] - 1
    cap = np.zeros(n_tiles + 1, np.int64)
    for t in nb.prange(n_tiles):
        ty = t // tiles_x
        tx = t - ty * tiles_x
        x0 = tx * TILE
        y0 = ty * TILE
        s = 0
        for e in range(offsets[t], offsets[t + 1]):
            g = entries[e]
            w = min(boxes[g, 1], x0 + TILE) - max(boxes[g, 0], x0)
            h = min(boxes[g, 3], y0 + TILE) - max(boxes[g, 2], y0)
            s += w * h
        cap[t + 1] = s
    return np.cumsum(cap)


@intrinsic
def lowest_bit(typingctx, x):  # pragma: no cover - compiled
    """Index of the lowest set bit of a non-zero int64 (count trailing zeros)."""

    def codegen(context, builder, sig, args):
        i64 = llir.IntType(64)
        fnty = llir.FunctionType(i64, [i64, llir.IntType(1)])
        fn = cgutils.get_or_insert_function(builder.module, fnty, "llvm.cttz.i64")
        return builder.call(fn, [args[0], llir.Constant(llir.IntType(1), 1)])

    return nbtypes.int64(nbtypes.int64), codegen


@nb.njit(cache=True, inline="always")
def exp_nonpos(x):  # pragma: no cover - compiled
    """exp(x) for -16 <= x <= 0 in plain arithmetic, so that a loop of it vectorises (a
    libm call per pixel, and the register spills around it, cost ~15 % of the forward):
    exp(x / 64) by its degree-11 Taylor polynomial, squared six times. Relative error
    <= 2e-14 on [-16, 0] (tested against math.exp)."""
    r = x * 0.015625
    p = 1.0 / 39916800.0
    p = p * r + 1.0 / 3628800.0
    p = p * r + 1.0 / 362880.0
    p = p * r + 1.0 / 40320.0
    p = p * r + 1.0 / 5040.0
    p = p * r + 1.0 / 720.0
    p = p * r + 1.0 / 120.0
    p = p * r + 1.0 / 24.0
    p = p * r + 1.0 / 6.0
    p = p * r + 0.5
    p = p * r + 1.0
    p = p * r + 1.0
    p = p * p  # six squarings, unrolled (a loop here stops the vectorisation)
    p = p * p
    p = p * p
    p = p * p
    p = p * p
    return p * p


@nb.njit(cache=True, parallel=True)
def rasterize_fwd(
    params,
    colors,
    boxes,
    offsets,
    entries,
    background,
    width,
    height,
    tiles_x,
    alpha_max,
    t_min,
    record,
    stream_start,
    s_pix,
    s_ex,
    e_begin,
    e_end,
):  # pragma: no cover - compiled
    """Returns rgb [H, W, C] (background composited), depth [H, W], final transmittance
    [H, W], per pixel how many entries of its tile list were processed, per tile the
    largest of those counts (the entries the backward has to visit). If ``record``, it
    also fills the contribution stream for the backward: for every composited (entry,
    pixel) in visiting order the pixel's index in its tile (``s_pix``, uint8) and
    ``exp(power)`` (``s_ex``, float64), tile t's run starting at ``stream_start[t]``,
    entry e's contributions at ``[e_begin[e], e_end[e])``. The stream arrays are sized by
    the bound of ``stream_capacity``; pages never written are never touched (allocate
    them with ``np.empty``), so they cost memory per contribution, not per bound.
    Per (entry, row) the powers and ``exp`` of all 16 columns of the tile row are computed
    first (a fixed trip count LLVM vectorises) with a bit mask of the columns at or above
    the threshold; the set bits of (live & above & inside the box) are then composited
    lowest first by trailing-zero count, so no per-pixel branch guesses wrong."""
    C = colors.shape[1]
    rgb3 = C == 3
    out_rgb = np.empty((height, width, C))
    out_depth = np.empty((height, width))
    out_t = np.empty((height, width))
    out_last = np.empty((height, width), np.int32)
    n_tiles = offsets.shape[0] - 1
    used = np.zeros(n_tiles, np.int64)
    for t in nb.prange(n_tiles):
        ty = t // tiles_x
        tx = t - ty * tiles_x
        x0 = tx * TILE
        y0 = ty * TILE
        x1 = min(x0 + TILE, width)
        y1 = min(y0 + TILE, height)
        trans = np.ones(TILE_PIX)
        acc = np.zeros((TILE_PIX, C))
        accd = np.zeros(TILE_PIX)
        row_left = np.full(TILE, x1 - x0, np.int32)
        # live pixels of each row as bits (column c = bit c): a register test per pixel
        row_live = np.full(TILE, (1 << (x1 - x0)) - 1, np.int64)
        e0 = offsets[t]
        e1 = offsets[t + 1]
        last = np.full(TILE_PIX, e1 - e0, np.int32)
        n_left = (x1 - x0) * (y1 - y0)
        buf_e = np.empty(TILE)
        cur = stream_start[t] if record else 0
        for e in range(e0, e1):
            if record:
                e_begin[e] = cur
            if e + 1 < e1:  # the next entry's rows are a cache miss away: ask early
                gn = np.int64(entries[e + 1])
                prefetch_row(params, gn)
                prefetch_row(colors, gn)
                prefetch_row(boxes, gn)
            g = entries[e]
            mx = params[g, 0]
            my = params[g, 1]
            ca = params[g, 2]
            cb = params[g, 3]
            cc = params[g, 4]
            opa = params[g, 5]
            pmin = params[g, 6]
            z = params[g, 7]
            if rgb3:
                c0 = colors[g, 0]
                c1 = colors[g, 1]
                c2 = colors[g, 2]
            else:
                c0 = c1 = c2 = 0.0
            bx0 = max(boxes[g, 0], x0)
            bx1 = min(boxes[g, 1], x1)
            for py in range(max(boxes[g, 2], y0), min(boxes[g, 3], y1)):
                r = py - y0
                if row_left[r] == 0:
                    continue
                dy = py + 0.5 - my
                base = r * TILE - x0
                # the whole tile row at once (fixed trip count: vectorised, no calls); the
                # power expression is the reference's, so the keep/skip test below is too
                keep = np.int64(0)
                for j in range(TILE):
                    dxj = (x0 + j) + 0.5 - mx
                    pw = -0.5 * (ca * dxj * dxj + cc * dy * dy) - cb * dxj * dy
                    buf_e[j] = exp_nonpos(max(pw, -16.0))
                    keep |= np.int64(pw >= pmin) << j
                # the row's live pixels inside the box above the threshold, lowest first
                todo = row_live[r] & keep & (((np.int64(1) << (bx1 - bx0)) - 1) << (bx0 - x0))
                while todo:
                    j = lowest_bit(todo)
                    todo &= todo - 1
                    px = x0 + j
                    li = base + px
                    ex = buf_e[j]
                    alpha = min(alpha_max, opa * ex)
                    tr = trans[li]
                    t_next = tr * (1.0 - alpha)
                    if t_next < t_min:
                        row_live[r] &= ~(np.int64(1) << j)
                        last[li] = e - e0
                        n_left -= 1
                        row_left[r] -= 1
                        continue
                    w = alpha * tr
                    if rgb3:  # the common case, unrolled (~10% of the forward)
                        acc[li, 0] += w * c0
                        acc[li, 1] += w * c1
                        acc[li, 2] += w * c2
                    else:
                        for k in range(C):
                            acc[li, k] += w * colors[g, k]
                    accd[li] += w * z
                    trans[li] = t_next
                    if record:
                        s_pix[cur] = li
                        s_ex[cur] = ex
                        cur += 1
            if record:
                e_end[e] = cur
            if n_left == 0:
                break
        for py in range(y0, y1):
            for px in range(x0, x1):
                li = (py - y0) * TILE + (px - x0)
                tr = trans[li]
                for k in range(C):
                    out_rgb[py, px, k] = acc[li, k] + tr * background[k]
                out_depth[py, px] = accd[li]
                out_t[py, px] = tr
                out_last[py, px] = last[li]
                used[t] = max(used[t], last[li])
    return out_rgb, out_depth, out_t, out_last, used


@nb.njit(cache=True, parallel=True)
def rasterize_bwd(
    params,
    colors,
    offsets,
    entries,
    background,
    width,
    height,
    tiles_x,
    alpha_max,
    out_t,
    row_start,
    s_pix,
    s_ex,
    e_begin,
    e_end,
    g_rgb,
    g_depth,
    g_alpha,
    grad_rows,
    direct,
    by_rank,
):  # pragma: no cover - compiled
    """Gradient rows (mx, my, a, b, c, opacity, depth, colours...) for the entries the
    forward processed: entry ``offsets[t] + i`` of tile t (i < used[t]) has row
    ``row_start[t] + i`` of the returned [row_start[-1], 7 + C] array, a view of the
    flat buffer ``grad_rows`` (at least that long). With ``direct`` (one thread only:
    tiles then run in order) each row is added to ``by_rank`` [ranks, 7 + C] of its rank
    instead, in the order ``sum_entry_rows`` would add it: the same bits, without
    writing and re-reading the rows.

    Replays the forward's contribution stream entry by entry, back to front (within an
    entry in the forward's pixel order), so neither the boxes, the 1/255 test nor exp are
    evaluated again. With U the colour composited behind Gaussian i (U <- U + alpha_i
    (c_i - U), starting from the background): dC/dalpha_i = T_i (c_i - U), likewise for
    depth (from 0), and d(1 - T_final)/dalpha_i = T_final / (1 - alpha_i). Only the
    projection of (U, U_z) on the pixel's output gradient is needed, so each pixel carries
    one scalar for it.
    """
    C = colors.shape[1]
    rgb3 = C == 3
    n_tiles = offsets.shape[0] - 1
    grads = grad_rows[: row_start[n_tiles] * (N_GEOM + C)].reshape((row_start[n_tiles], N_GEOM + C))
    for t in nb.prange(n_tiles):
        n_used = row_start[t + 1] - row_start[t]
        if n_used == 0:
            continue
        e0 = offsets[t]
        r0 = row_start[t] - e0
        ty = t // tiles_x
        tx = t - ty * tiles_x
        x0 = tx * TILE
        y0 = ty * TILE
        x1 = min(x0 + TILE, width)
        y1 = min(y0 + TILE, height)
        trans = np.ones(TILE_PIX)
        t_final = np.zeros(TILE_PIX)
        behind = np.zeros(TILE_PIX)  # (U, U_z) . (dL/dC, dL/dD)
        gr = np.zeros((TILE_PIX, C))
        gz_pix = np.zeros(TILE_PIX)
        ga_pix = np.zeros(TILE_PIX)
        gcol = np.zeros(C)
        vals = np.empty(N_GEOM + C)
        for py in range(y0, y1):
            r = py - y0
            for px in range(x0, x1):
                li = r * TILE + (px - x0)
                tf = out_t[py, px]
                trans[li] = tf
                t_final[li] = tf
                b = 0.0
                for k in range(C):
                    gk = g_rgb[py, px, k]
                    gr[li, k] = gk
                    b += background[k] * gk
                behind[li] = b
                gz_pix[li] = g_depth[py, px]
                ga_pix[li] = g_alpha[py, px]
        for e in range(e0 + n_used - 1, e0 - 1, -1):
            if e > e0:  # prefetch the next (earlier) entry's rows
                gn = np.int64(entries[e - 1])
                prefetch_row(params, gn)
                prefetch_row(colors, gn)
                if direct:
                    prefetch_row(by_rank, gn)
                # its stream segment lies just before this one's: the replay walks the
                # stream backwards entry by entry, which the hardware prefetcher misses
                for s in range(e_begin[e - 1], e_end[e - 1], 8):
                    prefetch_row(s_ex, s)
                prefetch_row(s_pix, e_begin[e - 1])
            g = entries[e]
            mx = params[g, 0]
            my = params[g, 1]
            ca = params[g, 2]
            cb = params[g, 3]
            cc = params[g, 4]
            opa = params[g, 5]
            z = params[g, 7]
            m_x = 0.0  # first and second moments of d_p over the entry's pixels
            m_y = 0.0
            m_xx = 0.0
            m_xy = 0.0
            m_yy = 0.0
            d_o = 0.0
            d_z = 0.0
            for k in range(C):
                gcol[k] = 0.0
            gc0 = gc1 = gc2 = 0.0
            if rgb3:
                c0 = colors[g, 0]
                c1 = colors[g, 1]
                c2 = colors[g, 2]
            else:
                c0 = c1 = c2 = 0.0
            for s in range(e_begin[e], e_end[e]):
                li = np.int64(s_pix[s])
                ex = s_ex[s]
                dx = (x0 + (li & (TILE - 1))) + 0.5 - mx
                dy = (y0 + (li >> TILE_SHIFT)) + 0.5 - my
                raw = opa * ex
                alpha = min(alpha_max, raw)
                inv_om = 1.0 / (1.0 - alpha)
                t_i = trans[li] * inv_om
                trans[li] = t_i
                w = alpha * t_i
                gd = gz_pix[li]
                cg = z * gd
                if rgb3:
                    g0 = gr[li, 0]
                    g1 = gr[li, 1]
                    g2 = gr[li, 2]
                    gc0 += w * g0
                    gc1 += w * g1
                    gc2 += w * g2
                    cg += c0 * g0
                    cg += c1 * g1
                    cg += c2 * g2
                else:
                    for k in range(C):
                        gk = gr[li, k]
                        gcol[k] += w * gk
                        cg += colors[g, k] * gk
                d_z += w * gd
                bh = behind[li]
                behind[li] = bh + alpha * (cg - bh)
                if raw <= alpha_max:
                    d_alpha = (cg - bh) * t_i + ga_pix[li] * t_final[li] * inv_om
                    d_o += ex * d_alpha
                    d_p = alpha * d_alpha
                    pdx = d_p * dx
                    pdy = d_p * dy
                    m_x += pdx
                    m_y += pdy
                    m_xx += pdx * dx
                    m_xy += pdx * dy
                    m_yy += pdy * dy
            # d power / d(mx, my, a, b, c) = (a dx + b dy, b dx + c dy, -dx²/2, -dx dy, -dy²/2)
            vals[0] = ca * m_x + cb * m_y
            vals[1] = cb * m_x + cc * m_y
            vals[2] = -0.5 * m_xx
            vals[3] = -m_xy
            vals[4] = -0.5 * m_yy
            vals[5] = d_o
            vals[6] = d_z
            if rgb3:
                gcol[0] = gc0
                gcol[1] = gc1
                gcol[2] = gc2
            for k in range(C):
                vals[N_GEOM + k] = gcol[k]
            if direct:
                for j in range(N_GEOM + C):
                    by_rank[g, j] += vals[j]
            else:
                for j in range(N_GEOM + C):
                    grads[r0 + e, j] = vals[j]
    return grads


@nb.njit(cache=True)
def sum_entry_rows(grads, row_start, offsets, entries, by_rank):  # pragma: no cover
    """Add the per-entry gradient rows to ``by_rank`` [ranks, 7 + C] in a fixed order
    (tiles in order; a tile's ranks increase, so reads and writes go forward)."""
    n_col = grads.shape[1]
    for t in range(offsets.shape[0] - 1):
        e0 = offsets[t]
        for i in range(row_start[t + 1] - row_start[t]):
            r = entries[e0 + i]
            row = row_start[t] + i
            for j in range(n_col):
                by_rank[r, j] += grads[row, j]


@nb.njit(cache=True)
def scatter_ranks(by_rank, order, n_gaussians):  # pragma: no cover - compiled
    """Per-Gaussian rows [n_gaussians, 7 + C] of the original (unsorted) Gaussians; rank r
    is Gaussian ``order[r]``; invisible Gaussians get zeros."""
    n_col = by_rank.shape[1]
    out = np.zeros((n_gaussians, n_col))
    for r in range(order.shape[0]):
        g = order[r]
        for j in range(n_col):
            out[g, j] = by_rank[r, j]
    return out
