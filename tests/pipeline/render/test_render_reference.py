"""The torch reference against a literal per-pixel loop of the spec, analytic cases and
gradcheck."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from dm4d_render_scenes import mixed_gaussians, sphere_gaussians

from pipeline.conventions import orbit_camera
from pipeline.render import ALPHA_MAX, EPS2D, NEAR_PLANE, T_MIN, render, render_features
from pipeline.structures import Gaussians


def _quat_matrix(q: np.ndarray) -> np.ndarray:
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def brute_force(g: Gaussians, cam, background) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The spec, pixel by pixel and Gaussian by Gaussian, in numpy float64 (no boxes)."""
    V, K = cam.viewmat, cam.K
    W, H = cam.width, cam.height
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    m, q, s, o, c = (
        t.detach().double().numpy()
        for t in (g.means, g.quats_wxyz, g.scales, g.opacities, g.colors)
    )
    items = []
    for i in range(m.shape[0]):
        x, y, z = V[:3, :3] @ m[i] + V[:3, 3]
        if z < NEAR_PLANE:
            continue
        rq = _quat_matrix(q[i])
        cov_c = V[:3, :3] @ rq @ np.diag(s[i] ** 2) @ rq.T @ V[:3, :3].T
        xr = np.clip(x / z, -(cx / fx + 0.3 * W / 2 / fx), (W - cx) / fx + 0.3 * W / 2 / fx)
        yr = np.clip(y / z, -(cy / fy + 0.3 * H / 2 / fy), (H - cy) / fy + 0.3 * H / 2 / fy)
        J = np.array([[fx / z, 0, -fx * xr / z], [0, fy / z, -fy * yr / z]])
        cov2 = J @ cov_c @ J.T + EPS2D * np.eye(2)
        items.append((z, i, np.array([fx * x / z + cx, fy * y / z + cy]), np.linalg.inv(cov2)))
    items.sort(key=lambda it: (it[0], it[1]))
    C = c.shape[1]
    bg = np.zeros(C) if background is None else np.asarray(background, dtype=np.float64)
    rgb, alpha, depth = np.zeros((H, W, C)), np.zeros((H, W, 1)), np.zeros((H, W, 1))
    for py in range(H):
        for px in range(W):
            p = np.array([px + 0.5, py + 0.5])
            T, acc, accd = 1.0, np.zeros(C), 0.0
            for z, i, mu, Q in items:
                d = p - mu
                a = min(ALPHA_MAX, o[i] * math.exp(-0.5 * d @ Q @ d))
                if a < 1.0 / 255.0:
                    continue
                if T * (1 - a) < T_MIN:
                    break
                acc += a * T * c[i]
                accd += a * T * z
                T *= 1 - a
            rgb[py, px] = acc + T * bg
            alpha[py, px, 0] = 1 - T
            depth[py, px, 0] = accd
    return rgb, alpha, depth


def _rel(a: torch.Tensor, b) -> float:
    b = torch.as_tensor(b, dtype=a.dtype)
    return float((a.detach() - b).norm() / b.norm().clamp_min(1e-30))


@pytest.mark.parametrize(
    "n, seed, res, az, bg",
    [
        (40, 0, (13, 9), 0.0, (1.0, 1.0, 1.0)),
        (60, 1, (11, 16), 35.0, (0.1, 0.4, 0.8)),
        (96, 2, (12, 12), -120.0, None),
    ],
)
def test_reference_equals_literal_spec(n, seed, res, az, bg):
    cam = orbit_camera(az, 12.0, resolution=res)
    g = mixed_gaussians(n, seed, camera=cam, dtype=torch.float64)
    out = render(g, cam, background=bg, backend="reference")
    rgb, alpha, depth = brute_force(g, cam, bg)
    assert float(out.alpha.max()) > 0.5  # the scene is not empty
    assert _rel(out.rgb, rgb) < 1e-10
    assert _rel(out.alpha, alpha) < 1e-10
    assert _rel(out.depth, depth) < 1e-10


def _single(mean, sigma, opacity, color, dtype=torch.float64) -> Gaussians:
    return Gaussians(
        torch.tensor([mean], dtype=dtype),
        torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=dtype),
        torch.full((1, 3), sigma, dtype=dtype),
        torch.tensor([opacity], dtype=dtype),
        torch.tensor([color], dtype=dtype),
    )


