"""Differentiable Gaussian rasterisation: one interface, three backends that agree.

``render(gaussians, camera, background, backend) -> RenderOutput(rgb, alpha, depth)`` and
``render_features(gaussians, camera, features)`` (e.g. normals as colour). Backends:
``reference`` (pure torch, the spec), ``cpu`` (Numba tiles + hand-written backward) and
``cuda`` (gsplat, imported lazily). EWA splatting as in 3DGS; the constants that define the
image live in ``types.py``. See docs/render.md.

Import direction: ``api -> projection | reference | cpu -> cpu_kernels | cuda -> types``;
this package imports only ``pipeline.structures`` and ``pipeline.conventions`` of ours.
"""

from pipeline.render.api import render, render_features
from pipeline.render.types import (
    ALPHA_MAX,
    ALPHA_MIN,
    BACKENDS,
    EPS2D,
    NEAR_PLANE,
    T_MIN,
    Backend,
    RenderError,
    RenderOutput,
)

__all__ = [
    "ALPHA_MAX",
    "ALPHA_MIN",
    "BACKENDS",
    "EPS2D",
    "NEAR_PLANE",
    "T_MIN",
    "Backend",
    "RenderError",
    "RenderOutput",
    "render",
    "render_features",
]
