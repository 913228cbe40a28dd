"""The Numba CPU path against the torch reference: images and all five gradients."""

from __future__ import annotations

import numba
import numpy as np
import pytest
import torch
from dm4d_render_scenes import mixed_gaussians, sphere_gaussians

from pipeline.conventions import orbit_camera
from pipeline.render import render
from pipeline.render.projection import camera_arrays, project_gaussians
from pipeline.structures import Gaussians

FIELDS = ("means", "quats_wxyz", "scales", "opacities", "colors")


def _rel(a: torch.Tensor, b: torch.Tensor) -> float:
    den = float(b.norm())
    return float((a - b).norm()) / den if den > 0 else float(a.norm())


def _render_with_grads(g: Gaussians, cam, background, backend: str):
    leaves = [getattr(g, f).detach().clone().requires_grad_(True) for f in FIELDS]
    out = render(Gaussians(*leaves), cam, background=background, backend=backend)
    gen = torch.Generator().manual_seed(123)
    loss = sum(
        (t * torch.randn(t.shape, generator=gen, dtype=t.dtype)).sum()
        for t in (out.rgb, out.alpha, out.depth)
    )
    loss.backward()
    return out, [leaf.grad for leaf in leaves]


CASES = [
    # n, seed, (width, height), azimuth, elevation, background
    (1, 0, (16, 16), 0.0, 0.0, (1.0, 1.0, 1.0)),
    (7, 1, (23, 17), 40.0, 10.0, (0.0, 0.3, 0.7)),
    (300, 2, (40, 32), -75.0, 30.0, (1.0, 1.0, 1.0)),
    (300, 3, (17, 45), 160.0, -5.0, None),
    (3000, 4, (64, 48), 90.0, 20.0, (0.5, 0.2, 0.1)),
    (3000, 5, (50, 70), 200.0, 40.0, (1.0, 1.0, 1.0)),
    (50_000, 6, (64, 48), 20.0, 10.0, (0.9, 0.9, 1.0)),
]


@pytest.mark.parametrize("n, seed, res, az, el, bg", CASES)
def test_cpu_matches_reference_values_and_gradients(n, seed, res, az, el, bg):
    cam = orbit_camera(az, el, resolution=res)
    g = mixed_gaussians(n, seed, camera=cam)
    ref, ref_grads = _render_with_grads(g, cam, bg, "reference")
    cpu, cpu_grads = _render_with_grads(g, cam, bg, "cpu")
    assert float(ref.alpha.detach().max()) > 0.05  # something is drawn
    for name in ("rgb", "alpha", "depth"):
        a, b = getattr(cpu, name), getattr(ref, name)
        assert a.shape == b.shape and a.dtype == b.dtype == torch.float32
        assert _rel(a.detach(), b.detach()) <= 1e-5, name
    for name, a, b in zip(FIELDS, cpu_grads, ref_grads):
        assert a.shape == b.shape and a.dtype == b.dtype
        assert float(b.abs().max()) > 0, name
        assert _rel(a, b) <= 1e-4, name


def test_cpu_matches_reference_in_float64():
    cam = orbit_camera(-30.0, 15.0, resolution=(37, 29))
    g = mixed_gaussians(500, 7, camera=cam, dtype=torch.float64)
    ref, ref_grads = _render_with_grads(g, cam, (0.2, 0.4, 0.6), "reference")
    cpu, cpu_grads = _render_with_grads(g, cam, (0.2, 0.4, 0.6), "cpu")
    for name in ("rgb", "alpha", "depth"):
        assert _rel(getattr(cpu, name).detach(), getattr(ref, name).detach()) <= 1e-12
    for a, b in zip(cpu_grads, ref_grads):
        assert a.dtype == torch.float64
        assert _rel(a, b) <= 1e-10


