import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.conventions import orbit_camera, reference_camera, sample_orbit_cameras
from pipeline.conventions.cameras import OrbitCamera, project_points
from pipeline.conventions.time import frame_times


def test_reference_camera_sits_on_plus_z_and_sees_plus_x_on_the_right():
    cam = reference_camera(256)
    np.testing.assert_allclose(cam.position, [0.0, 0.0, 3.8], atol=1e-12)
    uv, z = cam.project(torch.tensor([[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0]]))
    np.testing.assert_allclose(uv[0].numpy(), [128.0, 128.0], atol=1e-4)
    assert uv[1, 0] > 128.0  # +X to the right
    assert uv[2, 1] < 128.0  # +Y up means smaller row index
    np.testing.assert_allclose(z.numpy(), 3.8, atol=1e-6)


def test_azimuth_grows_towards_plus_x_and_elevation_towards_plus_y():
    np.testing.assert_allclose(orbit_camera(90.0, 0.0).position, [3.8, 0, 0], atol=1e-9)
    np.testing.assert_allclose(orbit_camera(180.0, 0.0).position, [0, 0, -3.8], atol=1e-9)
    p = orbit_camera(0.0, 30.0).position
    np.testing.assert_allclose(p, [0, 3.8 * 0.5, 3.8 * math.cos(math.radians(30))], atol=1e-9)


def test_focal_from_vertical_fov():
    cam = orbit_camera(0, 0, resolution=(320, 200))
    # the top edge of the image is fov/2 above the optical axis
    assert cam.focal == pytest.approx(100.0 / math.tan(math.radians(10.0)))
    np.testing.assert_allclose(cam.K[:2, 2], [160.0, 100.0])
    y_top = 3.8 * math.tan(math.radians(10.0))
    uv, _ = cam.project(torch.tensor([[0.0, y_top, 0.0]], dtype=torch.float64))
    assert uv[0, 1].item() == pytest.approx(0.0, abs=1e-9)


@settings(max_examples=50, deadline=None)
@given(
    az=st.floats(-360, 360),
    el=st.floats(-80, 80),
    dist=st.floats(1.5, 10.0),
)
def test_viewmat_is_rigid_and_looks_at_origin(az, el, dist):
    cam = orbit_camera(az, el, distance=dist)
    M = cam.viewmat
    R = M[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-10)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-10)
    origin_cam = M @ np.array([0, 0, 0, 1.0])
    np.testing.assert_allclose(origin_cam[:3], [0, 0, dist], atol=1e-9)
    # camera "down" has a non-positive world-Y component (no roll, Y up)
    assert R[1, 1] <= 1e-12
    np.testing.assert_allclose(cam.c2w[:3, 3], cam.position, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(az=st.floats(-180, 180), el=st.floats(-60, 60))
def test_projection_matches_manual_pinhole(az, el):
    cam = orbit_camera(az, el, resolution=(64, 48))
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.5, 0.5, size=(20, 3))
    cam_pts = (cam.viewmat[:3, :3] @ pts.T).T + cam.viewmat[:3, 3]
    expect = (cam.K @ (cam_pts / cam_pts[:, 2:3]).T).T[:, :2]
    uv, z = project_points(torch.tensor(pts), cam.viewmat, cam.K)
    np.testing.assert_allclose(uv.numpy(), expect, atol=1e-8)
    np.testing.assert_allclose(z.numpy(), cam_pts[:, 2], atol=1e-10)


def test_projection_is_differentiable():
    pts = torch.tensor([[0.1, 0.2, 0.3]], dtype=torch.float64, requires_grad=True)
    cam = reference_camera(64)
    assert torch.autograd.gradcheck(lambda p: cam.project(p)[0], (pts,))


def test_sample_orbit_cameras_respects_ranges_and_seed():
    rng = np.random.default_rng(3)
    cams = sample_orbit_cameras(200, rng, azimuth_range=(-30, 30), elevation_range=(0, 20))
    az = np.array([c.azimuth_deg for c in cams])
    el = np.array([c.elevation_deg for c in cams])
    assert az.min() >= -30 and az.max() <= 30 and el.min() >= 0 and el.max() <= 20
    assert az.std() > 10  # actually spread, not constant
    again = sample_orbit_cameras(
        200, np.random.default_rng(3), azimuth_range=(-30, 30), elevation_range=(0, 20)
    )
    assert [c.azimuth_deg for c in again] == list(az)
    with pytest.raises(ValueError, match="elevation_range"):
        sample_orbit_cameras(1, rng, elevation_range=(10, 0))


def test_camera_validation_names_the_field():
    with pytest.raises(ValueError, match="distance"):
        OrbitCamera(0, 0, -1.0, 20, 10, 10)
    with pytest.raises(ValueError, match="fov_y_deg"):
        OrbitCamera(0, 0, 3.8, 0.0, 10, 10)
    with pytest.raises(ValueError, match="elevation_deg"):
        OrbitCamera(0, 90.0, 3.8, 20, 10, 10)
    with pytest.raises(ValueError, match="points"):
        reference_camera().project(torch.zeros(3, 2))


def test_camera_dict_round_trip():
    cam = orbit_camera(45, 30, resolution=(96, 64))
    assert OrbitCamera.from_dict(cam.to_dict()) == cam


def test_frame_times():
    np.testing.assert_allclose(frame_times(5), [0, 0.25, 0.5, 0.75, 1.0])
    np.testing.assert_allclose(frame_times(1), [0.0])
    with pytest.raises(ValueError, match="n_frames"):
        frame_times(0)
