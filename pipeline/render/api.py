"""``render`` and ``render_features``: validation, backend choice, dispatch."""

from __future__ import annotations

import logging
from collections.abc import Sequence

import torch
from jaxtyping import Float
from torch import Tensor

from pipeline.render.projection import camera_arrays, project_gaussians
from pipeline.render.types import BACKENDS, Backend, RenderError, RenderOutput
from pipeline.structures import Gaussians

log = logging.getLogger(__name__)

_FLOATS = (torch.float32, torch.float64)
_warned_no_gsplat = False


def render(
    gaussians: Gaussians,
    camera: object,
    background: Sequence[float] | Tensor | None = (1.0, 1.0, 1.0),
    backend: Backend = "auto",
) -> RenderOutput:
    """Render Gaussians into one view; differentiable w.r.t. all five Gaussian fields.

    Args:
        gaussians: means [N, 3], quats_wxyz [N, 4] (normalised here), scales [N, 3] (std
            devs, >= 0), opacities [N] in [0, 1], colors [N, C]; float32 or float64.
        camera: an ``OrbitCamera`` or any object with ``viewmat`` (4x4 world->camera,
            x right, y down, z forward), ``K`` (3x3, no skew), ``width`` and ``height``.
        background: C floats composited behind the Gaussians, or None for 0 (premultiplied
            colour over transparency). Not differentiated.
        backend: "reference" (pure torch, any device), "cpu" (Numba, CPU tensors),
            "cuda" (gsplat, CUDA float32 tensors) or "auto": "cuda" for CUDA tensors when
            gsplat imports, else "reference" for CUDA tensors and "cpu" for CPU tensors.
    """
    g = _check_gaussians(gaussians)
    return _render(
        g.means, g.quats_wxyz, g.scales, g.opacities, g.colors, camera, background, backend
    )


def render_features(
    gaussians: Gaussians,
    camera: object,
    features: Float[Tensor, "N D"],
    background: Sequence[float] | Tensor | None = None,
    backend: Backend = "auto",
) -> Float[Tensor, "H W D"]:
    """Composite arbitrary per-Gaussian features (e.g. normals) instead of colours:
    ``sum_i w_i f_i + T_final * background`` with the same weights as ``render``."""
    g = _check_gaussians(gaussians)
    if not isinstance(features, Tensor):
        raise RenderError(f"features must be a torch.Tensor, got {type(features).__name__}")
    if features.ndim != 2 or features.shape[0] != g.n or features.shape[1] < 1:
        raise RenderError(
            f"features must have shape ({g.n}, D) with D >= 1, got {tuple(features.shape)}"
        )
    if features.dtype != g.means.dtype or features.device != g.means.device:
        raise RenderError(
            f"features must match the Gaussians' dtype/device ({g.means.dtype}, "
            f"{g.means.device}), got ({features.dtype}, {features.device})"
        )
    if not bool(torch.isfinite(features).all()):
        raise RenderError("features contains NaN or infinite values")
    out = _render(
        g.means, g.quats_wxyz, g.scales, g.opacities, features, camera, background, backend
    )
    return out.rgb


def _render(
    means: Tensor,
    quats: Tensor,
    scales: Tensor,
    opacities: Tensor,
    colors: Tensor,
    camera: object,
    background: Sequence[float] | Tensor | None,
    backend: str,
) -> RenderOutput:
    cam = camera_arrays(camera)
    bg = _check_background(background, colors)
    chosen = _choose_backend(backend, means)
    W, H = cam.width, cam.height
    if chosen == "cuda":
        from pipeline.render.cuda import render_gsplat

        rgb, alpha, depth = render_gsplat(means, quats, scales, opacities, colors, cam, bg)
        return RenderOutput(rgb, alpha, depth)
    if chosen == "cpu":
        from pipeline.render.cpu import render_cpu

        rgb, alpha, depth = render_cpu(means, quats, scales, opacities, colors, cam, bg)
        return RenderOutput(rgb, alpha, depth)
    from pipeline.render.reference import rasterize_reference

    proj = project_gaussians(means, quats, scales, opacities, cam)
    rgb, alpha, depth = rasterize_reference(proj, opacities, colors, W, H, bg)
    return RenderOutput(rgb, alpha, depth)


