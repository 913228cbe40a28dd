"""Surface-motion fidelity (pipeline.stages.dynamic_eval.motion_fidelity): exact closest points
on triangles, analytic motions with known scores, frame selection and the world map."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.stages.artifacts import CropRecord
from pipeline.stages.dynamic_eval import (
    EvaluationError,
    GroundTruth,
    WorldMap,
    closest_point_on_triangles,
    closest_surface_point,
    evaluate,
    motion_fidelity,
)

T = 6


def _bend(n_frames: int = T):
    from pipeline.synthetic import get_scene

    scene = get_scene("bend")
    return scene, scene.frames(n_frames).double().numpy(), scene.rest_mesh.faces.numpy()


def _grid(n: int = 21, half: float = 1.0):
    """A square in z = 0, x, y in [-half, half], n x n vertices, two triangles per cell."""
    x = np.linspace(-half, half, n)
    X, Y = np.meshgrid(x, x, indexing="ij")
    v = np.stack([X.ravel(), Y.ravel(), np.zeros(n * n)], 1)
    idx = np.arange(n * n).reshape(n, n)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    f = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1)
                        .reshape(-1, 3)])  # fmt: skip
    return v, f


def _rot_x(theta: float) -> np.ndarray:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def _brute(points, verts, faces):
    n, m = len(points), len(faces)
    p = np.repeat(points, m, 0)
    tri = np.tile(verts[faces], (n, 1, 1))
    bary = closest_point_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
    q = np.einsum("nkd,nk->nd", tri, bary)
    return np.linalg.norm(q - p, axis=1).reshape(n, m).min(1)


# ---------------------------------------------------------------- closest points


def test_closest_point_on_a_triangle_in_every_region():
    a, b, c = np.array([0.0, 0, 0]), np.array([1.0, 0, 0]), np.array([0.0, 1, 0])
    cases = {  # point -> barycentrics of the closest point
        (0.2, 0.3, 0.7): (0.5, 0.2, 0.3),  # above the interior: its foot
        (-1.0, -1.0, 0.2): (1, 0, 0),  # vertex A
        (2.0, -0.5, -0.1): (0, 1, 0),  # vertex B
        (-0.3, 2.0, 0.0): (0, 0, 1),  # vertex C
        (0.4, -3.0, 1.0): (0.6, 0.4, 0),  # edge AB
        (-2.0, 0.25, 0.0): (0.75, 0, 0.25),  # edge AC
        (1.0, 1.0, 0.5): (0, 0.5, 0.5),  # edge BC
    }
    p = np.array(list(cases), np.float64)
    n = len(p)
    got = closest_point_on_triangles(p, np.tile(a, (n, 1)), np.tile(b, (n, 1)), np.tile(c, (n, 1)))
    np.testing.assert_allclose(got, np.array(list(cases.values()), np.float64), atol=1e-12)
    # random triangles and points: never farther than any point of a dense barycentric grid
    rng = np.random.default_rng(0)
    tri = rng.normal(size=(200, 3, 3))
    tri[:10, 2] = tri[:10, 0] + 2 * (tri[:10, 1] - tri[:10, 0])  # degenerate: collinear
    p = rng.normal(size=(200, 3)) * 2
    bary = closest_point_on_triangles(p, tri[:, 0], tri[:, 1], tri[:, 2])
    assert np.all(bary >= -1e-12) and np.allclose(bary.sum(1), 1)
    d = np.linalg.norm(np.einsum("nkd,nk->nd", tri, bary) - p, axis=1)
    u, w = np.meshgrid(np.linspace(0, 1, 61), np.linspace(0, 1, 61))
    keep = u + w <= 1
    grid = np.stack([1 - u[keep] - w[keep], u[keep], w[keep]], 1)  # [G, 3]
    dense = np.einsum("gk,nkd->ngd", grid, tri)
    assert np.all(d <= np.linalg.norm(dense - p[:, None], axis=-1).min(1) + 1e-12)


def test_closest_surface_point_matches_brute_force():
    _, frames, faces = _bend(2)
    verts = frames[0]
    rng = np.random.default_rng(1)
    pts = np.concatenate(
        [
            verts[rng.choice(len(verts), 150)] + rng.normal(scale=0.03, size=(150, 3)),
            rng.uniform(-0.8, 0.8, (50, 3)),  # inside and far outside
            verts[:20],  # on vertices
        ]
    )
    tie = closest_surface_point(pts, verts, faces)
    np.testing.assert_allclose(tie.distance, _brute(pts, verts, faces), atol=1e-12)
    on = tie.at(verts)
    np.testing.assert_allclose(np.linalg.norm(on - pts, axis=1), tie.distance, atol=1e-12)
    assert np.all(tie.bary >= -1e-12) and np.allclose(tie.bary.sum(1), 1)
    assert tie.distance[-20:].max() < 1e-12
    # the same tie carried to other vertex positions is the same face combination
    np.testing.assert_allclose(
        tie.at(frames)[1], np.einsum("nkd,nk->nd", frames[1][faces[tie.face]], tie.bary)
    )


# ---------------------------------------------------------------- analytic scores


def test_truth_itself_rest_half_and_opposite():
    _, g, faces = _bend()
    assert motion_fidelity(g, g, faces).fidelity == pytest.approx(1.0, abs=1e-6)
    rest = np.repeat(g[:1], T, 0)
    s0 = motion_fidelity(rest, g, faces)
    assert s0.fidelity == pytest.approx(0.0, abs=1e-12)
    assert s0.err_hi == pytest.approx(s0.truth_hi, rel=1e-12)
    assert s0.per_frame == pytest.approx([0.0] * len(s0.frames), abs=1e-12)
    half = g[:1] + 0.5 * (g - g[:1])
    s = motion_fidelity(half, g, faces)
    assert s.fidelity == pytest.approx(0.5, abs=1e-6)
    assert s.per_frame == pytest.approx([0.5] * len(s.frames), abs=1e-6)
    assert s.err_hi == pytest.approx(0.5 * s.truth_hi, rel=1e-6)
    assert motion_fidelity(2 * g[:1] - g, g, faces).fidelity == pytest.approx(-1.0, abs=1e-6)
    # in ground-truth units, invariant to a common similarity of both
    big = 3.0 * half @ _rot_x(0.4).T + 1.0
    s3 = motion_fidelity(big, 3.0 * g @ _rot_x(0.4).T + 1.0, faces)
    assert s3.fidelity == pytest.approx(0.5, abs=1e-6)
    assert s3.truth_hi == pytest.approx(3 * s.truth_hi, rel=1e-9)


def test_a_differently_sampled_copy_moving_with_the_truth():
    scene, g, faces = _bend()
    # face centroids and edge midpoints: on the truth surface, carried exactly by it
    cent = g[:, faces].mean(2)
    mid = 0.5 * (g[:, faces[:, 0]] + g[:, faces[:, 1]])
    s = motion_fidelity(np.concatenate([cent, mid], 1), g, faces)
    assert s.fidelity == pytest.approx(1.0, abs=1e-9)
    # area samples of the rest surface moved by the analytic deformation field (not by the
    # truth mesh's piecewise-linear interpolation): a different discretisation of the motion
    from pipeline.stages.dynamic_eval import sample_surface

    p = torch.from_numpy(sample_surface(g[0], faces, 3000, seed=2))
    taus = np.linspace(0, 1, T)
    moved = []
    for tau in taus:
        R, t = scene.transform_at(p.float(), float(tau))
        moved.append((R.double() @ p[:, :, None])[..., 0] + t.double())
    s = motion_fidelity(torch.stack(moved).numpy(), g, faces)
    assert 0.99 < s.fidelity < 1.0


def test_a_constant_offset_from_the_surface_tie():
    v, f = _grid()
    thetas = np.linspace(0, 1.2, T)
    g = np.stack([v @ _rot_x(th).T for th in thetas])
    # translating rigidly: an offset off the surface changes nothing
    shift = np.stack([v + [0.1 * k, -0.05 * k, 0.2 * k] for k in range(T)])
    off = np.array([0.0, 0.0, 0.1])
    assert motion_fidelity(shift + off, shift, f).fidelity == pytest.approx(1.0, abs=1e-12)
    # turning about x by theta: the vertex h above the plane moves h 2 sin(theta / 2) away
    # from its tie's motion, and the tie (its foot) moves |y| 2 sin(theta / 2)
    h = 0.1
    r = np.stack([(v + [0, 0, h]) @ _rot_x(th).T for th in thetas])
    s = motion_fidelity(r, g, f)
    want = 1 - h / np.abs(v[:, 1]).mean()
    assert s.fidelity == pytest.approx(want, abs=1e-9)
    assert s.per_frame == pytest.approx([want] * len(s.frames), abs=1e-9)
    assert s.tie_distance == pytest.approx(h, abs=1e-12)
    # the same offset inside the plane: each vertex sits on the surface delta away (along
    # y) from the point whose motion it follows, so its tie is off by delta
    d = 0.05
    vv = v[v[:, 1] <= 1 - d + 1e-9]  # ties that stay on the square
    r = np.stack([vv @ _rot_x(th).T for th in thetas]) + [0, d, 0]
    s = motion_fidelity(r, g, f)
    assert s.tie_distance < 1e-12
    want = 1 - d / np.abs(vv[:, 1] + d).mean()
    assert s.fidelity == pytest.approx(want, abs=1e-9)


def test_the_higher_motion_half_of_the_frames():
    v, f = _grid(5)
    amp = [0.0, 1.0, 3.0, 2.0, 5.0, 4.0, 0.5]
    g = np.stack([v + [a, 0, 0] for a in amp])
    r = g.copy()
    r[2] += [0.3, 0, 0]  # only frame 2 is off: 0.3 / 3
    s = motion_fidelity(r, g, f)
    assert s.frames == [2, 4, 5]  # ceil(6 / 2) of frames 1..6
    assert s.per_frame == pytest.approx([0.9, 1.0, 1.0])
    assert s.fidelity == pytest.approx(1 - 0.1 / 4.0)
    assert s.err_hi == pytest.approx(0.1) and s.truth_hi == pytest.approx(4.0)
    assert motion_fidelity(r[:2], g[:2], f).frames == [1]
    with pytest.raises(EvaluationError):
        motion_fidelity(r[:1], g[:1], f)
    with pytest.raises(EvaluationError):
        motion_fidelity(r, g[:3], f)
    with pytest.raises(EvaluationError):
        motion_fidelity(r, np.repeat(g[:1], len(g), 0), f)


# ---------------------------------------------------------------- through evaluate


def _record(n: int) -> CropRecord:
    return CropRecord(
        source_name="x", kind="folder", decoder="opencv", source_width=256, source_height=256,
        n_source_frames=n, source_fps=12.0, fps=12.0, frame_indices=list(range(n)), crop_x0=0,
        crop_y0=0, crop_side=256, scale=1.0, resolution=256, mask_method="alpha",
    )  # fmt: skip


def test_evaluate_maps_the_result_into_the_source_world():
    from pipeline.conventions.rotations import so3_exp

    _, g, faces = _bend()
    wm = WorldMap(
        1.3,
        so3_exp(torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)).numpy(),
        np.array([0.1, -0.2, 0.05]),
    )

    class Known(GroundTruth):
        def world_map(self, record):
            return wm

    truth = Known(folder=None, verts=g, faces=faces, cameras={})  # type: ignore[arg-type]
    half_src = g[:1] + 0.5 * (g - g[:1])
    direct = motion_fidelity(half_src, g, faces)
    in_pipeline = np.stack([wm.to_pipeline(x) for x in half_src])
    out = evaluate(in_pipeline, in_pipeline[0], faces, None, _record(T), truth,
                   chamfer_samples=500)  # fmt: skip
    assert out["motion_fidelity"] == pytest.approx(0.5, abs=1e-6)
    assert out["motion_fidelity"] == pytest.approx(direct.fidelity, abs=1e-9)
    assert out["motion_frames"] == direct.frames == [3, 4, 5]
    assert out["motion_fidelity_per_frame"] == pytest.approx(direct.per_frame, abs=1e-9)
    assert out["motion_err_hi"] == pytest.approx(direct.err_hi, rel=1e-9)
    assert out["motion_truth_hi"] == pytest.approx(direct.truth_hi, rel=1e-9)
    for key in ("chamfer_learned_hi", "chamfer_static_hi", "hi_frames", "world_scale"):
        assert key in out
    # without the inverse map the ties would be elsewhere: a different score
    unmapped = motion_fidelity(in_pipeline, g, faces).fidelity
    assert abs(unmapped - 0.5) > 0.05


def test_depth_and_plane_gains_separate_the_view_axis():
    """A square turning about the vertical axis (its motion mostly along the view axis Z):
    the truth gives gains 1 and sign agreement 1; half the depth motion gives depth gain 0.5
    with the plane gain still 1; the depth motion mirrored (the sign one view cannot see)
    gives depth gain -1 and sign agreement 0."""
    v, f = _grid(11, 0.3)
    c, s = np.cos(np.linspace(0, 1.0, T)), np.sin(np.linspace(0, 1.0, T))
    g = np.stack([np.stack([v[:, 0] * ci, v[:, 1], -v[:, 0] * si], 1) for ci, si in zip(c, s)])
    full = motion_fidelity(g, g, f)
    assert full.depth_gain == pytest.approx(1.0, abs=1e-9)
    assert full.plane_gain == pytest.approx(1.0, abs=1e-9)
    assert full.depth_sign_agreement == pytest.approx(1.0)
    half = g.copy()
    half[..., 2] *= 0.5
    h = motion_fidelity(half, g, f)
    assert h.depth_gain == pytest.approx(0.5, abs=1e-9)
    assert h.plane_gain == pytest.approx(1.0, abs=1e-9)
    mirror = g.copy()
    mirror[..., 2] *= -1
    m = motion_fidelity(mirror, g, f)
    assert m.depth_gain == pytest.approx(-1.0, abs=1e-9)
    assert m.depth_sign_agreement == pytest.approx(0.0)
    assert m.fidelity < h.fidelity < full.fidelity
