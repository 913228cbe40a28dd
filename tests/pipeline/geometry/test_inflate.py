"""Silhouette inflation: watertight, outward, silhouette-exact, in the world convention."""

from __future__ import annotations

import math

import numpy as np
import pytest

from pipeline.conventions import orbit_camera, reference_camera
from pipeline.geometry import remesh
from pipeline.geometry.inflate import (
    InflateError,
    height_field,
    inflate_silhouette,
    signed_distance_2d,
    unproject_grid,
)
from pipeline.geometry.projection import mask_iou, mesh_silhouette, project_np

R = 128
YY, XX = np.mgrid[0:R, 0:R] + 0.5


def _disk(r=40.0, cx=64.0, cy=64.0):
    return (XX - cx) ** 2 + (YY - cy) ** 2 < r * r


def _blob():
    body = ((XX - 70) / 40) ** 2 + ((YY - 70) / 28) ** 2 < 1
    arm = (np.abs(XX - 28) < 6) & (YY > 20) & (YY < 75)
    return body | arm


def test_signed_distance_and_height_field():
    m = _disk(30)
    sd = signed_distance_2d(m)
    assert sd[64, 64] == pytest.approx(30 - np.sqrt(0.5), abs=0.6)  # centre at (64.5, 64.5)
    assert (sd[m] > 0).all() and (sd[~m] < 0).all()
    h = height_field(m, inflation=1.0)
    dmax = sd.max()
    assert h[64, 64] == pytest.approx(math.sqrt(sd[64, 64] * dmax))
    with pytest.raises(InflateError, match="empty"):
        height_field(np.zeros((8, 8), bool))


def test_unproject_inverts_the_camera():
    cam = orbit_camera(30.0, 10.0, resolution=R)
    u, v, z = np.array([10.5, 64.0, 100.2]), np.array([20.5, 64.0, 90.0]), np.array([0, 5.0, -7])
    w = unproject_grid(u, v, z, cam)
    uv, depth = project_np(w, cam)
    np.testing.assert_allclose(uv, np.stack([u, v], 1), atol=1e-9)
    np.testing.assert_allclose(depth, cam.distance - z * cam.distance / cam.focal, atol=1e-9)


@pytest.mark.parametrize("shape", ["disk", "blob"])
def test_inflated_mesh_is_closed_outward_and_matches_the_silhouette(shape):
    m = _disk() if shape == "disk" else _blob()
    cam = reference_camera(R)
    res = inflate_silhouette(m, cam, grid=64, target_faces=2000)
    v, f = res.verts, res.faces
    assert 1800 <= len(f) <= 2000
    assert remesh.is_watertight(f) and res.info["watertight"]
    assert remesh.signed_volume(v, f) > 0
    # Outward, exactly: each edge is walked once in each direction by its two faces (one
    # consistent winding) and the enclosed volume is positive, so every face faces out.
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    assert len({(int(a), int(b)) for a, b in e}) == len(e)  # no directed edge twice
    # and, as a picture of it, most normals point away from the centroid (the blob's
    # concave waist holds the rest)
    c = v[f].mean(1)
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    assert np.mean(np.einsum("ij,ij->i", n, c - v.mean(0)) > 0) > 0.9
    assert mask_iou(mesh_silhouette(v, f, cam), m) >= 0.97
    # World convention: front (towards the camera on +Z) and back mirror each other.
    assert v[:, 2].max() == pytest.approx(-v[:, 2].min(), rel=0.1)
    if shape == "disk":
        # A disk of radius 40 px at distance 3.8 spans 40 * 3.8 / f world units.
        r_world = 40 * cam.distance / cam.focal
        assert v[:, 0].max() == pytest.approx(r_world, rel=0.05)
        assert np.abs(v[:, 1]).max() == pytest.approx(r_world, rel=0.05)
        # Height at the centre: sqrt(d * dmax) = dmax = radius -> a sphere-like depth.
        assert v[:, 2].max() == pytest.approx(r_world, rel=0.12)


def test_y_up_and_x_right():
    # An object in the top-left of the image lands at world x < 0, y > 0.
    m = _disk(12, cx=30, cy=30)
    v = inflate_silhouette(m, reference_camera(R), grid=32, target_faces=500).verts
    assert v[:, 0].mean() < -0.2 and v[:, 1].mean() > 0.2


def test_inflate_validates():
    cam = reference_camera(R)
    with pytest.raises(ValueError, match="camera is 128x128"):
        inflate_silhouette(np.ones((10, 10), bool), cam)
    with pytest.raises(InflateError, match="foreground pixels"):
        inflate_silhouette(np.zeros((R, R), bool), cam)
    with pytest.raises(ValueError, match="grid"):
        inflate_silhouette(_disk(), cam, grid=2)
