"""SuGaR binding: the vectorised conversion against a per-Gaussian loop (values and
gradients), plus properties (normal axis, rigid motion, in-plane rotation)."""

from __future__ import annotations

import math

import pytest
import torch
import trimesh

from pipeline.conventions.rotations import quat_to_matrix, so3_exp
from pipeline.geometry.binding import (
    bake_vertex_colors,
    bind_surface_gaussians,
    face_frames,
    surface_gaussians_to_gaussians,
)
from pipeline.structures import BINDING_BARYCENTRICS, SurfaceGaussians, TriMesh


def _mesh(sub=1, dtype=torch.float64):
    m = trimesh.creation.icosphere(subdivisions=sub, radius=0.5)
    v = torch.tensor(m.vertices, dtype=dtype)
    f = torch.tensor(m.faces, dtype=torch.int64)
    colors = (v - v.min(0).values) / (v.max(0).values - v.min(0).values)
    return TriMesh(v, f, colors)


def _random_sg(mesh, seed=0):
    g = torch.Generator().manual_seed(seed)
    sg = bind_surface_gaussians(mesh, opacity=0.7, thickness=2e-3)
    n = sg.n
    dt = mesh.verts.dtype
    return SurfaceGaussians(
        sg.face_index,
        sg.barycentrics,
        torch.rand(n, generator=g, dtype=dt) * 6 - 3,
        sg.log_scales + 0.3 * torch.randn(n, 2, generator=g, dtype=dt),
        torch.randn(n, generator=g, dtype=dt),
        torch.rand(n, 3, generator=g, dtype=dt),
        thickness=sg.thickness,
    )


def _naive(verts, faces, sg):
    """Per-Gaussian loop, written from the definition."""
    means, mats, scales = [], [], []
    for g in range(sg.n):
        i, j, k = (int(x) for x in faces[int(sg.face_index[g])])
        a, b, c = verts[i], verts[j], verts[k]
        w = sg.barycentrics[g]
        means.append(w[0] * a + w[1] * b + w[2] * c)
        n = torch.linalg.cross(b - a, c - a)
        n = n / torch.linalg.norm(n)
        e1 = (b - a) / torch.linalg.norm(b - a)
        e2 = torch.linalg.cross(n, e1)
        th = sg.inplane_angle[g]
        t1 = torch.cos(th) * e1 + torch.sin(th) * e2
        t2 = -torch.sin(th) * e1 + torch.cos(th) * e2
        mats.append(torch.stack([n, t1, t2], dim=1))
        s = torch.exp(sg.log_scales[g])
        scales.append(torch.stack([torch.tensor(sg.thickness, dtype=verts.dtype), s[0], s[1]]))
    return torch.stack(means), torch.stack(mats), torch.stack(scales)


