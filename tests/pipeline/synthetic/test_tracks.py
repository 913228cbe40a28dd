"""Ground-truth 2D surface tracks: exact seeds, analytic motion, occlusion and visibility."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from pipeline.conventions import orbit_camera, reference_camera
from pipeline.synthetic import (
    SurfaceTracks,
    SyntheticError,
    get_scene,
    rasterize,
    seed_grid,
    surface_tracks,
)
from pipeline.synthetic.tracks import front_surface_at

RES = 128


def _sphere(radius: float = 0.4) -> tuple[np.ndarray, np.ndarray]:
    s = trimesh.creation.icosphere(subdivisions=3, radius=radius)
    return np.asarray(s.vertices, dtype=np.float64), np.asarray(s.faces, dtype=np.int64)


def _rot_y(deg: float) -> np.ndarray:
    a = math.radians(deg)
    return np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])


def _seeds_on(verts: np.ndarray, faces: np.ndarray, cam, stride: int = 4) -> np.ndarray:
    return seed_grid(rasterize(verts, faces, cam, 1).face_id >= 0, stride)


def test_seed_grid_picks_pixel_centres_inside_the_mask():
    mask = np.zeros((10, 12), dtype=bool)
    mask[2:7, 3:11] = True
    g = seed_grid(mask, 2)  # grid rows/cols 1, 3, 5, ...
    assert g.dtype == np.float64 and g.shape[1] == 2
    expect = [(j + 0.5, i + 0.5) for i in (3, 5) for j in (3, 5, 7, 9)]
    np.testing.assert_array_equal(g, np.array(expect))
    np.testing.assert_array_equal(seed_grid(torch.from_numpy(mask), 1).shape, (40, 2))
    assert seed_grid(np.zeros((4, 4), dtype=bool), 1).shape == (0, 2)
    with pytest.raises(SyntheticError, match="stride"):
        seed_grid(mask, 0)
    with pytest.raises(SyntheticError, match="mask"):
        seed_grid(np.zeros(4), 1)


def test_translation_shifts_tracks_by_the_projected_shift():
    v, f = _sphere()
    cam = reference_camera(RES)
    d_img = np.array([0.07, -0.05, 0.0])  # parallel to the image plane (world x, y)
    d_depth = np.array([0.0, 0.0, 0.3])  # towards the camera
    frames = np.stack([v, v + d_img, v + d_depth])
    seeds = _seeds_on(v, f, cam, 3)
    seeds = seeds + np.random.default_rng(0).uniform(-0.4, 0.4, seeds.shape)  # sub-pixel
    tr = surface_tracks(torch.from_numpy(frames), f, cam, seeds)
    assert isinstance(tr, SurfaceTracks)
    hit = tr.face >= 0
    assert hit.mean() > 0.95
    T, M = 3, seeds.shape[0]
    assert tr.xy.shape == (T, M, 2) and tr.visible.shape == (T, M) and tr.depth.shape == (T, M)
    assert tr.face.dtype == np.int64 and tr.bary.shape == (M, 3)
    np.testing.assert_allclose(tr.xy[0, hit], seeds[hit], atol=1e-9)
    np.testing.assert_allclose(tr.bary[hit].sum(1), 1.0, atol=1e-12)
    z0, c = tr.depth[0, hit], cam.K[:2, 2]
    # camera x = world x, camera y = -world y, depth = distance - world z (reference view)
    p0 = (tr.bary[hit, :, None] * v[f[tr.face[hit]]]).sum(1)
    np.testing.assert_allclose(z0, cam.distance - p0[:, 2], atol=1e-12)
    shift = cam.focal * np.array([d_img[0], -d_img[1]])[None] / z0[:, None]
    np.testing.assert_allclose(tr.xy[1, hit] - tr.xy[0, hit], shift, atol=1e-9)
    np.testing.assert_allclose(tr.depth[1, hit], z0, atol=1e-12)
    # along the view axis: the image scales about the principal point by z0 / z1
    z1 = z0 - d_depth[2]
    np.testing.assert_allclose(tr.depth[2, hit], z1, atol=1e-12)
    expect = c + (tr.xy[0, hit] - c) * (z0 / z1)[:, None]
    np.testing.assert_allclose(tr.xy[2, hit], expect, atol=1e-9)
    # a convex sphere: every seeded point stays visible under a translation
    assert tr.visible[:, hit].all()
    # seeds that miss: face -1, NaN, never visible
    miss = surface_tracks(frames, f, cam, np.array([[0.5, 0.5], [RES - 0.5, 3.2]]))
    assert (miss.face == -1).all() and not miss.visible.any() and np.isnan(miss.xy).all()


def test_front_points_turned_to_the_back_become_invisible():
    v, f = _sphere()
    cam = reference_camera(RES)
    frames = np.stack([v @ _rot_y(a).T for a in (0.0, 90.0, 180.0)])
    seeds = _seeds_on(v, f, cam, 3)
    tr = surface_tracks(frames, f, cam, seeds)
    assert (tr.face >= 0).all()
    assert tr.visible[0].all()  # the seeds are the front surface
    assert not tr.visible[2].any()  # all on the back after half a turn, though inside the image
    inside = (tr.xy[2] >= 0).all(1) & (tr.xy[2] < RES).all(1)
    assert inside.all()
    # after a quarter turn: the points on the side that turned away are hidden, the others
    # still seen (+90 deg about Y takes (x, y, z) to (z, y, -x): x < 0 turns to the camera)
    p0 = (tr.bary[:, :, None] * v[f[tr.face]]).sum(1)
    toward = p0[:, 0] < -0.1  # the silhouette is at world z = r^2 / distance = 0.04
    away = p0[:, 0] > 0.0
    assert tr.visible[1, toward].all() and not tr.visible[1, away].any()
    # seeding in the last frame instead: those points start on the front, end on the back
    tr2 = surface_tracks(frames, f, cam, seeds, frames_to_seed=2)
    np.testing.assert_allclose(tr2.xy[2], seeds, atol=1e-9)
    assert tr2.visible[2].all() and not tr2.visible[0].any()
    # a huge tolerance accepts occluded points but never back-facing ones
    tr3 = surface_tracks(frames, f, cam, seeds, depth_tol=10.0)
    assert not tr3.visible[2].any()


def test_visibility_is_occlusion_not_facing():
    """A small quad in front of a big one hides part of it; the rest stays visible."""
    big = np.array([[-0.4, -0.4, 0], [0.4, -0.4, 0], [0.4, 0.4, 0], [-0.4, 0.4, 0]], float)
    small = np.array([[-0.1, -0.1, 0], [0.1, -0.1, 0], [0.1, 0.1, 0], [-0.1, 0.1, 0]], float)
    quad = np.array([[0, 1, 2], [0, 2, 3]])
    f = np.concatenate([quad, quad + 4])
    cam = reference_camera(RES)
    far = np.concatenate([big, small + [0.5, 0, 0.2]])  # the small quad off to the side
    near = np.concatenate([big, small + [0.0, 0, 0.2]])  # the small quad in front
    seeds = seed_grid(np.ones((RES, RES), bool), 5)
    tr = surface_tracks(np.stack([far, near]), f, cam, seeds)
    on_big = (tr.face >= 0) & (tr.face < 2)
    assert on_big.sum() > 100 and tr.visible[0, on_big].all()
    # in frame 1 the big-quad points behind the small quad are hidden: they are front-facing
    # and inside the image, but something is in front of them
    ex, _, zf = front_surface_at(near, f, cam, tr.xy[1])
    behind = on_big & (ex >= 2)
    assert behind.sum() > 5
    assert not tr.visible[1, behind].any()
    assert (zf[behind] < tr.depth[1, behind] - 0.1).all()
    assert tr.visible[1, on_big & ~behind].all()


@pytest.fixture(scope="module")
def swing_tracks():
    sc = get_scene("swing", seed=0)
    cam = reference_camera(RES)
    taus = (0.0, 0.125, 0.25, 0.5, 0.75)
    verts = torch.stack([sc.verts_at(t) for t in taus]).numpy()
    f = sc.rest_mesh.faces.numpy()
    seeds = _seeds_on(verts[0], f, cam, 2)
    return sc, cam, verts, f, seeds, surface_tracks(verts, f, cam, seeds)


def test_swing_back_leg_is_occluded_at_peak_swing(swing_tracks):
    sc, cam, verts, f, seeds, tr = swing_tracks
    assert (tr.face >= 0).all()
    assert np.abs(tr.xy[0] - seeds).max() < 1e-6  # tau = 0: the track starts at its seed
    assert tr.visible[0].all()
    rest = sc.rest_mesh.verts.numpy()
    on_left_leg = (rest[f[tr.face], 0] < 0).all(1) & (rest[f[tr.face], 1] < sc.hip_y).all(1)
    k = 2  # tau = 0.25: the right leg swings in front of the left one
    p = (tr.bary[:, :, None] * verts[k][f[tr.face]]).sum(1)
    tri = verts[k][f[tr.face]]
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    facing = np.einsum("mc,mc->m", normal, cam.position[None] - p) > 0
    inside = (tr.xy[k] >= 0).all(1) & (tr.xy[k] < RES).all(1)
    occluded = on_left_leg & facing & inside & ~tr.visible[k]
    assert occluded.sum() >= 20
    # what hides them is the right leg, well in front
    px = np.floor(tr.xy[k, occluded]).astype(int)
    frag = rasterize(verts[k], f, cam, 1)
    hider = frag.face_id[px[:, 1], px[:, 0]]
    assert (rest[f[hider], 0] > 0).all(1).mean() > 0.95
    assert (frag.depth[px[:, 1], px[:, 0]] < tr.depth[k, occluded] - 0.1).mean() > 0.95
    # at rest and half-way (tau = 0.5, rest pose again) no leg hides the other
    assert tr.visible[3].all()


def test_tracks_agree_with_the_rasterizer(swing_tracks):
    sc, cam, verts, f, seeds, tr = swing_tracks
    # seed frame: pixel-centre seeds hit exactly the rasterizer's face
    frag0 = rasterize(verts[0], f, cam, 1)
    px = np.floor(seeds).astype(int)
    np.testing.assert_array_equal(tr.face, frag0.face_id[px[:, 1], px[:, 0]])
    # later frames: the visible point's pixel is covered by its face or a face sharing a
    # vertex with it (faces are a few pixels wide, the pixel centre is <= 0.71 px away),
    # at a depth close to the point's
    for k in range(1, verts.shape[0]):
        vis = tr.visible[k]
        frag = rasterize(verts[k], f, cam, 1)
        px = np.floor(tr.xy[k, vis]).astype(int)
        fid = frag.face_id[px[:, 1], px[:, 0]]
        assert (fid >= 0).mean() > 0.98
        same = (f[np.maximum(fid, 0)][:, :, None] == f[tr.face[vis]][:, None, :]).any((1, 2))
        assert (same & (fid >= 0)).mean() >= 0.95
        dz = np.abs(frag.depth[px[:, 1], px[:, 0]] - tr.depth[k, vis])
        assert (dz < 0.02).mean() >= 0.95
        # at the exact sub-pixel position the front surface is the tracked face itself
        ex, _, _ = front_surface_at(verts[k], f, cam, tr.xy[k, vis])
        assert (ex == tr.face[vis]).mean() >= 0.99
    # seeding another frame: the rasterizer's face there, and the track passes its seeds
    tr2 = surface_tracks(verts, f, cam, seeds[::5], frames_to_seed=2)
    frag2 = rasterize(verts[2], f, cam, 1)
    px = np.floor(seeds[::5]).astype(int)
    np.testing.assert_array_equal(tr2.face, frag2.face_id[px[:, 1], px[:, 0]])
    hit = tr2.face >= 0
    np.testing.assert_allclose(tr2.xy[2, hit], seeds[::5][hit], atol=1e-9)


def test_other_cameras_and_bad_arguments():
    v, f = _sphere(0.3)
    cam = orbit_camera(45.0, 30.0, resolution=(96, 64))
    seeds = _seeds_on(v, f, cam, 3)
    tr = surface_tracks(v[None], f, cam, seeds)
    assert tr.visible[0].all() and np.abs(tr.xy[0] - seeds).max() < 1e-9
    frames = np.stack([v, v])
    with pytest.raises(SyntheticError, match="verts"):
        surface_tracks(v, f, cam, seeds)
    with pytest.raises(SyntheticError, match="seeds_xy"):
        surface_tracks(frames, f, cam, seeds[:, :1])
    with pytest.raises(SyntheticError, match="frames_to_seed"):
        surface_tracks(frames, f, cam, seeds, frames_to_seed=2)
    with pytest.raises(SyntheticError, match="depth_tol"):
        surface_tracks(frames, f, cam, seeds, depth_tol=-1.0)
    with pytest.raises(SyntheticError, match="camera"):
        surface_tracks(frames, f, "cam", seeds)
    with pytest.raises(SyntheticError, match="faces"):
        surface_tracks(frames, f + 10_000, cam, seeds)
