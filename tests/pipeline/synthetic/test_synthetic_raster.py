"""The ground-truth mesh rasterizer: analytic silhouettes, z-buffer, Lambert, AA, its twin."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import torch
import trimesh

from pipeline.conventions import OrbitCamera, orbit_camera, reference_camera
from pipeline.synthetic import (
    SyntheticError,
    composite_on_white,
    get_scene,
    rasterize,
    rasterize_reference,
    render_mesh,
)


def _quad(centre, half: float, angle_y_deg: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """A square in a plane facing +Z (CCW seen from +Z), turned about Y by angle_y_deg."""
    a = math.radians(angle_y_deg)
    Ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    corners = np.array([[-half, -half, 0], [half, -half, 0], [half, half, 0], [-half, half, 0]])
    v = corners @ Ry.T + np.asarray(centre, dtype=np.float64)
    return v, np.array([[0, 1, 2], [0, 2, 3]])


@pytest.mark.parametrize(
    "radius, camera",
    [
        (0.5, reference_camera(256)),
        (0.5, orbit_camera(45.0, 30.0, resolution=256)),
        (0.3, OrbitCamera(200.0, -20.0, 2.0, 35.0, 192, 192)),
    ],
)
def test_sphere_silhouette_matches_the_projected_radius(radius, camera):
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    colors = np.full((len(sphere.vertices), 3), 0.7)
    rgba = render_mesh(sphere.vertices, sphere.faces, colors, camera, supersample=4)
    assert rgba.dtype == np.float32 and rgba.shape == (camera.height, camera.width, 4)
    d = camera.distance
    expect = camera.focal * radius / math.sqrt(d * d - radius * radius)
    alpha = rgba[..., 3].astype(np.float64)
    got = math.sqrt(alpha.sum() / math.pi)
    assert got == pytest.approx(expect, rel=0.01)
    # centred on the principal point, and round: the farthest covered pixel centre
    ys, xs = np.mgrid[0 : camera.height, 0 : camera.width] + 0.5
    cx, cy = (alpha * xs).sum() / alpha.sum(), (alpha * ys).sum() / alpha.sum()
    assert abs(cx - camera.width / 2) < 0.05 and abs(cy - camera.height / 2) < 0.05
    r_pix = np.hypot(xs - camera.width / 2, ys - camera.height / 2)
    assert np.all(alpha[r_pix < expect - 1.5] == 1.0)
    assert np.all(alpha[r_pix > expect + 1.5] == 0.0)
    edge = (alpha > 0) & (alpha < 1)
    assert edge.sum() > 2 * math.pi * expect * 0.8  # anti-aliased rim all round


@pytest.mark.parametrize("near_first", [True, False])
def test_zbuffer_keeps_the_nearer_quad(near_first):
    cam = reference_camera(64)  # on +Z: larger z is nearer
    v_near, f_near = _quad([0.1, 0.0, 0.2], 0.2)
    v_far, f_far = _quad([-0.1, 0.0, -0.2], 0.2)
    red, green = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    parts = [(v_near, f_near, red), (v_far, f_far, green)]
    if not near_first:
        parts = parts[::-1]
    verts = np.concatenate([parts[0][0], parts[1][0]])
    faces = np.concatenate([parts[0][1], parts[1][1] + 4])
    colors = np.concatenate([np.tile(parts[0][2], (4, 1)), np.tile(parts[1][2], (4, 1))])
    rgba = render_mesh(verts, faces, colors, cam, light_dir_cam=(0, 0, -1), ambient=0.0)
    # the overlap sits around x = 0 (image centre); the far quad alone to its left
    (u_mid, v_mid), _ = cam.project(torch.tensor([0.0, 0.0, 0.2]))
    (u_left, _), _ = cam.project(torch.tensor([-0.25, 0.0, -0.2]))
    row = int(v_mid)
    assert rgba[row, int(u_mid), :3] == pytest.approx([1.0, 0.0, 0.0], abs=1e-6)
    assert rgba[row, int(u_left), :3] == pytest.approx([0.0, 1.0, 0.0], abs=1e-6)
    frags = rasterize(verts, faces, cam)
    near_ids = {0, 1} if near_first else {2, 3}
    assert int(frags.face_id[row * 3 + 1, int(u_mid) * 3 + 1]) in near_ids
    assert frags.depth[row * 3 + 1, int(u_mid) * 3 + 1] == pytest.approx(3.8 - 0.2, abs=1e-9)


@pytest.mark.parametrize("angle", [0.0, 30.0, 60.0, 80.0, 150.0])
def test_lambert_follows_the_cosine_law(angle):
    cam = reference_camera(64)
    v, f = _quad([0.0, 0.0, 0.0], 0.3, angle)
    albedo = np.array([0.8, 0.5, 0.25])
    ambient = 0.2
    rgba = render_mesh(
        v, f, np.tile(albedo, (4, 1)), cam, light_dir_cam=(0, 0, -1), ambient=ambient
    )
    # faces seen from behind (150 deg) are lit with the flipped normal: |cos|
    cos = abs(math.cos(math.radians(angle)))
    expect = albedo * (ambient + (1 - ambient) * cos)
    assert rgba[32, 32, :3] == pytest.approx(expect, abs=1e-5)
    assert rgba[32, 32, 3] == 1.0


def test_default_light_is_a_headlight_from_the_upper_left():
    cam = orbit_camera(123.0, 17.0, resolution=32)
    # a quad facing this camera: turn the +Z-facing quad to the camera's direction
    v, f = _quad([0.0, 0.0, 0.0], 0.3)
    R = cam.c2w[:3, :3] @ np.diag([1.0, -1.0, -1.0])  # +Z quad normal -> towards camera
    rgba = render_mesh(v @ R.T, f, np.ones((4, 3)), cam, ambient=0.3)
    light = np.array([-0.3, -0.4, -1.0]) / np.linalg.norm([-0.3, -0.4, -1.0])
    assert rgba[16, 16, 0] == pytest.approx(0.3 + 0.7 * light[2] * -1, abs=1e-5)


def test_supersampling_gives_fractional_alpha_and_straight_colour():
    cam = reference_camera(32)
    # a big quad whose right edge runs through the middle of pixel column 20
    edge_u = 20.5
    x_edge = (edge_u - cam.K[0, 2]) * cam.distance / cam.focal
    v = np.array([[-1.0, -1, 0], [x_edge, -1, 0], [x_edge, 1, 0], [-1.0, 1, 0]])
    f = np.array([[0, 1, 2], [0, 2, 3]])
    col = np.tile([0.2, 0.4, 0.6], (4, 1))
    rgba = render_mesh(v, f, col, cam, supersample=4, light_dir_cam=(0, 0, -1), ambient=0.5)
    np.testing.assert_array_equal(rgba[:, 19, 3], 1.0)
    np.testing.assert_array_equal(rgba[:, 20, 3], 0.5)
    np.testing.assert_array_equal(rgba[:, 21, 3], 0.0)
    # straight alpha: the edge pixel keeps the surface colour, the empty one is 0
    np.testing.assert_allclose(rgba[:, 20, :3], rgba[:, 19, :3], atol=1e-6)
    np.testing.assert_allclose(rgba[:, 19, :3], [[0.2, 0.4, 0.6]] * 32, atol=1e-6)
    assert np.all(rgba[:, 21, :3] == 0)
    white = composite_on_white(rgba)
    np.testing.assert_allclose(white[:, 20], np.tile([0.6, 0.7, 0.8], (32, 1)), atol=1e-6)
    np.testing.assert_array_equal(white[:, 25], 1.0)


def _random_triangles(n: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    centres = rng.uniform(-0.4, 0.4, (n, 1, 3))
    verts = (centres + rng.normal(0, 0.15, (n, 3, 3))).reshape(-1, 3)
    faces = np.arange(3 * n).reshape(n, 3)
    return verts, faces, rng.uniform(0, 1, (3 * n, 3))


@pytest.mark.parametrize("seed", [0, 1])
def test_fast_rasterizer_matches_its_reference_twin(seed):
    verts, faces, colors = _random_triangles(60, seed)
    cam = orbit_camera(30.0 * seed, 10.0, resolution=40)
    fast = rasterize(verts, faces, cam, 2)
    ref = rasterize_reference(verts, faces, cam, 2)
    assert (fast.face_id >= 0).mean() > 0.3  # a real test: many overlapping faces
    np.testing.assert_array_equal(fast.face_id, ref.face_id)
    np.testing.assert_allclose(fast.bary, ref.bary, atol=1e-12)
    np.testing.assert_allclose(fast.depth, ref.depth, rtol=1e-12)
    img_fast = render_mesh(verts, faces, colors, cam, supersample=2)
    img_ref = render_mesh(verts, faces, colors, cam, supersample=2, reference=True)
    np.testing.assert_allclose(img_fast, img_ref, atol=1e-6)
    # barycentrics are perspective-correct: they reproduce the 3D hit point's depth
    hit = fast.face_id >= 0
    M = cam.viewmat
    zc = (verts @ M[:3, :3].T + M[:3, 3])[:, 2]
    z_interp = np.einsum("sk,sk->s", fast.bary[hit], zc[faces[fast.face_id[hit]]])
    np.testing.assert_allclose(z_interp, fast.depth[hit], rtol=1e-10)


def test_scene_render_is_fast_enough():
    sc = get_scene("touching")  # the largest scene, ~7k faces
    m = sc.rest_mesh
    cam = reference_camera(256)
    render_mesh(m.verts, m.faces, m.vert_colors, cam)  # compile / warm up
    best = math.inf
    for _ in range(3):
        t0 = time.perf_counter()
        rgba = render_mesh(sc.verts_at(0.5), m.faces, m.vert_colors, cam)
        best = min(best, time.perf_counter() - t0)
    assert best < 1.0
    assert 0.05 < rgba[..., 3].mean() < 0.6


def test_bad_inputs_are_named():
    cam = reference_camera(16)
    v, f = _quad([0, 0, 0], 0.2)
    with pytest.raises(SyntheticError, match=r"verts must have shape \(N, 3\)"):
        render_mesh(v[:, :2], f, np.ones((4, 3)), cam)
    with pytest.raises(SyntheticError, match="faces index vertices outside"):
        render_mesh(v, f + 3, np.ones((4, 3)), cam)
    with pytest.raises(SyntheticError, match="camera must be an OrbitCamera"):
        render_mesh(v, f, np.ones((4, 3)), "ref")
    with pytest.raises(SyntheticError, match="colors must have one row per vertex"):
        render_mesh(v, f, np.ones((3, 3)), cam)
    with pytest.raises(SyntheticError, match="supersample"):
        render_mesh(v, f, np.ones((4, 3)), cam, supersample=0)
    with pytest.raises(SyntheticError, match="rgba must be"):
        composite_on_white(np.ones((4, 4, 3)))
