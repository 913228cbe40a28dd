"""Synthetic scenes: closed outward meshes, exact rest pose, analytic motion."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.sparse
import scipy.sparse.csgraph
import torch
import trimesh

from pipeline.cli.synth import SCENE_NAMES
from pipeline.conventions import frame_times
from pipeline.synthetic import (
    SCENES,
    BendScene,
    HTwistScene,
    LimbScene,
    SwingScene,
    SyntheticError,
    SyntheticScene,
    TouchingScene,
    TurnScene,
    TwistScene,
    get_scene,
)
from pipeline.synthetic.primitives import signed_volume

TAUS = (0.0, 0.25, 0.5, 0.8, 1.0)


def _winding_number(verts: np.ndarray, faces: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Generalised winding number (sum of signed solid angles / 4 pi) of points [M, 3]."""
    a, b, c = (verts[faces[:, k]][None] - points[:, None] for k in range(3))  # [M, F, 3]
    la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
    det = np.einsum("mfi,mfi->mf", a, np.cross(b, c))
    dot = lambda x, y: np.einsum("mfi,mfi->mf", x, y)  # noqa: E731
    denom = la * lb * lc + dot(a, b) * lc + dot(a, c) * lb + dot(b, c) * la
    return 2 * np.arctan2(det, denom).sum(1) / (4 * np.pi)


@pytest.fixture(scope="module", params=SCENES)
def scene(request) -> SyntheticScene:
    return get_scene(request.param, seed=0)


def test_scene_names_match_cli():
    assert SCENES == ("bend", "limb", "twist", "touching", "swing", "turn", "htwist", "wave")
    assert SCENE_NAMES == SCENES


def test_mesh_is_closed_outward_and_bounded(scene):
    m = scene.rest_mesh
    assert m.verts.dtype == torch.float32 and m.faces.dtype == torch.int64
    assert m.vert_colors is not None and m.vert_colors.dtype == torch.float32
    assert 500 <= m.n_verts <= 4000
    v, f = m.verts.numpy().astype(np.float64), m.faces.numpy()
    tm = trimesh.Trimesh(v, f, process=False)
    assert tm.is_watertight and tm.is_winding_consistent
    assert tm.euler_number == 2  # one closed genus-0 surface
    assert signed_volume(v, f) > 0.01  # outward (CCW) faces
    # locally too: just behind a face is inside (winding number 1), just in front outside
    rng = np.random.default_rng(0)
    pick = rng.choice(len(f), 150, replace=False)
    a, b, c = (v[f[pick, k]] for k in range(3))
    n = np.cross(b - a, c - a)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    centre = (a + b + c) / 3
    np.testing.assert_allclose(_winding_number(v, f, centre - 1e-3 * n), 1.0, atol=1e-3)
    np.testing.assert_allclose(_winding_number(v, f, centre + 1e-3 * n), 0.0, atol=1e-3)
    r = np.linalg.norm(v, axis=1)
    assert r.max() <= 0.5 + 1e-6
    assert r.max() >= 0.35  # uses the unit sphere budget, not a speck
    for tau in TAUS:  # stays closed and outward while moving
        vt = scene.verts_at(tau).numpy().astype(np.float64)
        assert signed_volume(vt, f) > 0.5 * signed_volume(v, f)


def test_rest_pose_and_transform_agree(scene):
    rest = scene.rest_mesh.verts
    assert torch.equal(scene.verts_at(0.0), rest)
    for tau in TAUS:
        R, t = scene.transform_at(rest, tau)
        assert R.shape == (rest.shape[0], 3, 3) and t.shape == rest.shape
        assert R.dtype == torch.float32 and t.dtype == torch.float32
        moved = torch.einsum("mij,mj->mi", R, rest) + t
        assert (moved - scene.verts_at(tau)).abs().max() < 1e-5
        eye = torch.eye(3).expand_as(R)
        assert (R @ R.transpose(1, 2) - eye).abs().max() < 1e-5
        assert (torch.linalg.det(R) - 1).abs().max() < 1e-5


def test_frames_follow_tau(scene):
    fr = scene.frames(5)
    assert fr.shape == (5, scene.n_verts, 3) and fr.dtype == torch.float32
    for i, tau in enumerate(frame_times(5)):
        assert torch.equal(fr[i], scene.verts_at(float(tau)))
    assert torch.equal(scene.frames(1)[0], scene.rest_mesh.verts)