def test_matches_the_loop_in_values_and_gradients():
    mesh = _mesh(0)
    sg = _random_sg(mesh)
    verts = mesh.verts.clone().requires_grad_(True)
    ang = sg.inplane_angle.clone().requires_grad_(True)
    ls = sg.log_scales.clone().requires_grad_(True)
    sg_t = SurfaceGaussians(
        sg.face_index, sg.barycentrics, ang, ls, sg.opacity_logit, sg.colors, sg.thickness
    )
    fast = surface_gaussians_to_gaussians(verts, mesh.faces, sg_t)
    m_ref, R_ref, s_ref = _naive(verts, mesh.faces, sg_t)
    R_fast = quat_to_matrix(fast.quats_wxyz)
    torch.testing.assert_close(fast.means, m_ref)
    torch.testing.assert_close(R_fast, R_ref)
    torch.testing.assert_close(fast.scales, s_ref)
    torch.testing.assert_close(fast.opacities, torch.sigmoid(sg.opacity_logit))
    w = torch.randn(4, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    f_fast = (
        fast.means.sin().sum() * w[0]
        + (R_fast * R_fast.cos()).sum() * w[1]
        + fast.scales.log().sum() * w[2]
    )
    f_ref = m_ref.sin().sum() * w[0] + (R_ref * R_ref.cos()).sum() * w[1] + s_ref.log().sum() * w[2]
    g_fast = torch.autograd.grad(f_fast, (verts, ang, ls))
    g_ref = torch.autograd.grad(f_ref, (verts, ang, ls))
    for a, b in zip(g_fast, g_ref):
        torch.testing.assert_close(a, b)


def test_gradcheck_through_the_quaternions():
    mesh = _mesh(0)
    sg = _random_sg(mesh, seed=2)

    def fn(v, ang):
        s = SurfaceGaussians(
            sg.face_index, sg.barycentrics, ang, sg.log_scales, sg.opacity_logit, sg.colors
        )
        g = surface_gaussians_to_gaussians(v, mesh.faces, s)
        return g.means, g.quats_wxyz

    assert torch.autograd.gradcheck(
        fn, (mesh.verts.clone().requires_grad_(), sg.inplane_angle.clone().requires_grad_())
    )


def test_first_axis_is_the_outward_normal_and_thickness_is_fixed():
    mesh = _mesh(2)
    sg = bind_surface_gaussians(mesh, thickness=1e-3)
    g = surface_gaussians_to_gaussians(mesh.verts, mesh.faces, sg)
    axis0 = quat_to_matrix(g.quats_wxyz)[:, :, 0]
    radial = g.means / g.means.norm(dim=-1, keepdim=True)
    assert float((axis0 * radial).sum(-1).min()) > 0.97
    assert torch.all(g.scales[:, 0] == 1e-3)
    assert sg.n == 6 * mesh.n_faces
    torch.testing.assert_close(
        sg.barycentrics[:6], torch.as_tensor(BINDING_BARYCENTRICS, dtype=torch.float64)
    )
    # The six in-plane scales tile the face: 0.5 * sqrt(area / 6).
    a, b, c = (mesh.verts[mesh.faces[0, i]] for i in range(3))
    area = 0.5 * torch.linalg.cross(b - a, c - a).norm()
    assert float(g.scales[0, 1]) == pytest.approx(0.5 * math.sqrt(float(area) / 6))


def test_rigid_motion_moves_gaussians_rigidly():
    mesh = _mesh(1)
    sg = _random_sg(mesh, seed=3)
    R = so3_exp(torch.tensor([0.3, -1.1, 0.4], dtype=torch.float64))
    t = torch.tensor([0.1, 0.2, -0.3], dtype=torch.float64)
    g0 = surface_gaussians_to_gaussians(mesh.verts, mesh.faces, sg)
    g1 = surface_gaussians_to_gaussians(mesh.verts @ R.T + t, mesh.faces, sg)
    torch.testing.assert_close(g1.means, g0.means @ R.T + t)
    torch.testing.assert_close(quat_to_matrix(g1.quats_wxyz), R @ quat_to_matrix(g0.quats_wxyz))
    torch.testing.assert_close(g1.scales, g0.scales)


def test_inplane_angle_rotates_about_the_normal():
    mesh = _mesh(0)
    sg = bind_surface_gaussians(mesh)
    n, e1, e2 = face_frames(mesh.verts, mesh.faces)
    torch.testing.assert_close(torch.linalg.cross(n, e1), e2)
    turned = SurfaceGaussians(
        sg.face_index,
        sg.barycentrics,
        torch.full((sg.n,), math.pi / 2, dtype=torch.float64),
        sg.log_scales,
        sg.opacity_logit,
        sg.colors,
    )
    M = quat_to_matrix(surface_gaussians_to_gaussians(mesh.verts, mesh.faces, turned).quats_wxyz)
    torch.testing.assert_close(M[:, :, 1], e2[sg.face_index])  # t1 = e2 at 90 degrees
    torch.testing.assert_close(M[:, :, 2], -e1[sg.face_index])


def test_colours_interpolate_and_bake_back():
    mesh = _mesh(1)
    flat = TriMesh(mesh.verts, mesh.faces, torch.full_like(mesh.verts, 0.25))
    sg = bind_surface_gaussians(flat)
    torch.testing.assert_close(sg.colors, torch.full_like(sg.colors, 0.25))
    baked = bake_vertex_colors(mesh.n_verts, mesh.faces, bind_surface_gaussians(mesh))
    # Baking the interpolated colours smooths them but keeps them close on a fine mesh.
    assert float((baked - mesh.vert_colors).abs().max()) < 0.2


def test_validation():
    mesh = _mesh(0)
    sg = bind_surface_gaussians(mesh)
    with pytest.raises(ValueError, match="face_index reaches face"):
        surface_gaussians_to_gaussians(mesh.verts, mesh.faces[:5], sg)
    with pytest.raises(ValueError, match="verts must be"):
        surface_gaussians_to_gaussians(mesh.verts[:, :2], mesh.faces, sg)
    with pytest.raises(ValueError, match="opacity"):
        bind_surface_gaussians(mesh, opacity=1.0)
