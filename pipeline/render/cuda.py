"""CUDA path: gsplat's ``rasterization`` (classic mode, RGB+D), imported lazily.

This is the only place that knows gsplat. Boundary conversions:
- quaternions: gsplat documents ``quats`` as wxyz ("wxyz convension"), our order, so they
  pass unchanged (gsplat normalises them);
- camera: gsplat takes ``viewmats`` [C, 4, 4] world->camera with OpenCV axes and ``Ks``
  [C, 3, 3], which is exactly our ``viewmat``/``K``; we add the camera batch axis;
- depth: "RGB+D" appends the accumulated depth ``sum w_i z_i`` as a last channel (gsplat pads
  the background with 0 for it), the same quantity as our ``depth``.

Known differences from the reference (documented in docs/render.md): gsplat clamps alpha at
0.999 (ours 0.99), stops at ``T <= 1e-4`` (ours ``T < 1e-4``) and caps the box at 3.33 sigma
for opacities above ~0.998; it evaluates every pixel of a touched tile, which, with the
opacity-aware boxes of gsplat >= 1.4, gives the same set of pixels as our boxes.
"""

from __future__ import annotations

import torch
from jaxtyping import Float
from torch import Tensor

from pipeline.render.projection import CameraArrays
from pipeline.render.types import EPS2D, NEAR_PLANE, RenderError


def gsplat_available() -> bool:
    try:
        import gsplat  # noqa: F401
    except Exception:  # noqa: BLE001 - a broken install (missing CUDA libs) is "unavailable"
        return False
    return True


def render_gsplat(
    means: Float[Tensor, "N 3"],
    quats_wxyz: Float[Tensor, "N 4"],
    scales: Float[Tensor, "N 3"],
    opacities: Float[Tensor, " N"],
    colors: Float[Tensor, "N C"],
    cam: CameraArrays,
    background: Float[Tensor, " C"] | None,
) -> tuple[Float[Tensor, "H W C"], Float[Tensor, "H W 1"], Float[Tensor, "H W 1"]]:
    try:
        from gsplat import rasterization
    except Exception as exc:  # noqa: BLE001 - report any import failure the same way
        raise RenderError(f"backend='cuda' needs gsplat, which failed to import: {exc}") from exc
    device = means.device
    C = colors.shape[1]
    H, W = cam.height, cam.width
    if means.shape[0] == 0:
        bg = background if background is not None else colors.new_zeros(C)
        rgb = bg.detach().expand(H, W, C).clone()
        zeros = means.new_zeros(H, W, 1)
        return rgb, zeros, zeros.clone()
    viewmats = torch.as_tensor(cam.viewmat, dtype=torch.float32, device=device)[None]
    Ks = torch.as_tensor(cam.K, dtype=torch.float32, device=device)[None]
    backgrounds = None if background is None else background.detach()[None]
    render_colors, render_alphas, _meta = rasterization(
        means=means,
        quats=quats_wxyz,
        scales=scales,
        opacities=opacities,
        colors=colors,
        viewmats=viewmats,
        Ks=Ks,
        width=W,
        height=H,
        near_plane=NEAR_PLANE,
        eps2d=EPS2D,
        packed=False,
        backgrounds=backgrounds,
        render_mode="RGB+D",
        rasterize_mode="classic",
    )
    out = render_colors[0]  # [H, W, C + 1]
    return out[..., :C], render_alphas[0], out[..., C:]