def _check_gaussians(gaussians: object) -> Gaussians:
    if not isinstance(gaussians, Gaussians):
        raise RenderError(
            f"gaussians must be a pipeline.structures.Gaussians, got {type(gaussians).__name__}"
        )
    g = gaussians
    n = g.n
    for name, want in (
        ("means", (n, 3)),
        ("quats_wxyz", (n, 4)),
        ("scales", (n, 3)),
        ("opacities", (n,)),
    ):
        t = getattr(g, name)
        if tuple(t.shape) != want:
            raise RenderError(f"gaussians.{name} must have shape {want}, got {tuple(t.shape)}")
    if g.colors.ndim != 2 or g.colors.shape[0] != n or g.colors.shape[1] < 1:
        raise RenderError(
            f"gaussians.colors must have shape ({n}, C) with C >= 1, got {tuple(g.colors.shape)}"
        )
    if g.means.dtype not in _FLOATS:
        raise RenderError(f"gaussians must be float32 or float64, got {g.means.dtype}")
    for name in ("means", "quats_wxyz", "scales", "opacities", "colors"):
        t = getattr(g, name)
        if t.dtype != g.means.dtype or t.device != g.means.device:
            raise RenderError(
                f"gaussians.{name} is {t.dtype} on {t.device}; all fields must share "
                f"{g.means.dtype} on {g.means.device}"
            )
        if not bool(torch.isfinite(t.detach()).all()):
            raise RenderError(f"gaussians.{name} contains NaN or infinite values")
    if n:
        scales, opac, quats = g.scales.detach(), g.opacities.detach(), g.quats_wxyz.detach()
        if bool((scales < 0).any()):
            raise RenderError(f"gaussians.scales must be >= 0, got min {float(scales.min()):.4g}")
        o_min, o_max = float(opac.min()), float(opac.max())
        if o_min < 0 or o_max > 1:
            raise RenderError(
                f"gaussians.opacities must lie in [0, 1], got range [{o_min:.4g}, {o_max:.4g}]"
            )
        qn = float(quats.norm(dim=-1).min())
        if qn < 1e-12:
            raise RenderError(f"gaussians.quats_wxyz must be non-zero, got a norm of {qn:.3g}")
    return g


def _check_background(background: object, colors: Tensor) -> Tensor | None:
    if background is None:
        return None
    C = colors.shape[1]
    if isinstance(background, Tensor):
        bg = background.detach()
    else:
        try:
            bg = torch.tensor(background, dtype=torch.float64)
        except (TypeError, ValueError) as exc:
            raise RenderError(
                f"background must be None, a tensor or a sequence of {C} floats, got {background!r}"
            ) from exc
    if bg.ndim != 1 or bg.shape[0] != C:
        raise RenderError(
            f"background must hold {C} values (one per colour channel), got shape {tuple(bg.shape)}"
        )
    if not bg.is_floating_point() and bg.dtype not in (torch.int32, torch.int64):
        raise RenderError(f"background must be numeric, got {bg.dtype}")
    bg = bg.to(dtype=colors.dtype, device=colors.device)
    if not bool(torch.isfinite(bg).all()):
        raise RenderError(f"background contains NaN or infinite values: {bg.tolist()}")
    return bg


def _choose_backend(backend: object, means: Tensor) -> str:
    global _warned_no_gsplat
    if backend not in BACKENDS:
        raise RenderError(f"backend must be one of {BACKENDS}, got {backend!r}")
    on_cuda = means.device.type == "cuda"
    if backend == "auto":
        if not on_cuda:
            return "cpu" if means.device.type == "cpu" else "reference"
        from pipeline.render.cuda import gsplat_available

        if gsplat_available() and means.dtype == torch.float32:
            return "cuda"
        if not _warned_no_gsplat:
            log.warning("CUDA tensors but gsplat is unusable (or not float32): using reference")
            _warned_no_gsplat = True
        return "reference"
    if backend == "cpu" and means.device.type != "cpu":
        raise RenderError(f"backend='cpu' needs CPU tensors, got device {means.device}")
    if backend == "cuda":
        if not on_cuda:
            raise RenderError(f"backend='cuda' needs CUDA tensors, got device {means.device}")
        if means.dtype != torch.float32:
            raise RenderError(f"backend='cuda' (gsplat) needs float32, got {means.dtype}")
    return str(backend)


__all__ = ["render", "render_features"]
