"""The CUDA path (gsplat) against the reference. Needs CUDA and gsplat; skipped otherwise.

gsplat clamps alpha at 0.999 (ours 0.99) and stops at T <= 1e-4 (ours T < 1e-4), so the
scenes keep opacities <= 0.95 (no clamp) and the tolerances allow float32 vs float64.
"""

from __future__ import annotations

import pytest
import torch
from dm4d_render_scenes import mixed_gaussians, sphere_gaussians

from pipeline.conventions import orbit_camera
from pipeline.render import render
from pipeline.structures import Gaussians

pytestmark = pytest.mark.gpu

FIELDS = ("means", "quats_wxyz", "scales", "opacities", "colors")


@pytest.fixture(autouse=True)
def _need_gsplat():
    from pipeline.render.cuda import gsplat_available

    if not torch.cuda.is_available() or not gsplat_available():
        pytest.skip("needs CUDA and gsplat")


def _run(g: Gaussians, cam, backend: str, device: str):
    leaves = [getattr(g, f).detach().to(device).clone().requires_grad_(True) for f in FIELDS]
    out = render(Gaussians(*leaves), cam, background=(0.3, 0.6, 0.9), backend=backend)
    gen = torch.Generator().manual_seed(5)
    loss = sum(
        (t * torch.randn(t.shape, generator=gen).to(device)).sum()
        for t in (out.rgb, out.alpha, out.depth)
    )
    loss.backward()
    return out, [leaf.grad.cpu() for leaf in leaves]


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a.detach().cpu() - b.detach().cpu()).norm() / b.detach().cpu().norm())


@pytest.mark.parametrize("n, seed, res", [(500, 0, (64, 48)), (20_000, 1, (128, 128))])
def test_gsplat_matches_reference(n, seed, res):
    cam = orbit_camera(30.0, 10.0, resolution=res)
    g = sphere_gaussians(n, seed, opacity_range=(0.05, 0.95))
    ref, ref_grads = _run(g, cam, "reference", "cpu")
    gpu, gpu_grads = _run(g, cam, "cuda", "cuda")
    for name in ("rgb", "alpha", "depth"):
        assert _rel(getattr(gpu, name), getattr(ref, name)) < 1e-3, name
    for name, a, b in zip(FIELDS, gpu_grads, ref_grads):
        assert _rel(a, b) < 1e-2, name


def test_gsplat_handles_awkward_gaussians_and_auto_picks_it():
    cam = orbit_camera(-40.0, 20.0, resolution=(80, 60))
    g = mixed_gaussians(2000, 2, camera=cam)
    g = Gaussians(g.means, g.quats_wxyz, g.scales, g.opacities.clamp(max=0.95), g.colors)
    ref, _ = _run(g, cam, "reference", "cpu")
    auto, _ = _run(g, cam, "auto", "cuda")
    assert auto.rgb.device.type == "cuda"
    assert _rel(auto.rgb, ref.rgb) < 1e-3