def test_motion_is_visible_in_the_image_plane(scene):
    # the largest displacement over the sampled times (swing and turn are back at rest at
    # tau = 1, their peaks are at tau = 0.25 and 0.75)
    d = [scene.verts_at(tau) - scene.rest_mesh.verts for tau in TAUS[1:]]
    assert max(float(x[:, :2].norm(dim=1).max()) for x in d) > 0.12  # XY: the image plane
    assert sum(float(x.norm(dim=1).max()) > 0.05 for x in d) >= 2  # not a one-frame blip


@pytest.mark.parametrize("tau", [0.25, 0.75, 1.0])
def test_deformation_does_not_fold(scene, tau):
    """det of the field's Jacobian (central differences) stays well above 0 at vertices."""
    p = scene.rest_mesh.verts[::7].to(torch.float64)
    h = 1e-3

    def f(q):
        R, t = scene.transform_at(q, tau)
        return (torch.einsum("mij,mj->mi", R.double(), q) + t.double()).double()

    J = torch.stack(
        [(f(p + h * e) - f(p - h * e)) / (2 * h) for e in torch.eye(3, dtype=torch.float64)],
        dim=-1,
    )
    det = torch.linalg.det(J)
    assert det.min() > 0.3
    assert det.max() < 6.0


def test_seed_changes_only_small_things():
    a, b, c = get_scene("bend", 0), get_scene("bend", 0), get_scene("bend", 1)
    assert torch.equal(a.rest_mesh.verts, b.rest_mesh.verts)
    assert torch.equal(a.rest_mesh.vert_colors, b.rest_mesh.vert_colors)
    assert torch.equal(a.verts_at(0.7), b.verts_at(0.7))
    assert torch.equal(a.rest_mesh.verts, c.rest_mesh.verts)  # same geometry
    assert not torch.equal(a.rest_mesh.vert_colors, c.rest_mesh.vert_colors)
    for name in SCENES:
        for seed in range(5):
            assert 0.95 <= get_scene(name, seed).amplitude <= 1.05


def test_colors_are_textured(scene):
    c = scene.rest_mesh.vert_colors
    assert c.min() >= 0 and c.max() <= 1
    assert (c.std(0) > 0.08).all()  # colourful across the object
    # texture: neighbouring vertices differ (bands), not just one smooth gradient
    e = scene.rest_mesh.faces[:, :2]
    jumps = (c[e[:, 0]] - c[e[:, 1]]).abs().sum(1)
    assert (jumps > 0.15).float().mean() > 0.05


def _ring_angle(rest: np.ndarray, moved: np.ndarray) -> np.ndarray:
    """Rotation angle about +Y from rest to moved, per point (XZ plane)."""
    a = np.arctan2(rest[:, 0], rest[:, 2])
    b = np.arctan2(moved[:, 0], moved[:, 2])
    return np.angle(np.exp(1j * (b - a)))


def test_twist_angle_matches_analytic_at_the_ends():
    sc = get_scene("twist", seed=0)
    assert isinstance(sc, TwistScene)
    rest = sc.rest_mesh.verts.numpy().astype(np.float64)
    y = rest[:, 1]
    top = np.abs(y - sc.half_length) < 1e-6
    bottom = np.abs(y + sc.half_length) < 1e-6
    assert top.sum() == bottom.sum() == 40
    assert math.radians(170) < sc.max_twist < math.radians(190)
    for tau, expect in ((0.5, 0.5 * sc.max_twist), (1.0, sc.max_twist)):
        moved = sc.verts_at(tau).numpy().astype(np.float64)
        ang_top = _ring_angle(rest[top], moved[top])  # wrapped to (-pi, pi]
        assert np.abs(np.exp(1j * ang_top) - np.exp(1j * expect)).max() < 1e-5
        np.testing.assert_allclose(_ring_angle(rest[bottom], moved[bottom]), 0.0, atol=1e-6)
        # cross-sections keep their height and shape (a pure rotation about Y)
        np.testing.assert_allclose(moved[:, 1], rest[:, 1], atol=1e-6)
        np.testing.assert_allclose(
            np.linalg.norm(moved[:, [0, 2]], axis=1),
            np.linalg.norm(rest[:, [0, 2]], axis=1),
            atol=1e-6,
        )
    # transform_at anywhere on the axis: R is the rotation about Y by the local angle
    q = torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.36, 0.0], [0.3, -0.5, 0.1]])
    R, t = sc.transform_at(q, 1.0)
    for k, yk in enumerate([0.0, 0.36, -0.5]):
        a = float(sc.twist_angle(yk, 1.0))
        ref = torch.tensor(
            [[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]]
        )
        assert torch.allclose(R[k], ref, atol=1e-6)
    assert t.abs().max() == 0
    np.testing.assert_allclose(float(sc.twist_angle(0.0, 1.0)), 0.5 * sc.max_twist)


