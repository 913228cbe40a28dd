"""PinholeCamera and crop_camera: the full-frame camera of a crop, its checks, and the
OpenGL / USD / glTF camera axes."""

from __future__ import annotations

import numpy as np
import pytest
from dm4d_export_examples import OFF_CENTRE_CROP, off_centre_camera, project

from pipeline.conventions import PinholeCamera, crop_camera, reference_camera

CROP = OFF_CENTRE_CROP
CAMERA = off_centre_camera()
POINTS = np.random.default_rng(5).uniform(-0.5, 0.5, (100, 3))


def test_crop_camera_puts_the_working_frame_back():
    """A point's pixel in the source frame = the crop record's map of its working pixel."""
    working = reference_camera(64)
    uv_w = project(working, POINTS)
    want = uv_w / CROP["scale"] + np.array([CROP["crop_x0"], CROP["crop_y0"]])
    np.testing.assert_allclose(project(CAMERA, POINTS), want, atol=1e-9)
    assert (CAMERA.width, CAMERA.height) == (160, 90)
    np.testing.assert_array_equal(CAMERA.viewmat, working.viewmat)


def test_pinhole_camera_refuses_bad_input():
    V, K = CAMERA.viewmat, CAMERA.K
    for kwargs, needle in (
        (dict(viewmat=V[:3], K=K), "viewmat must have shape"),
        (dict(viewmat=V, K=K * np.array([1, 1, 0.5])), "K must be"),
        (dict(viewmat=V, K=np.diag([-1.0, 1.0, 1.0])), "focal lengths must be positive"),
        (dict(viewmat=V * np.array([2, 1, 1, 1])[:, None], K=K), "rotation"),
        (dict(viewmat=np.full((4, 4), np.nan), K=K), "finite"),
    ):
        with pytest.raises(ValueError, match=needle):
            PinholeCamera(width=160, height=90, **kwargs)
    with pytest.raises(TypeError, match="int"):
        PinholeCamera(V, K, 160.0, 90)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="scale"):
        crop_camera(reference_camera(64), 0, 0, 0.0, 10, 10)


def test_gl_axes_round_trip():
    again = PinholeCamera.from_c2w_gl(CAMERA.c2w_gl, CAMERA.K, CAMERA.width, CAMERA.height)
    np.testing.assert_allclose(again.viewmat, CAMERA.viewmat, atol=1e-12)
    # the GL camera looks down its -z axis at the origin (the reference view is on +Z)
    np.testing.assert_allclose(CAMERA.c2w_gl[:3, 2], [0, 0, 1], atol=1e-12)
    np.testing.assert_allclose(CAMERA.c2w_gl[:3, 1], [0, 1, 0], atol=1e-12)


def test_position_and_dict_round_trip():
    np.testing.assert_allclose(CAMERA.position, [0.0, 0.0, 3.8], atol=1e-12)
    again = PinholeCamera.from_dict(CAMERA.to_dict())
    np.testing.assert_array_equal(again.K, CAMERA.K)
    np.testing.assert_array_equal(again.viewmat, CAMERA.viewmat)