@pytest.mark.parametrize("backend", ["reference", "cpu"])
def test_single_isotropic_gaussian_is_analytic(backend):
    cam = orbit_camera(0.0, resolution=(32, 24))
    sigma, o, c = 0.02, 0.8, [0.9, 0.2, 0.1]
    g = _single([0.0, 0.0, 0.0], sigma, o, c)
    out = render(g, cam, background=(0.0, 0.0, 1.0), backend=backend)
    # camera on +Z at 3.8 looking at the origin: the mean projects to the image centre
    var_px = (sigma * cam.focal / 3.8) ** 2 + EPS2D
    py, px = np.mgrid[0:24, 0:32] + 0.5
    d2 = (px - 16.0) ** 2 + (py - 12.0) ** 2
    a = o * np.exp(-0.5 * d2 / var_px)
    a = np.where(a >= 1 / 255, a, 0.0)
    want = a[..., None] * np.array(c) + (1 - a)[..., None] * np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(out.rgb.numpy(), want, atol=1e-12)
    np.testing.assert_allclose(out.alpha[..., 0].numpy(), a, atol=1e-12)
    np.testing.assert_allclose(out.depth[..., 0].numpy(), a * 3.8, atol=1e-12)
    np.testing.assert_allclose(out.expected_depth[..., 0].numpy()[a > 0], 3.8, atol=1e-12)


def _stack(opacity: float, n: int) -> Gaussians:
    """n tiny Gaussians on the optical axis of the reference camera (nearest = last)."""
    return Gaussians(
        torch.tensor([[0.0, 0.0, 0.3 * i] for i in range(n)], dtype=torch.float64),
        torch.tensor([[1.0, 0.0, 0.0, 0.0]] * n, dtype=torch.float64),
        torch.full((n, 3), 1e-5, dtype=torch.float64),
        torch.full((n,), opacity, dtype=torch.float64),
        torch.eye(3, dtype=torch.float64).repeat(2, 1)[:n],
    )


@pytest.mark.parametrize("backend", ["reference", "cpu"])
def test_alpha_clamps_at_alpha_max(backend):
    cam = orbit_camera(0.0, resolution=(9, 9))  # pixel (4, 4) is centred on the axis
    out = render(_stack(1.0, 1), cam, background=(0.0, 1.0, 0.0), backend=backend)
    np.testing.assert_allclose(out.rgb[4, 4].numpy(), [ALPHA_MAX, 1 - ALPHA_MAX, 0], rtol=1e-12)
    np.testing.assert_allclose(float(out.alpha[4, 4, 0]), ALPHA_MAX, rtol=1e-12)


@pytest.mark.parametrize("backend", ["reference", "cpu"])
def test_compositing_stops_before_transmittance_falls_below_t_min(backend):
    """Five layers of alpha 0.95 on one pixel: T goes 0.05, 2.5e-3, 1.25e-4; the fourth
    would make it 6.25e-6 < T_MIN, so it and the fifth are left out."""
    cam = orbit_camera(0.0, resolution=(9, 9))
    out = render(_stack(0.95, 5), cam, background=(1.0, 1.0, 1.0), backend=backend)
    cols = np.eye(3)[[0, 1, 2, 0, 1]]
    T, acc = 1.0, np.zeros(3)
    for i in (4, 3, 2):  # nearest first
        acc += 0.95 * T * cols[i]
        T *= 0.05
    np.testing.assert_allclose(out.rgb[4, 4].numpy(), acc + T, rtol=1e-12)
    np.testing.assert_allclose(float(out.alpha[4, 4, 0]), 1 - T, rtol=1e-12)
    depth = 0.95 * (3.8 - 1.2) + 0.95 * 0.05 * (3.8 - 0.9) + 0.95 * 0.0025 * (3.8 - 0.6)
    np.testing.assert_allclose(float(out.depth[4, 4, 0]), depth, rtol=1e-12)


