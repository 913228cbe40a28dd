"""Track loss and strain: gradients against finite differences, the Huber shape, the
normalisations, and the visibility test that hides a point behind another part."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.conventions import reference_camera
from pipeline.conventions.cameras import project_points
from pipeline.losses.tracks import (
    ball_average,
    ball_strain,
    depth_visible,
    edge_strain,
    huber,
    surface_points,
    track_loss,
)
from pipeline.render import render
from pipeline.structures import Gaussians


def _problem(seed: int = 0, m: int = 12):
    g = torch.Generator().manual_seed(seed)
    verts = (torch.rand(2, 10, 3, generator=g, dtype=torch.float64) - 0.5) * 0.6
    tri = torch.randint(0, 10, (m, 3), generator=g)
    bary = torch.rand(m, 3, generator=g, dtype=torch.float64)
    bary = bary / bary.sum(-1, keepdim=True)
    cam = reference_camera(128)
    uv, _ = project_points(surface_points(verts, tri, bary), cam.viewmat, cam.K)
    target = uv.detach() + torch.randn(uv.shape, generator=g, dtype=torch.float64) * 2.0
    weight = torch.rand(2, m, generator=g, dtype=torch.float64)
    return verts, tri, bary, cam, target, weight


def test_track_loss_gradient_matches_finite_differences():
    verts, tri, bary, cam, target, weight = _problem()

    def f(v):
        uv, _ = project_points(surface_points(v, tri, bary), cam.viewmat, cam.K)
        return track_loss(uv, target, weight, 128.0, huber_px=1.0)

    v = verts.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (v,), eps=1e-7, atol=1e-8, rtol=1e-5)
    # and by hand, one coordinate, central differences
    f(v).backward()
    i, j, k = 1, 3, 0
    e = torch.zeros_like(verts)
    e[i, j, k] = 1e-6
    fd = (f(verts + e) - f(verts - e)) / 2e-6
    np.testing.assert_allclose(float(v.grad[i, j, k]), float(fd), rtol=1e-5, atol=1e-10)


def test_huber_is_quadratic_then_linear():
    r = torch.tensor([0.0, 0.5, 1.0, 3.0], dtype=torch.float64)
    np.testing.assert_allclose(huber(r, 1.0).numpy(), [0.0, 0.125, 0.5, 2.5])


def test_track_loss_value_and_normalisation():
    uv = torch.tensor([[[10.0, 10.0], [20.0, 20.0]]], dtype=torch.float64)
    target = torch.tensor([[[10.5, 10.0], [20.0, 23.0]]], dtype=torch.float64)
    w = torch.tensor([[1.0, 3.0]], dtype=torch.float64)
    d = 1.0 / 256.0
    r0, r1 = 0.5 / 256.0, 3.0 / 256.0  # in image sides (side 256)
    want = (1.0 * 0.5 * r0**2 + 3.0 * d * (r1 - 0.5 * d)) / 4.0
    got = float(track_loss(uv, target, w, 256.0, huber_px=1.0))
    assert math.isclose(got, want, rel_tol=1e-12)
    # duplicating every track (twice the count) changes nothing
    got2 = track_loss(uv.repeat(1, 2, 1), target.repeat(1, 2, 1), w.repeat(1, 2), 256.0)
    assert math.isclose(float(got2), want, rel_tol=1e-12)
    # the same motion seen at twice the image size changes nothing
    got3 = track_loss(uv * 2, target * 2, w, 512.0)
    assert math.isclose(float(got3), want, rel_tol=1e-12)
    # undefined targets (NaN) and zero weights contribute nothing; all-zero weight -> 0
    t_nan = target.clone()
    t_nan[0, 1] = float("nan")
    only0 = float(track_loss(uv, t_nan, w, 256.0))
    assert math.isclose(only0, 0.5 * r0**2, rel_tol=1e-12)
    assert float(track_loss(uv, target, torch.zeros_like(w), 256.0)) == 0.0


def _plane(z: float, x_range: tuple[float, float], color: float, step: float = 0.02):
    xs = np.arange(x_range[0], x_range[1] + 1e-9, step)
    ys = np.arange(-0.3, 0.3 + 1e-9, step)
    X, Y = np.meshgrid(xs, ys)
    means = np.stack([X.ravel(), Y.ravel(), np.full(X.size, z)], 1)
    n = len(means)
    return Gaussians(
        torch.tensor(means, dtype=torch.float32),
        torch.tensor([[1.0, 0.0, 0.0, 0.0]] * n),
        torch.tensor([[0.015, 0.015, 0.002]] * n),
        torch.full((n,), 0.99),
        torch.full((n, 3), color),
    )


def test_visibility_hides_a_point_behind_another_part():
    """A front plate (z = +0.2, x < 0) in front of a back plate (z = −0.2, all x): points
    of the back plate behind the front one are hidden, the rest are visible."""
    front, back = _plane(0.2, (-0.3, -0.02), 0.2), _plane(-0.2, (-0.3, 0.3), 0.8)
    both = Gaussians(*(torch.cat([getattr(front, k), getattr(back, k)]) for k in
                       ("means", "quats_wxyz", "scales", "opacities", "colors")))  # fmt: skip
    cam = reference_camera(128)
    out = render(both, cam, (1.0, 1.0, 1.0), backend="reference")
    depth, alpha = out.expected_depth[..., 0], out.alpha[..., 0]
    pts = torch.tensor(
        [
            [-0.15, 0.05, -0.2],  # back plate, behind the front plate -> hidden
            [-0.10, -0.10, -0.2],  # hidden
            [0.15, 0.05, -0.2],  # back plate, uncovered -> visible
            [-0.15, 0.05, 0.2],  # front plate -> visible
            [0.0, 0.9, -0.2],  # outside the object's render (alpha 0) -> not visible
        ]
    )
    uv, z = project_points(pts, cam.viewmat, cam.K)
    vis = depth_visible(uv, z, depth, alpha, tol=0.025)
    assert vis.tolist() == [False, False, True, True, False]
    # a point outside the image is never visible
    far = project_points(torch.tensor([[3.0, 0.0, 0.0]]), cam.viewmat, cam.K)
    assert not depth_visible(far[0], far[1], depth, alpha, 0.025).any()


def test_strain_is_zero_for_rigid_motion_and_analytic_for_scaling():
    g = torch.Generator().manual_seed(3)
    v = torch.rand(20, 3, generator=g, dtype=torch.float64)
    edges = torch.tensor([[0, 1], [2, 5], [7, 3], [10, 19], [4, 4 + 8]])
    rest_len = (v[edges[:, 0]] - v[edges[:, 1]]).norm(dim=-1)
    c, s = math.cos(0.7), math.sin(0.7)
    R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    moved = torch.stack([v @ R.T + torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64), v])
    assert float(edge_strain(moved, edges, rest_len)) < 1e-20
    scaled = (v * 1.2)[None]
    assert math.isclose(float(edge_strain(scaled, edges, rest_len)), 0.04, rel_tol=1e-9)


def _tube(rings: int = 41, around: int = 16, radius: float = 0.1, length: float = 1.0):
    """A open tube along y (rings x around vertices) and its axial and ring edges."""
    y = torch.linspace(-length / 2, length / 2, rings, dtype=torch.float64)
    a = torch.arange(around, dtype=torch.float64) * (2 * math.pi / around)
    yy, aa = torch.meshgrid(y, a, indexing="ij")
    v = torch.stack([radius * torch.cos(aa), yy, radius * torch.sin(aa)], -1).reshape(-1, 3)
    idx = torch.arange(rings * around).reshape(rings, around)
    axial = torch.stack([idx[:-1].reshape(-1), idx[1:].reshape(-1)], 1)
    ring = torch.stack([idx.reshape(-1), idx.roll(-1, 1).reshape(-1)], 1)
    return v, torch.cat([axial, ring])


def _bent(v: torch.Tensor, bend_radius: float) -> torch.Tensor:
    """The tube bent in the x-y plane about a circle of ``bend_radius`` (its axis keeps its
    length; the side at +x is compressed, the side at -x stretched)."""
    x, y, z = v.unbind(-1)
    phi = y / bend_radius
    r = bend_radius - x
    return torch.stack([bend_radius - r * torch.cos(phi), r * torch.sin(phi), z], -1)


def test_ball_strain_zero_for_rigid_analytic_for_scaling_and_cheap_for_a_bend():
    v, edges = _tube()
    rest_len = (v[edges[:, 0]] - v[edges[:, 1]]).norm(dim=-1)
    avg = ball_average(v, 0.25)
    c, s = math.cos(0.7), math.sin(0.7)
    R = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    rigid = (v @ R.T + torch.tensor([0.3, -1.0, 2.0], dtype=torch.float64))[None]
    assert float(ball_strain(rigid, edges, rest_len, avg)) < 1e-20
    # a uniform scale: every edge +20 %, every average +20 %: 0.2^2
    scaled = (v * 1.2)[None]
    assert math.isclose(float(ball_strain(scaled, edges, rest_len, avg)), 0.04, rel_tol=1e-9)
    # a 90-degree bend (bend radius 1/(pi/2)) against a sideways squeeze of the same
    # per-edge cost: the per-edge strain charges them alike, the ball average the bend
    # far less (its stretch and compression cancel), the squeeze nearly as much
    bent = _bent(v, 2.0 / math.pi)[None]
    e_bend = float(edge_strain(bent, edges, rest_len))
    for k in np.linspace(0.6, 1.0, 4001):
        sq = (v * torch.tensor([k, 1.0, k], dtype=torch.float64))[None]
        if float(edge_strain(sq, edges, rest_len)) <= e_bend:
            break
    e_sq = float(edge_strain(sq, edges, rest_len))
    assert e_sq == pytest.approx(e_bend, rel=0.01)
    b_bend = float(ball_strain(bent, edges, rest_len, avg))
    b_sq = float(ball_strain(sq, edges, rest_len, avg))
    assert b_bend < 0.1 * e_bend, (b_bend, e_bend)
    assert b_sq > 0.3 * e_sq, (b_sq, e_sq)
    assert b_bend < 0.15 * b_sq


def test_ball_average_rows_and_ball_strain_gradient():
    v, edges = _tube(rings=9, around=6)
    rest_len = (v[edges[:, 0]] - v[edges[:, 1]]).norm(dim=-1)
    avg = ball_average(v, 0.15)
    dense = avg.to_dense()
    d = torch.cdist(v, v)
    assert torch.allclose(dense.sum(1), torch.ones(len(v), dtype=torch.float64))
    assert bool(((dense > 0) == (d < 0.15)).all())
    with pytest.raises(Exception, match="radius"):
        ball_average(v, 0.0)
    g = torch.Generator().manual_seed(1)
    x = (v + 0.01 * torch.randn(v.shape, generator=g, dtype=torch.float64))[None]
    x.requires_grad_(True)
    assert torch.autograd.gradcheck(
        lambda p: ball_strain(p, edges, rest_len, avg), (x,), eps=1e-6, atol=1e-7
    )