def test_cpu_projection_matches_torch_projection():
    from pipeline.render import cpu_kernels as k
    from pipeline.render.cpu import _cam_vector, _f64
    from pipeline.render.types import EPS2D, NEAR_PLANE

    cam = orbit_camera(70.0, -20.0, resolution=(80, 60))
    g = mixed_gaussians(2000, 8, camera=cam, dtype=torch.float64)
    ca = camera_arrays(cam)
    leaves = [getattr(g, f).clone().requires_grad_(True) for f in FIELDS[:4]]
    proj = project_gaussians(*leaves, ca)
    m, q, s, o = (_f64(getattr(g, f)) for f in FIELDS[:4])
    params, boxes, visible = k.project_fwd(m, q, s, o, _cam_vector(ca), 80, 60, NEAR_PLANE, EPS2D)
    vis = torch.from_numpy(visible)
    assert 0 < int(vis.sum()) < 2000  # some culled, most kept
    order = torch.from_numpy(k.depth_order(params, visible))
    assert torch.equal(order, proj.order)
    assert torch.equal(torch.from_numpy(boxes), proj.boxes)
    p = torch.from_numpy(params)
    torch.testing.assert_close(p[vis, 0:2], proj.means2d[vis].detach(), rtol=1e-12, atol=1e-9)
    torch.testing.assert_close(p[vis, 2:5], proj.conics[vis].detach(), rtol=1e-9, atol=1e-14)
    torch.testing.assert_close(p[:, 7], proj.depths.detach(), rtol=1e-14, atol=1e-14)
    # backward: random upstream gradients on the visible Gaussians' screen parameters
    gen = torch.Generator().manual_seed(0)
    g2d = torch.randn(2000, 10, generator=gen, dtype=torch.float64) * vis[:, None]
    loss = (
        (proj.means2d * g2d[:, 0:2]).sum()
        + (proj.conics * g2d[:, 2:5]).sum()
        + (proj.depths * g2d[:, 6]).sum()
    )
    loss.backward()
    got = k.project_bwd(m, q, s, _cam_vector(ca), 80, 60, EPS2D, visible, g2d.numpy())
    for a, leaf in zip(got, leaves[:3]):
        torch.testing.assert_close(torch.from_numpy(a), leaf.grad, rtol=1e-9, atol=1e-9)


def test_cpu_result_does_not_depend_on_thread_count():
    cam = orbit_camera(15.0, resolution=(96, 80))
    g = sphere_gaussians(5000, 9)
    before = numba.get_num_threads()
    try:
        numba.set_num_threads(1)
        one, one_grads = _render_with_grads(g, cam, (1.0, 1.0, 1.0), "cpu")
        numba.set_num_threads(max(2, before))
        many, many_grads = _render_with_grads(g, cam, (1.0, 1.0, 1.0), "cpu")
    finally:
        numba.set_num_threads(before)
    assert torch.equal(one.rgb, many.rgb)
    for a, b in zip(one_grads, many_grads):
        assert torch.equal(a, b)


def test_cpu_empty_scene_gradients_are_empty():
    cam = orbit_camera(0.0, resolution=(8, 8))
    g = Gaussians(*(torch.zeros(0, d) for d in (3, 4, 3)), torch.zeros(0), torch.zeros(0, 3))
    out, grads = _render_with_grads(g, cam, (1.0, 0.0, 0.0), "cpu")
    assert torch.equal(out.rgb, torch.tensor([1.0, 0.0, 0.0]).expand(8, 8, 3))
    assert [tuple(t.shape) for t in grads] == [(0, 3), (0, 4), (0, 3), (0,), (0, 3)]


@pytest.mark.slow
@pytest.mark.parametrize("seed", [10, 11, 12])
def test_cpu_matches_reference_at_larger_sizes(seed):
    cam = orbit_camera(30.0 * seed, 15.0, resolution=(160, 128))
    g = mixed_gaussians(50_000, seed, camera=cam)
    ref, ref_grads = _render_with_grads(g, cam, (1.0, 1.0, 1.0), "reference")
    cpu, cpu_grads = _render_with_grads(g, cam, (1.0, 1.0, 1.0), "cpu")
    assert _rel(cpu.rgb.detach(), ref.rgb.detach()) <= 1e-5
    for a, b in zip(cpu_grads, ref_grads):
        assert _rel(a, b) <= 1e-4
    assert np.isfinite(cpu.rgb.detach().numpy()).all()


def test_exp_polynomial_matches_math_exp():
    from pipeline.render import cpu_kernels as k

    @numba.njit
    def many(x):
        out = np.empty_like(x)
        for i in range(x.shape[0]):
            out[i] = k.exp_nonpos(x[i])
        return out

    x = np.concatenate([np.linspace(-16.0, 0.0, 100_001), [-1e-300, -5.545177444479562]])
    rel = np.abs(many(x) - np.exp(x)) / np.exp(x)
    assert rel.max() <= 2e-14