@pytest.mark.parametrize("backend", ["reference", "cpu"])
def test_front_gaussian_occludes_back_one(backend):
    cam = orbit_camera(0.0, resolution=(16, 16))
    red, green = [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]

    def scene(z_red, z_green):
        return Gaussians(
            torch.tensor([[0.0, 0.0, z_red], [0.0, 0.0, z_green]], dtype=torch.float64),
            torch.tensor([[1.0, 0, 0, 0], [1.0, 0, 0, 0]], dtype=torch.float64),
            torch.full((2, 3), 0.05, dtype=torch.float64),
            torch.tensor([0.9, 0.9], dtype=torch.float64),
            torch.tensor([red, green], dtype=torch.float64),
        )

    front_red = render(scene(0.2, -0.2), cam, backend=backend).rgb[8, 8]
    front_green = render(scene(-0.2, 0.2), cam, backend=backend).rgb[8, 8]
    assert front_red[0] > 1.5 * front_red[1]
    assert front_green[1] > 1.5 * front_green[0]
    torch.testing.assert_close(front_red[[1, 0, 2]], front_green, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("backend", ["reference", "cpu"])
def test_empty_and_fully_culled_scenes_show_the_background(backend):
    cam = orbit_camera(30.0, resolution=(20, 10))
    bg = (0.25, 0.5, 0.75)
    empty = Gaussians(
        torch.zeros(0, 3), torch.zeros(0, 4), torch.zeros(0, 3), torch.zeros(0), torch.zeros(0, 3)
    )
    g = sphere_gaussians(200, 3)
    behind = torch.as_tensor(cam.position, dtype=torch.float32) * 1.3 + 0.1 * g.means
    all_behind = Gaussians(behind, g.quats_wxyz, g.scales, g.opacities, g.colors)
    transparent = Gaussians(g.means, g.quats_wxyz, g.scales, 0.003 * g.opacities, g.colors)
    for scene in (empty, all_behind, transparent):
        out = render(scene, cam, background=bg, backend=backend)
        assert out.rgb.shape == (10, 20, 3) and out.alpha.shape == (10, 20, 1)
        assert torch.equal(out.rgb, torch.tensor(bg).expand(10, 20, 3))
        assert torch.equal(out.alpha, torch.zeros(10, 20, 1))
        assert torch.equal(out.depth, torch.zeros(10, 20, 1))


@pytest.mark.parametrize("backend", ["reference", "cpu"])
def test_background_composites_with_transmittance(backend):
    cam = orbit_camera(-60.0, 20.0, resolution=(24, 18))
    g = sphere_gaussians(300, 4)
    a = render(g, cam, background=(1.0, 1.0, 1.0), backend=backend)
    b = render(g, cam, background=(0.2, 0.0, 0.6), backend=backend)
    black = render(g, cam, background=None, backend=backend)
    t = 1 - a.alpha
    torch.testing.assert_close(a.rgb - b.rgb, t * torch.tensor([0.8, 1.0, 0.4]), atol=1e-6, rtol=0)
    torch.testing.assert_close(black.rgb + t, a.rgb, atol=1e-6, rtol=0)


@pytest.mark.parametrize("backend", ["reference", "cpu"])
def test_render_features_is_render_with_features_as_colour(backend):
    cam = orbit_camera(10.0, resolution=(15, 21))
    g = sphere_gaussians(150, 5)
    feats = torch.randn(150, 5, generator=torch.Generator().manual_seed(0))
    got = render_features(g, cam, feats, backend=backend)
    want = render(
        Gaussians(g.means, g.quats_wxyz, g.scales, g.opacities, feats),
        cam,
        background=None,
        backend=backend,
    ).rgb
    assert got.shape == (21, 15, 5)
    assert torch.equal(got, want)
    bg = [0.1, 0.2, 0.3, 0.4, 0.5]
    with_bg = render_features(g, cam, feats, background=bg, backend=backend)
    alpha = render(g, cam, backend=backend).alpha
    torch.testing.assert_close(with_bg, got + (1 - alpha) * torch.tensor(bg), atol=1e-6, rtol=0)


def test_reference_gradcheck_float64():
    cam = orbit_camera(25.0, 10.0, resolution=(10, 8))
    g = sphere_gaussians(6, 11, dtype=torch.float64, size=3.0, opacity_range=(0.3, 0.9))
    inputs = [
        t.clone().requires_grad_(True)
        for t in (g.means, g.quats_wxyz, g.scales, g.opacities, g.colors)
    ]

    def fn(means, quats, scales, opacities, colors):
        out = render(
            Gaussians(means, quats, scales, opacities, colors),
            cam,
            background=(0.3, 0.6, 0.9),
            backend="reference",
        )
        return torch.cat([out.rgb, out.alpha, out.depth], dim=-1)

    assert float(fn(*inputs).detach()[..., 3].max()) > 0.3
    assert torch.autograd.gradcheck(fn, inputs, eps=1e-6, atol=1e-6, rtol=1e-4)
