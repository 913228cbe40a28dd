"""Seeded random scenes for the renderer's tests, benchmarks and GPU check.

``sphere_gaussians`` fills the object sphere (radius 0.5 at the origin, docs/conventions.md) with
Gaussians sized so the orbit view is covered like a real object; ``mixed_gaussians`` adds
the awkward cases (behind the camera, off-screen, huge, tiny, zero opacity).
"""

from __future__ import annotations

import math

import torch

from pipeline.conventions import OrbitCamera, reference_camera
from pipeline.structures import Gaussians


def sphere_gaussians(
    n: int,
    seed: int = 0,
    *,
    radius: float = 0.5,
    channels: int = 3,
    dtype: torch.dtype = torch.float32,
    size: float = 1.0,
    opacity_range: tuple[float, float] = (0.05, 1.0),
) -> Gaussians:
    """n Gaussians uniform in a ball; std devs ~ ``size · 0.6 · (volume / n)^(1/3)``."""
    gen = torch.Generator().manual_seed(seed)
    d = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    r = radius * torch.rand(n, 1, generator=gen, dtype=torch.float64) ** (1.0 / 3.0)
    means = d * r
    base = size * 0.6 * (4.0 / 3.0 * math.pi * radius**3 / max(n, 1)) ** (1.0 / 3.0)
    scales = base * torch.exp(0.3 * torch.randn(n, 3, generator=gen, dtype=torch.float64))
    quats = torch.randn(n, 4, generator=gen, dtype=torch.float64)
    lo, hi = opacity_range
    opac = lo + (hi - lo) * torch.rand(n, generator=gen, dtype=torch.float64)
    colors = torch.rand(n, channels, generator=gen, dtype=torch.float64)
    return Gaussians(
        means.to(dtype), quats.to(dtype), scales.to(dtype), opac.to(dtype), colors.to(dtype)
    )


def mixed_gaussians(
    n: int,
    seed: int = 0,
    *,
    camera: OrbitCamera | None = None,
    channels: int = 3,
    dtype: torch.dtype = torch.float32,
) -> Gaussians:
    """Sphere Gaussians with six groups of ``min(n // 48, 25)`` replaced by special cases
    relative to ``camera`` (default: the reference view): behind the camera, straddling
    the near plane (some culled, some just in front and enormous on screen), off-screen,
    huge, tiny, zero opacity."""
    cam = camera if camera is not None else reference_camera()
    g = sphere_gaussians(n, seed, channels=channels, dtype=torch.float64)
    means, quats, scales = g.means.clone(), g.quats_wxyz.clone(), g.scales.clone()
    opac, colors = g.opacities.clone(), g.colors.clone()
    gen = torch.Generator().manual_seed(seed + 7919)
    k = min(n // 48, 25)
    if k:
        c2w = torch.as_tensor(cam.c2w, dtype=torch.float64)
        right, down, fwd, eye = c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3]

        def rnd(*shape: int) -> torch.Tensor:
            return torch.rand(*shape, generator=gen, dtype=torch.float64)

        idx = torch.randperm(n, generator=gen)[: 6 * k].reshape(6, k)
        behind, near, off, huge, tiny, zero = idx
        lateral = (rnd(k, 1) - 0.5) * right + (rnd(k, 1) - 0.5) * down
        means[behind] = eye - (0.1 + 1.5 * rnd(k, 1)) * fwd + lateral
        means[near] = eye + 0.05 * rnd(k, 1) * fwd + 0.02 * lateral
        means[off] = eye + (2.0 + rnd(k, 1)) * fwd + (3.0 + rnd(k, 1)) * right + lateral
        scales[huge] = 0.3 + 0.5 * rnd(k, 3)
        opac[huge] *= 0.2
        scales[tiny] = 1e-5
        opac[zero] = 0.0
    return Gaussians(
        means.to(dtype),
        quats.to(dtype),
        scales.to(dtype),
        opac.to(dtype),
        colors.to(dtype),
    )