def _edge_graph(verts: np.ndarray, faces: np.ndarray) -> scipy.sparse.csr_matrix:
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    w = np.linalg.norm(verts[e[:, 0]] - verts[e[:, 1]], axis=1)
    n = verts.shape[0]
    return scipy.sparse.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()


def test_touching_gap_is_small_in_space_but_large_on_the_surface():
    sc = get_scene("touching", seed=0)
    assert isinstance(sc, TouchingScene)
    v = sc.rest_mesh.verts.numpy().astype(np.float64)
    f = sc.rest_mesh.faces.numpy()
    size = float(np.linalg.norm(v.max(0) - v.min(0), ord=np.inf))  # largest extent
    assert 0.75 < size <= 1.0
    left = (v[:, 0] < 0) & (v[:, 1] > 0.2)
    right = (v[:, 0] > 0) & (v[:, 1] > 0.2)
    d = np.linalg.norm(v[left][:, None] - v[right][None], axis=2)
    gap = d.min()
    assert sc.gap == pytest.approx(0.02, abs=1e-9)
    assert sc.gap <= gap < 0.05 * size  # the mesh is inscribed in the analytic surface
    assert gap < sc.gap + 0.01
    geo = scipy.sparse.csgraph.dijkstra(
        _edge_graph(v, f), directed=False, indices=[sc.landmarks["tip_left"]]
    )[0]
    i, j = np.unravel_index(np.argmin(d), d.shape)
    a, b = np.flatnonzero(left)[i], np.flatnonzero(right)[j]
    along = scipy.sparse.csgraph.dijkstra(_edge_graph(v, f), directed=False, indices=[a])[0][b]
    assert along > 1.5  # about half the ring circumference, twice
    assert along / gap > 50
    tips = np.linalg.norm(v[sc.landmarks["tip_left"]] - v[sc.landmarks["tip_right"]])
    assert geo[sc.landmarks["tip_right"]] > 1.5 and tips < 0.05
    # the arms then move differently: the right opens for good, the left swings back
    tl, tr = sc.landmarks["tip_left"], sc.landmarks["tip_right"]
    end, mid = sc.verts_at(1.0).numpy(), sc.verts_at(0.5).numpy()
    assert np.linalg.norm(end[tl] - v[tl]) < 1e-5
    assert np.linalg.norm(end[tr] - v[tr]) > 0.15
    assert np.linalg.norm(mid[tl] - mid[tr]) > tips + 0.15


def test_limb_segments_are_rigid_and_bend_at_the_joint():
    sc = get_scene("limb", seed=0)
    assert isinstance(sc, LimbScene)
    rest = sc.rest_mesh.verts.numpy().astype(np.float64)
    moved = sc.verts_at(1.0).numpy().astype(np.float64)
    lower = rest[:, 1] < -sc.blend
    upper = rest[:, 1] > sc.blend
    np.testing.assert_array_equal(moved[lower], rest[lower])  # fixed segment
    # upper segment: one rotation about Z by the joint angle about the pivot
    a = sc.joint_angle(1.0)
    assert a == pytest.approx(math.radians(90) * sc.amplitude)
    Rz = np.array([[math.cos(a), -math.sin(a), 0], [math.sin(a), math.cos(a), 0], [0, 0, 1]])
    expect = (rest[upper] - sc.pivot) @ Rz.T + sc.pivot
    np.testing.assert_allclose(moved[upper], expect, atol=2e-6)
    tip = sc.landmarks["top"]
    assert moved[tip, 0] < -0.4  # the forearm points along -X at 90 deg


