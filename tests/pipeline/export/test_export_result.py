"""The in-memory result containers and the face-binding maths."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from dm4d_export_examples import synthetic_result, synthetic_stream, torus

from pipeline.conventions.rotations import quat_to_matrix
from pipeline.export import (
    AnimatedResult,
    ExportError,
    FrameStream,
    ResultFrame,
    ResultStatic,
    binding_positions,
    face_frames_wxyz,
    gaussians_at,
    linear_to_srgb,
    local_quats,
    rgb_to_sh0,
    sh0_to_rgb,
    srgb_to_linear,
    world_quats,
)


@pytest.fixture(scope="module")
def result() -> AnimatedResult:
    return synthetic_result(n_frames=4)


def _fields(r: AnimatedResult) -> dict:
    return {f.name: getattr(r, f.name) for f in dataclasses.fields(AnimatedResult)}


def test_synthetic_sizes_and_dtypes(result):
    assert (result.n_frames, result.n_verts, result.n_faces, result.n_gaussians) == (
        4,
        96,
        192,
        1152,
    )
    assert result.verts.dtype == np.float32 and result.faces.dtype == np.int64
    offsets, counts = result.static.gaussian_runs()
    assert (counts == 6).all() and np.array_equal(offsets, 6 * np.arange(192))


def test_torus_faces_point_outwards():
    v, f = torus(6, 9, major=0.34, minor=0.13)
    assert v.shape == (54, 3) and f.shape == (108, 3)
    tri = v[f]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    cen = tri.mean(1)
    ring = cen * [1, 0, 1]
    ring = 0.34 * ring / np.linalg.norm(ring, axis=1, keepdims=True)
    assert ((n * (cen - ring)).sum(1) > 0).all()
    # divergence theorem: volume = sum(c . n) / 6; the exact polyhedral value is
    # (rings x 60-degree wedges) of a 9-gon section: 6 sin(60 deg) * R * A_section
    vol = (cen * n).sum() / 6
    section = 4.5 * 0.13**2 * np.sin(2 * np.pi / 9)
    assert vol == pytest.approx(6 * np.sin(np.pi / 3) * 0.34 * section, rel=1e-9)


@pytest.mark.parametrize(
    "field,value,needle",
    [
        ("verts", np.zeros((4, 95, 3)), "AnimatedResult.verts must have shape (*, 96, 3)"),
        ("gs_sh0", np.zeros((5, 3)), "ResultStatic.gs_sh0 must have shape (1152, 3)"),
        ("fps", 0.0, "ResultStatic.fps must be a positive finite number"),
        ("faces", np.zeros((192, 3)), "ResultStatic.faces must be an integer array"),
        ("provenance", {"x": object()}, "provenance must be JSON-serialisable"),
        ("gs_opacities", np.full(1152, 1.5), "gs_opacities must lie in [0.0, 1.0]"),
    ],
)
def test_validation_names_the_field(result, field, value, needle):
    kw = _fields(result)
    kw[field] = value
    with pytest.raises(ExportError) as exc:
        AnimatedResult(**kw)
    assert needle in str(exc.value)


def test_rejects_nan_nonunit_quats_and_unsorted(result):
    kw = _fields(result)
    bad = kw["gs_positions"].copy()
    bad[2, 7, 1] = np.nan
    with pytest.raises(ExportError, match=r"gs_positions has NaN .* row 2"):
        AnimatedResult(**{**kw, "gs_positions": bad})
    q = kw["gs_quats_wxyz"].copy()
    q[1, 3] *= 1.01
    with pytest.raises(ExportError, match=r"gs_quats_wxyz must hold unit quaternions.*\(1, 3\)"):
        AnimatedResult(**{**kw, "gs_quats_wxyz": q})
    rev = {
        k: (
            v[::-1]
            if k.startswith("gs_") and k not in ("gs_positions", "gs_quats_wxyz", "gs_scales")
            else v
        )
        for k, v in kw.items()
    }
    with pytest.raises(ExportError, match="non-decreasing"):
        AnimatedResult(**rev)


def test_sorted_restores_face_order(result):
    kw = _fields(result)
    rng = np.random.default_rng(1)
    perm = rng.permutation(result.n_gaussians)
    shuffled = dict(kw)
    for k in ("gs_face_index", "gs_barycentrics", "gs_local_quat_wxyz", "gs_local_scales"):
        shuffled[k] = kw[k][perm]
    for k in ("gs_opacities", "gs_sh0"):
        shuffled[k] = kw[k][perm]
    for k in ("gs_positions", "gs_quats_wxyz", "gs_scales"):
        shuffled[k] = kw[k][:, perm]
    s = AnimatedResult.sorted(**shuffled)
    assert (np.diff(s.gs_face_index) >= 0).all()
    # same multiset of Gaussians per face: positions follow their binding after sorting
    rec = binding_positions(s.verts, s.faces, s.gs_face_index, s.gs_barycentrics)
    assert np.abs(rec - s.gs_positions).max() < 1e-6
    static, order = ResultStatic.sorted(
        **{k: shuffled[k] for k in (f.name for f in dataclasses.fields(ResultStatic))}
    )
    frame = ResultFrame(
        shuffled["verts"][0],
        shuffled["gs_positions"][0],
        shuffled["gs_quats_wxyz"][0],
        shuffled["gs_scales"][0],
    ).permuted(order)
    np.testing.assert_array_equal(frame.gs_positions, s.gs_positions[0])
    np.testing.assert_array_equal(static.gs_sh0, s.gs_sh0)


def test_from_frames_and_stream_counts(result):
    again = AnimatedResult.from_frames(result.static, result.frames())
    np.testing.assert_array_equal(again.gs_quats_wxyz, result.gs_quats_wxyz)
    short = FrameStream(result.static, list(result.frames())[:2], n_frames=4)
    with pytest.raises(ExportError, match="yielded 2 frames, expected 4"):
        list(short.checked())
    wrong = ResultFrame(
        result.verts[0][:10], result.gs_positions[0], result.gs_quats_wxyz[0], result.gs_scales[0]
    )
    with pytest.raises(ExportError, match=r"frame 0: verts must have shape \(96, 3\)"):
        list(FrameStream(result.static, [wrong]).checked())


def test_face_frames_are_the_geometry_binding_frame():
    """One face frame in the pipeline: columns (n, e1, e2) of geometry.binding.face_frames."""
    import torch

    from pipeline.geometry.binding import face_frames

    v, f = torus(5, 7)
    q = face_frames_wxyz(v, f)
    R = quat_to_matrix(torch.from_numpy(q)).numpy()
    np.testing.assert_allclose(
        R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12
    )
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    e1 = v[f[:, 1]] - v[f[:, 0]]
    n = np.cross(e1, v[f[:, 2]] - v[f[:, 0]])
    np.testing.assert_allclose(R[:, :, 0], n / np.linalg.norm(n, axis=1, keepdims=True), atol=1e-12)
    np.testing.assert_allclose(
        R[:, :, 1], e1 / np.linalg.norm(e1, axis=1, keepdims=True), atol=1e-12
    )
    gn, ge1, ge2 = face_frames(torch.from_numpy(v), torch.from_numpy(f))
    np.testing.assert_allclose(R, torch.stack([gn, ge1, ge2], -1).numpy(), atol=1e-12)
    # batched over frames = one call per frame
    vb = np.stack([v, 1.5 * v[:, [2, 0, 1]]])
    np.testing.assert_allclose(face_frames_wxyz(vb, f)[1], face_frames_wxyz(vb[1], f), atol=0)


def test_surface_binding_reproduces_the_refine_gaussians():
    """local quats/scales of SurfaceGaussians composed with the face frame give exactly
    geometry.binding.surface_gaussians_to_gaussians (the refine/dynamic renderer input)."""
    import torch

    from pipeline.export import surface_binding
    from pipeline.geometry.binding import bind_surface_gaussians, surface_gaussians_to_gaussians
    from pipeline.structures import SurfaceGaussians, TriMesh

    v, f = torus(6, 9)
    vt, ft = torch.from_numpy(v), torch.from_numpy(f)
    sg = bind_surface_gaussians(TriMesh(vt, ft))
    rng = np.random.default_rng(3)
    sg = SurfaceGaussians(
        sg.face_index, sg.barycentrics,
        torch.from_numpy(rng.uniform(-3.1, 3.1, sg.n)), sg.log_scales + 0.1 * torch.randn(sg.n, 2),
        sg.opacity_logit, sg.colors, thickness=2e-3,
    )  # fmt: skip
    g = surface_gaussians_to_gaussians(vt, ft, sg)
    lq, ls = surface_binding(sg)
    wq = world_quats(v, f, sg.face_index.numpy(), lq)
    dots = np.abs((wq * g.quats_wxyz.numpy()).sum(-1))
    assert dots.min() > 1 - 1e-6  # same rotation (up to the sign of q)
    np.testing.assert_allclose(ls, g.scales.numpy(), rtol=1e-6)
    back = local_quats(v, f, sg.face_index.numpy(), g.quats_wxyz.numpy())
    np.testing.assert_allclose(np.abs((back * lq).sum(-1)), 1.0, atol=1e-6)


def test_local_and_world_quats_are_inverse_and_rigid_invariant(result):
    v0 = result.verts[0].astype(np.float64)
    q0 = world_quats(v0, result.faces, result.gs_face_index, result.gs_local_quat_wxyz)
    np.testing.assert_allclose(q0, result.gs_quats_wxyz[0], atol=1e-6)
    loc = local_quats(v0, result.faces, result.gs_face_index, q0)
    np.testing.assert_allclose(loc, result.gs_local_quat_wxyz, atol=1e-6)
    # a rigid rotation of the mesh leaves local rotations unchanged
    a = 0.7
    Ry = np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])
    qr = np.array([np.cos(a / 2), 0, np.sin(a / 2), 0])
    import torch

    from pipeline.conventions.rotations import quat_multiply

    q_rot = quat_multiply(
        torch.from_numpy(np.broadcast_to(qr, q0.shape).copy()), torch.from_numpy(q0)
    ).numpy()
    loc2 = local_quats(v0 @ Ry.T, result.faces, result.gs_face_index, q_rot)
    np.testing.assert_allclose(loc2, result.gs_local_quat_wxyz, atol=1e-6)


def test_binding_positions_matches_loop_reference(result):
    fast = binding_positions(
        result.verts[1], result.faces, result.gs_face_index, result.gs_barycentrics
    )
    ref = np.zeros_like(fast)
    for g, (f, b) in enumerate(zip(result.gs_face_index, result.gs_barycentrics)):
        for k in range(3):
            ref[g] += float(b[k]) * result.verts[1][result.faces[f, k]].astype(np.float64)
    np.testing.assert_allclose(fast, ref, atol=1e-12)
    np.testing.assert_allclose(fast, result.gs_positions[1], atol=1e-6)


def test_colour_conversions_round_trip():
    c = np.linspace(0, 1, 101, dtype=np.float32)
    np.testing.assert_allclose(linear_to_srgb(srgb_to_linear(c)), c, atol=2e-6)
    assert srgb_to_linear(np.array([0.5]))[0] == pytest.approx(0.214041, abs=1e-5)
    np.testing.assert_allclose(sh0_to_rgb(rgb_to_sh0(c)), c, atol=1e-6)
    assert sh0_to_rgb(np.zeros(3))[0] == pytest.approx(0.5)


def test_gaussians_at_builds_renderer_input(result):
    g = gaussians_at(result, 2)
    assert g.n == result.n_gaussians
    np.testing.assert_array_equal(g.means.numpy(), result.gs_positions[2])
    np.testing.assert_allclose(g.colors.numpy(), np.clip(sh0_to_rgb(result.gs_sh0), 0, 1))


def test_stream_is_lazy():
    s = synthetic_stream(n_frames=3)
    assert not isinstance(s.frames, list)
    assert len(list(s.checked())) == 3


def test_bounds_matches_numpy_reduction():
    from pipeline.export.result import bounds

    a = np.random.default_rng(3).normal(size=(1000, 3)).astype(np.float32)
    np.testing.assert_array_equal(bounds(a), np.stack([a.min(0), a.max(0)]))
    assert bounds(np.zeros((0, 3))).shape == (2, 3)
