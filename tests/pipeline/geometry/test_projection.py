"""Mesh silhouettes and projected vertex colours."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from pipeline.conventions import reference_camera
from pipeline.geometry.projection import (
    extend_foreground,
    mask_iou,
    mesh_silhouette,
    project_np,
    sample_vertex_colors,
)


def test_sphere_silhouette_is_the_analytic_disc():
    cam = reference_camera(128)
    m = trimesh.creation.icosphere(subdivisions=4, radius=0.5)
    sil = mesh_silhouette(m.vertices, m.faces, cam)
    r = cam.focal * 0.5 / math.sqrt(3.8**2 - 0.25)
    yy, xx = np.mgrid[0:128, 0:128] + 0.5
    disc = (xx - 64) ** 2 + (yy - 64) ** 2 < r * r
    assert mask_iou(sil, disc) > 0.98


def test_projection_matches_the_camera():
    import torch

    cam = reference_camera(64)
    pts = np.random.default_rng(0).normal(0, 0.3, (20, 3))
    uv, z = project_np(pts, cam)
    uv_t, z_t = cam.project(torch.tensor(pts))
    np.testing.assert_allclose(uv, uv_t.numpy(), atol=1e-10)
    np.testing.assert_allclose(z, z_t.numpy(), atol=1e-12)


def test_colours_come_from_foreground_pixels_only():
    cam = reference_camera(32)
    img = np.ones((32, 32, 3), np.float32)  # white background
    mask = np.zeros((32, 32), bool)
    mask[8:24, 8:24] = True
    img[mask] = (0.2, 0.4, 0.6)
    ext = extend_foreground(img, mask)
    np.testing.assert_allclose(ext[0, 0], (0.2, 0.4, 0.6))
    # A point projecting outside the mask still gets the object colour.
    far = np.array([[0.5, 0.5, 0.0], [0.0, 0.0, 0.0]])
    col = sample_vertex_colors(far, cam, img, mask)
    np.testing.assert_allclose(col, [[0.2, 0.4, 0.6]] * 2, atol=1e-6)
    assert mask_iou(np.zeros((2, 2)), np.zeros((2, 2))) == 1.0
    with pytest.raises(ValueError, match="camera is 32x32"):
        sample_vertex_colors(far, cam, img[:10], None)