def test_bend_cross_sections_move_rigidly_with_known_end_angle():
    sc = get_scene("bend", seed=0)
    assert isinstance(sc, BendScene)
    rest = sc.rest_mesh.verts.numpy().astype(np.float64)
    moved = sc.verts_at(1.0).numpy().astype(np.float64)
    y_end = sc.half_length
    ring = np.abs(rest[:, 1] - y_end) < 1e-6
    assert ring.sum() == 40
    # the ring's axis direction: normal of the best-fit plane through the moved ring
    c = moved[ring].mean(0)
    normal = np.linalg.svd(moved[ring] - c)[2][-1]
    normal *= np.sign(normal[1])
    expect_angle = sc.curvature(1.0) * y_end  # tangent turns by kappa * s
    got = math.atan2(normal[0], normal[1])
    assert got == pytest.approx(expect_angle, abs=1e-5)
    # the centre slice (y = 0) stays put; distances inside a ring are preserved
    R, t = sc.transform_at(torch.tensor([[0.05, 0.0, 0.02], [-0.1, 0.0, 0.0]]), 1.0)
    assert torch.equal(R, torch.eye(3).expand(2, 3, 3)) and t.abs().max() < 1e-12
    dr = np.linalg.norm(rest[ring][:, None] - rest[ring][None], axis=2)
    dm = np.linalg.norm(moved[ring][:, None] - moved[ring][None], axis=2)
    np.testing.assert_allclose(dm, dr, atol=2e-6)
    total = sc.curvature(1.0) * 2 * (sc.half_length + sc.radius)
    assert total == pytest.approx(sc.max_bend)


def test_bad_arguments_are_named():
    with pytest.raises(SyntheticError, match="unknown scene 'nope'.*bend, limb, twist, touching"):
        get_scene("nope")
    sc = get_scene("twist")
    with pytest.raises(SyntheticError, match="tau must be in"):
        sc.verts_at(1.5)
    with pytest.raises(SyntheticError, match="tau must be a float"):
        sc.verts_at("0.5")
    with pytest.raises(SyntheticError, match=r"points must have shape \(M, 3\)"):
        sc.transform_at(torch.zeros(4, 2), 0.5)
    with pytest.raises(SyntheticError, match="seed"):
        get_scene("bend", seed=-1)
    with pytest.raises(SyntheticError, match="n_frames"):
        sc.frames(0)


def _deformed(sc: SyntheticScene, p: np.ndarray, tau: float) -> np.ndarray:
    R, t = sc._field(p, tau)
    return np.einsum("mij,mj->mi", R, p) + t


def test_swing_legs_move_in_depth_rigidly_and_never_touch():
    sc = get_scene("swing", seed=0)
    assert isinstance(sc, SwingScene)
    rest = sc.rest_mesh.verts.numpy().astype(np.float64)
    fl, fr = sc.landmarks["foot_left"], sc.landmarks["foot_right"]
    assert rest[fl, 0] < 0 < rest[fr, 0] and rest[fl, 1] == rest[fr, 1] == rest[:, 1].min()
    a = math.radians(40) * sc.amplitude
    assert sc.leg_angles(0.25) == pytest.approx((a, -a))
    assert sc.leg_angles(0.0) == (0.0, -0.0)
    # the feet swing towards / away from the camera (+Z is towards it), in opposite phase
    peak, back = sc.verts_at(0.25).numpy(), sc.verts_at(0.75).numpy()
    assert peak[fr, 2] > 0.15 and peak[fl, 2] < -0.15
    assert back[fr, 2] < -0.15 and back[fl, 2] > 0.15
    # ... and towards each other in x at tau = 0.25 (apart at 0.75)
    assert peak[fr, 0] - peak[fl, 0] < 0.1 < 0.24 - 1e-6 <= rest[fr, 0] - rest[fl, 0]
    assert back[fr, 0] - back[fl, 0] > 0.35
    # the bridge above the blend zone is fixed; each lower leg moves rigidly about its hip
    top = rest[:, 1] >= sc.hip_y + sc.blend
    np.testing.assert_array_equal(peak[top], rest[top].astype(np.float32))
    for side, angle in ((-1, a), (+1, -a)):
        leg = (rest[:, 1] < sc.hip_y - sc.blend) & (np.sign(rest[:, 0]) == side)
        assert leg.sum() > 500
        k = sc.axis
        Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
        R = np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx
        expect = (rest[leg] - sc.hip(side)) @ R.T + sc.hip(side)
        np.testing.assert_allclose(peak[leg], expect, atol=2e-6)
    # the swing axis is horizontal, turned 25..35 deg about Y from X
    assert sc.axis[1] == 0 and 25 <= math.degrees(math.acos(sc.axis[0])) <= 35
    # the legs never intersect: the deformed leg axes stay > 2 radius apart at every time
    # (the rest surfaces lie within ``radius`` of their axes and the lower legs are rigid),
    # and the mesh vertices of one leg stay outside the other
    ys = np.linspace(sc.foot_y, sc.top_y, 300)
    axis_l = np.stack([np.full_like(ys, -sc.leg_x), ys, 0 * ys], 1)
    axis_r = axis_l * [-1, 1, 1]
    leg_l = (rest[:, 0] < 0) & (rest[:, 1] < sc.top_y)
    leg_r = (rest[:, 0] > 0) & (rest[:, 1] < sc.top_y)
    worst = np.inf
    for tau in np.linspace(0, 1, 81):
        al, ar = _deformed(sc, axis_l, tau), _deformed(sc, axis_r, tau)
        worst = min(worst, np.linalg.norm(al[:, None] - ar[None], axis=2).min())
        v = _deformed(sc, rest, tau)
        assert np.linalg.norm(v[leg_l][::3, None] - ar[None], axis=2).min() > sc.radius + 0.03
        assert np.linalg.norm(v[leg_r][::3, None] - al[None], axis=2).min() > sc.radius + 0.03
    assert worst > 2 * sc.radius + 0.03


