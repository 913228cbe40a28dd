"""The guidance arithmetic without a model: camera embeddings of known views (both
conventions, against numbers worked by hand), the timestep range and its annealing, and the
SDS surrogate's gradient."""

from __future__ import annotations

import math

import pytest
import torch

from pipeline.conventions.cameras import PinholeCamera, orbit_camera, reference_camera
from pipeline.guidance import (
    GuidanceError,
    ViewAngles,
    camera_embedding,
    guided_noise,
    sample_timesteps,
    sds_loss,
    sds_weight,
    timestep_range,
    view_angles,
)


def test_view_angles_of_our_orbit_cameras():
    for az, el in ((0.0, 0.0), (90.0, 0.0), (-135.0, 30.0), (170.0, -10.0)):
        a = view_angles(orbit_camera(az, el))
        assert a.azimuth_deg == pytest.approx(az, abs=1e-9)
        assert a.elevation_deg == pytest.approx(el, abs=1e-9)
        assert a.distance == pytest.approx(3.8)
    # a general pinhole camera with the pose of azimuth 90 (camera on +X)
    cam = orbit_camera(90.0, 0.0)
    pin = PinholeCamera(cam.viewmat, cam.K, cam.width, cam.height)
    assert view_angles(pin).azimuth_deg == pytest.approx(90.0)


def test_zero123_embedding_of_known_views():
    cond = view_angles(reference_camera())  # elevation 0, azimuth 0, distance 3.8
    targets = [
        view_angles(orbit_camera(90.0, 0.0)),  # camera moved to +X
        view_angles(orbit_camera(0.0, 30.0)),  # 30 degrees up: polar 60, dpolar -30
        view_angles(orbit_camera(180.0, -10.0, distance=4.3)),  # behind, below, farther
    ]
    got = camera_embedding(cond, targets, "zero123")
    want = torch.tensor(
        [
            [0.0, 1.0, 0.0, 0.0],
            [-math.pi / 6, 0.0, 1.0, 0.0],
            [math.pi / 18, 0.0, -1.0, 0.5],  # dpolar = 0 - (-10) = +10 degrees
        ]
    )
    torch.testing.assert_close(got, want, atol=1e-6, rtol=0)


def test_stable_zero123_embedding_carries_the_input_polar_angle():
    cond = ViewAngles(elevation_deg=5.0, azimuth_deg=0.0, distance=3.8)  # the authors' input
    targets = [ViewAngles(35.0, -90.0, 3.8), ViewAngles(5.0, 45.0, 2.0)]
    got = camera_embedding(cond, targets, "stable_zero123")
    r = math.radians
    want = torch.tensor(
        [
            [r(-30.0), -1.0, 0.0, r(85.0)],  # polar 55 - 85; last = polar of the input, 85
            [0.0, math.sqrt(0.5), math.sqrt(0.5), r(85.0)],  # distance plays no part
        ]
    )
    torch.testing.assert_close(got, want, atol=1e-6, rtol=0)
    # the same views in the zero123 convention: only the last column differs
    z = camera_embedding(cond, targets, "zero123")
    torch.testing.assert_close(z[:, :3], got[:, :3])
    torch.testing.assert_close(z[:, 3], torch.tensor([0.0, -1.8]))
    with pytest.raises(GuidanceError, match="camera embedding"):
        camera_embedding(cond, targets, "zero1234")  # type: ignore[arg-type]


def test_timestep_range_anneals_linearly():
    start, end = (0.7, 0.98), (0.3, 0.8)
    # threestudio's stable-zero123 coarse schedule: [50, 0.7, 0.3, 200] of 600 steps
    anneal = (50 / 600, 200 / 600)
    assert timestep_range(0, 600, start, end, anneal) == start
    assert timestep_range(50, 600, start, end, anneal) == pytest.approx(start)
    lo, hi = timestep_range(125, 600, start, end, anneal)  # halfway
    assert (lo, hi) == pytest.approx((0.5, 0.89))
    assert timestep_range(400, 600, start, end, anneal) == pytest.approx(end)
    assert timestep_range(300, 600, (0.02, 0.5)) == (0.02, 0.5)  # no end: constant


def test_sample_timesteps_bounds_and_seed():
    t = sample_timesteps(4000, (0.02, 0.2), 1000, torch.Generator().manual_seed(3))
    assert t.dtype == torch.long and int(t.min()) == 20 and int(t.max()) == 200
    t2 = sample_timesteps(4000, (0.02, 0.2), 1000, torch.Generator().manual_seed(3))
    assert torch.equal(t, t2)
    assert torch.equal(
        sample_timesteps(3, (0.5, 0.5), 1000, torch.Generator()), torch.full((3,), 500)
    )
    assert int(sample_timesteps(50, (0.9, 1.0), 1000, torch.Generator()).max()) <= 999
    with pytest.raises(GuidanceError):
        sample_timesteps(1, (0.6, 0.2), 1000, torch.Generator())


def test_sds_surrogate_gradient_is_w_times_residual():
    g = torch.Generator().manual_seed(0)
    z = torch.randn(2, 4, 3, 3, generator=g, requires_grad=True)
    eps_c, eps_u, noise = (torch.randn(2, 4, 3, 3, generator=g) for _ in range(3))
    eps_hat = guided_noise(eps_u, eps_c, 3.0)
    torch.testing.assert_close(eps_hat, eps_u + 3.0 * (eps_c - eps_u))
    alphas = torch.linspace(0.99, 0.01, 1000)
    t = torch.tensor([100, 700])
    w = sds_weight(alphas, t)
    assert w.shape == (2, 1, 1, 1)
    torch.testing.assert_close(w.flatten(), 1 - alphas[t])
    loss, grad = sds_loss(z, eps_hat, noise, w)
    loss.backward()
    by_hand = (1 - alphas[t]).reshape(2, 1, 1, 1) * (eps_hat - noise)
    torch.testing.assert_close(grad, by_hand)
    torch.testing.assert_close(z.grad, by_hand / 2)  # the loss is the mean over 2 views
    assert float(loss.detach()) == pytest.approx(0.5 * float((by_hand**2).sum()) / 2, rel=1e-6)
    with pytest.raises(GuidanceError, match="share a shape"):
        sds_loss(z, eps_hat[:1], noise, w)


def test_none_guidance_is_an_exact_zero_that_keeps_the_graph():
    from pipeline.guidance import NoGuidance, load_guidance

    g = load_guidance("none")
    assert isinstance(g, NoGuidance) and g.name == "none"
    rgb = torch.rand(2, 8, 8, 3, requires_grad=True)
    cond = g.condition(rgb.detach(), reference_camera(8))
    out = g.sds(rgb, cond, [orbit_camera(90.0)] * 2, guidance_scale=3.0, t_range=(0.02, 0.5),
                generator=torch.Generator())  # fmt: skip
    out.loss.backward()
    assert float(out.loss.detach()) == 0.0 and torch.equal(rgb.grad, torch.zeros_like(rgb))
    with pytest.raises(GuidanceError, match="'none' or 'zero123'"):
        load_guidance("sd21")  # type: ignore[arg-type]