def test_swing_front_leg_hides_the_back_leg_in_the_reference_view():
    from pipeline.conventions import reference_camera
    from pipeline.synthetic import rasterize

    sc = get_scene("swing", seed=0)
    cam = reference_camera(128)
    rest = sc.rest_mesh.verts.numpy()
    f = sc.rest_mesh.faces.numpy()
    low = sc.hip_y - sc.blend
    left_faces = np.flatnonzero((rest[f, 0] < 0).all(1) & (rest[f, 1] < low).all(1))
    right_faces = np.flatnonzero((rest[f, 0] > 0).all(1) & (rest[f, 1] < low).all(1))
    counts = []
    for tau in (0.0, 0.25, 0.75):
        v = sc.verts_at(tau).numpy()
        full = rasterize(v, f, cam, 1).face_id
        alone = rasterize(v, f[left_faces], cam, 1).face_id >= 0  # the left lower leg only
        hidden = alone & np.isin(full, right_faces)
        counts.append(int(hidden.sum()))
    assert counts[0] == 0 and counts[2] == 0
    assert counts[1] > 80  # at tau = 0.25 the right leg passes in front of the left one


def test_turn_is_rigid_about_the_vertical_axis_and_changes_the_silhouette():
    from pipeline.conventions import reference_camera
    from pipeline.synthetic import rasterize

    sc = get_scene("turn", seed=0)
    assert isinstance(sc, TurnScene)
    rest = sc.rest_mesh.verts.numpy().astype(np.float64)
    a = sc.turn_angle(0.25)
    assert a == pytest.approx(math.radians(60) * sc.amplitude)
    assert sc.turn_angle(0.75) == pytest.approx(-a) and sc.turn_angle(1.0) == pytest.approx(0)
    sub = rest[::25]
    for tau in (0.25, 0.6, 0.75):
        moved = sc.verts_at(tau).numpy().astype(np.float64)
        R, t = sc.transform_at(sc.rest_mesh.verts, tau)
        assert t.abs().max() == 0
        b = sc.turn_angle(tau)
        Ry = np.array([[math.cos(b), 0, math.sin(b)], [0, 1, 0], [-math.sin(b), 0, math.cos(b)]])
        np.testing.assert_allclose(R.numpy(), np.broadcast_to(Ry, R.shape), atol=1e-6)
        np.testing.assert_allclose(moved, rest @ Ry.T, atol=2e-6)
        dm = np.linalg.norm(moved[::25][:, None] - moved[::25][None], axis=2)
        np.testing.assert_allclose(dm, np.linalg.norm(sub[:, None] - sub[None], axis=2), atol=3e-6)
        np.testing.assert_allclose(moved[:, 1], rest[:, 1], atol=1e-6)
    # not rotationally symmetric about Y: the silhouette changes as it turns
    cam = reference_camera(128)
    f = sc.rest_mesh.faces.numpy()
    masks = [rasterize(sc.verts_at(tau), f, cam, 1).face_id >= 0 for tau in (0.0, 0.25, 0.75)]
    for m in masks[1:]:
        assert (masks[0] & m).sum() / (masks[0] | m).sum() < 0.85
    # the radius about Y varies around the body (asymmetric cross-sections off the axis)
    ring = np.abs(rest[:, 1]) < 0.01
    r = np.hypot(rest[ring, 0], rest[ring, 2])
    assert r.max() - r.min() > 0.05


def test_htwist_left_end_fixed_right_end_turned_about_x():
    sc = get_scene("htwist", seed=0)
    assert isinstance(sc, HTwistScene)
    rest = sc.rest_mesh.verts.numpy().astype(np.float64)
    ext = rest.max(0)
    assert ext[0] == pytest.approx(sc.half_length + sc.cap_length, abs=1e-6)
    assert ext[1] == pytest.approx(sc.half_y, abs=1e-6) and ext[2] == pytest.approx(sc.half_z)
    assert rest[sc.landmarks["left"], 0] < 0 < rest[sc.landmarks["right"], 0]
    left = rest[:, 0] <= -sc.half_length + 1e-6
    right_ring = np.abs(rest[:, 0] - sc.half_length) < 1e-6
    assert right_ring.sum() == 40
    assert math.radians(170) < sc.max_twist < math.radians(190)
    for tau in (0.25, 0.5, 1.0):
        moved = sc.verts_at(tau).numpy().astype(np.float64)
        np.testing.assert_array_equal(moved[left], rest[left].astype(np.float32))
        np.testing.assert_allclose(moved[:, 0], rest[:, 0], atol=1e-6)  # slices stay put
        np.testing.assert_allclose(
            np.linalg.norm(moved[:, 1:], axis=1), np.linalg.norm(rest[:, 1:], axis=1), atol=1e-6
        )
        expect = sc.max_twist * ease_(tau)
        assert float(sc.twist_angle(sc.half_length, tau)) == pytest.approx(expect)
        a0 = np.arctan2(rest[right_ring, 2], rest[right_ring, 1])
        a1 = np.arctan2(moved[right_ring, 2], moved[right_ring, 1])
        assert np.abs(np.exp(1j * (a1 - a0)) - np.exp(1j * expect)).max() < 1e-5
    # out of the image plane: the wide faces turn towards -Z (away from / edge-on to the camera)
    mid = sc.verts_at(0.5).numpy()
    assert np.abs(mid[:, 2] - rest[:, 2]).max() > 0.12


def ease_(tau: float) -> float:
    return 0.5 - 0.5 * math.cos(math.pi * tau)


def test_wave_centre_line_is_an_arc_length_curve_whose_bend_travels():
    sc = get_scene("wave", seed=0)
    assert sc.__class__.__name__ == "WaveScene"
    y = np.linspace(-0.44, 0.44, 881)
    axis = np.stack([np.zeros_like(y), y, np.zeros_like(y)], 1)
    peaks = []
    for tau in (0.3, 0.5, 0.7):
        R, t = sc.transform_at(torch.from_numpy(axis), tau)
        c = (torch.einsum("mij,mj->mi", R.double(), torch.from_numpy(axis)) + t.double()).numpy()
        d = np.diff(c, axis=0)
        # the centre line keeps its length (unit speed) and its tangent is the turn angle
        np.testing.assert_allclose(np.linalg.norm(d, axis=1), np.diff(y), rtol=1e-4)
        tangent = np.arctan2(d[:, 0], d[:, 1])
        theta = sc.turn_angle(0.5 * (y[1:] + y[:-1]), tau)
        np.testing.assert_allclose(tangent, theta, atol=1e-4)
        # the slice at y = 0 stays put; the whole turn is inside the tube once ramped in
        i0 = int(np.argmin(np.abs(y)))
        assert np.abs(c[i0]).max() < 1e-6
        total = float(sc.turn_angle(0.44, tau) - sc.turn_angle(-0.44, tau))
        assert total == pytest.approx(sc.max_turn, abs=1e-9)
        # the curvature is the derivative of the turn angle, peaked at the bump's centre
        k = sc.curvature(y, tau)
        np.testing.assert_allclose(np.gradient(sc.turn_angle(y, tau), y), k, atol=2e-2)
        peaks.append(float(y[np.argmax(k)]))
    np.testing.assert_allclose(peaks, [-0.12, 0.0, 0.12], atol=1e-3)
    # which end moves changes: the lower end while the bump is below the centre, then the upper
    rest = sc.rest_mesh.verts.numpy()
    top, bottom = sc.landmarks["top"], sc.landmarks["bottom"]
    early = sc.verts_at(0.3).numpy() - rest
    late = sc.verts_at(0.7).numpy() - rest
    assert np.linalg.norm(early[bottom]) > 3 * np.linalg.norm(early[top])
    assert np.linalg.norm(late[top]) > 3 * np.linalg.norm(late[bottom])
