import math

import numpy as np
import pytest
import torch
import trimesh

from pipeline.conventions.rotations import (
    matrix_to_quat,
    quat_multiply,
    quat_normalize,
    quat_to_matrix,
    so3_exp,
)
from pipeline.deform import (
    DeformError,
    GraphConfig,
    NodeTransforms,
    SkinnedVertices,
    build_deformation_graph,
    deform_surface_gaussians,
    gaussian_centres,
    skin,
)
from pipeline.structures import BINDING_BARYCENTRICS, TriMesh

MODES = ("lbs", "dqs", "hybrid")


def _setup(dtype=torch.float64):
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    mesh = TriMesh(torch.tensor(m.vertices, dtype=dtype), torch.tensor(m.faces))
    graph = build_deformation_graph(mesh, GraphConfig(n_nodes=20, k=4, metric="euclidean"))
    F = mesh.n_faces
    face_index = torch.arange(F).repeat_interleave(6)
    bary = torch.tensor(BINDING_BARYCENTRICS, dtype=dtype).repeat(F, 1)
    g = torch.Generator().manual_seed(0)
    quats = quat_normalize(torch.randn(6 * F, 4, generator=g, dtype=dtype))
    scales = torch.rand(6 * F, 3, generator=g, dtype=dtype) * 0.05 + 1e-3
    return mesh, graph, face_index, bary, quats, scales


def _same_rotation(q1, q2, atol):
    # q and -q are the same rotation
    return torch.minimum((q1 - q2).abs().amax(-1), (q1 + q2).abs().amax(-1)).max() < atol


@pytest.mark.parametrize("mode", MODES)
def test_identity_leaves_every_gaussian_unchanged(mode):
    mesh, graph, fi, bary, quats, scales = _setup(torch.float32)
    out = skin(mesh.verts, graph, NodeTransforms.identity(graph.n_nodes, (2,)), mode)
    g = deform_surface_gaussians(out, mesh.faces, fi, bary, quats, scales)
    rest_centres = gaussian_centres(mesh.verts, mesh.faces, fi, bary)
    torch.testing.assert_close(g.means, rest_centres.expand(2, -1, -1), atol=1e-6, rtol=0)
    assert _same_rotation(g.quats_wxyz, quats.expand(2, -1, -1), 1e-6)
    torch.testing.assert_close(g.scales, scales.expand(2, -1, -1), atol=1e-7, rtol=1e-6)


def test_centres_are_barycentric_combinations():
    mesh, _, fi, bary, _, _ = _setup()
    c = gaussian_centres(mesh.verts, mesh.faces, fi, bary)
    v = mesh.verts[mesh.faces[fi]]  # [N, 3, 3]
    want = (bary[:, :, None] * v).sum(1)
    torch.testing.assert_close(c, want)


def test_a_rigid_motion_moves_and_turns_gaussians_rigidly():
    mesh, graph, fi, bary, quats, scales = _setup()
    R = so3_exp(torch.tensor([0.3, -1.1, 0.7], dtype=torch.float64))
    T = torch.tensor([0.1, 0.2, -0.3], dtype=torch.float64)
    P = graph.n_nodes
    tf = NodeTransforms.from_world_rigid(R.expand(P, 3, 3), T.expand(P, 3), graph.node_positions)
    for mode in MODES:
        g = deform_surface_gaussians(
            skin(mesh.verts, graph, tf, mode), mesh.faces, fi, bary, quats, scales
        )
        rest = gaussian_centres(mesh.verts, mesh.faces, fi, bary)
        torch.testing.assert_close(g.means, rest @ R.T + T)
        qR = matrix_to_quat(R).expand_as(quats)
        assert _same_rotation(g.quats_wxyz, quat_multiply(qR, quats), 1e-10)
        torch.testing.assert_close(g.scales, scales)


def _const_skinned(n_verts, strain, rot_log=None):
    V = n_verts
    S = strain.expand(V, 3, 3)
    return SkinnedVertices(
        verts=torch.zeros(V, 3, dtype=strain.dtype),
        rot_log=torch.zeros(V, 3, dtype=strain.dtype) if rot_log is None else rot_log.expand(V, 3),
        strain=S,
        eta=torch.zeros(V, dtype=strain.dtype),
    )


def test_scale_update_stretches_each_local_axis():
    """s'_k = ||ΔS R(q) e_k|| s_k: with ΔS = diag(a, b, c), an axis-aligned Gaussian gets
    (a, b, c) * s; turned 90 degrees about z, its first two axes swap stretch factors; along
    a diagonal, the stretch is the norm of ΔS applied to that direction."""
    faces = torch.tensor([[0, 1, 2]])
    fi = torch.zeros(3, dtype=torch.long)
    bary = torch.tensor([[1 / 3] * 3] * 3, dtype=torch.float64)
    c45 = math.cos(math.pi / 8)
    quats = torch.tensor(
        [
            [1.0, 0, 0, 0],
            [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)],
            [c45, 0, 0, math.sin(math.pi / 8)],
        ],
        dtype=torch.float64,
    )
    s = torch.tensor([[0.1, 0.2, 0.3]] * 3, dtype=torch.float64)
    dS = torch.diag(torch.tensor([2.0, 0.5, 1.5], dtype=torch.float64))
    g = deform_surface_gaussians(_const_skinned(3, dS), faces, fi, bary, quats, s)
    torch.testing.assert_close(g.scales[0], torch.tensor([0.2, 0.1, 0.45], dtype=torch.float64))
    torch.testing.assert_close(g.scales[1], torch.tensor([0.05, 0.4, 0.45], dtype=torch.float64))
    d = math.sqrt((4 + 0.25) / 2)  # ||diag(2, .5) (1, 1)/sqrt 2||
    torch.testing.assert_close(
        g.scales[2, :2], torch.tensor([0.1 * d, 0.2 * d], dtype=torch.float64)
    )
    # the strain does not turn the Gaussian: only R_v does
    assert _same_rotation(g.quats_wxyz, quats, 1e-12)


def test_rotation_is_the_barycentric_blend_of_vertex_logs():
    faces = torch.tensor([[0, 1, 2]])
    fi = torch.zeros(1, dtype=torch.long)
    bary = torch.tensor([[0.5, 0.25, 0.25]], dtype=torch.float64)
    logs = torch.tensor([[0.0, 0.0, 0.4], [0.0, 0.0, 0.8], [0.0, 0.0, 1.2]], dtype=torch.float64)
    sk = SkinnedVertices(
        verts=torch.zeros(3, 3, dtype=torch.float64),
        rot_log=logs,
        strain=torch.eye(3, dtype=torch.float64).expand(3, 3, 3),
        eta=torch.zeros(3, dtype=torch.float64),
    )
    q0 = torch.tensor([[1.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    g = deform_surface_gaussians(sk, faces, fi, bary, q0, torch.ones(1, 3, dtype=torch.float64))
    angle = 0.5 * 0.4 + 0.25 * 0.8 + 0.25 * 1.2  # 0.7 about z
    want = torch.tensor([[math.cos(angle / 2), 0, 0, math.sin(angle / 2)]], dtype=torch.float64)
    torch.testing.assert_close(g.quats_wxyz, want)
    torch.testing.assert_close(
        quat_to_matrix(g.quats_wxyz)[0], so3_exp(torch.tensor([0, 0, angle], dtype=torch.float64))
    )


def test_gaussians_validate_inputs():
    mesh, graph, fi, bary, quats, scales = _setup()
    out = skin(
        mesh.verts, graph, NodeTransforms.identity(graph.n_nodes, dtype=torch.float64), "lbs"
    )
    with pytest.raises(DeformError, match="rest_scales"):
        deform_surface_gaussians(out, mesh.faces, fi, bary, quats, scales[:-1])
    with pytest.raises(DeformError, match="face_index"):
        deform_surface_gaussians(out, mesh.faces, fi + mesh.n_faces, bary, quats, scales)
    with pytest.raises(DeformError, match="SkinnedVertices"):
        deform_surface_gaussians(mesh.verts, mesh.faces, fi, bary, quats, scales)  # type: ignore[arg-type]
    assert np.isfinite(out.verts.numpy()).all()


def _gaussians_ref(sk, faces, fi, bary, q0, s0):
    """Straightforward twin: explicit corner gathers, matrix products, exp of the log blend."""
    corners = faces[fi]  # [N, 3]
    pi = bary[..., None]
    means = (pi * sk.verts[..., corners, :]).sum(-2)
    omega = (pi * sk.rot_log[..., corners, :]).sum(-2)
    dS = (pi[..., None] * sk.strain[..., corners, :, :]).sum(-3)
    R_new = so3_exp(omega) @ quat_to_matrix(q0)
    scales = (dS @ quat_to_matrix(q0)).norm(dim=-2) * s0
    return means, R_new, scales


def test_matches_reference_values_and_gradients():
    mesh, graph, fi, bary, quats, scales = _setup()
    g = torch.Generator().manual_seed(3)
    T, V = 2, mesh.n_verts
    a = 0.1 * torch.randn(T, V, 3, 3, generator=g, dtype=torch.float64)
    leaves = [
        (mesh.verts + 0.05 * torch.randn(T, V, 3, generator=g, dtype=torch.float64)),
        0.8 * torch.randn(T, V, 3, generator=g, dtype=torch.float64),
        torch.eye(3, dtype=torch.float64) + a + a.transpose(-1, -2),
    ]
    cm = torch.randn(T, len(fi), 3, generator=g, dtype=torch.float64)
    cr = torch.randn(T, len(fi), 3, 3, generator=g, dtype=torch.float64)
    cs = torch.randn(T, len(fi), 3, generator=g, dtype=torch.float64)
    results = []
    for impl in ("fast", "ref"):
        xs = [x.detach().clone().requires_grad_(True) for x in leaves]
        sk = SkinnedVertices(xs[0], xs[1], xs[2], torch.zeros(T, V, dtype=torch.float64))
        if impl == "fast":
            d = deform_surface_gaussians(sk, mesh.faces, fi, bary, quats, scales)
            means, R_new, sc = d.means, quat_to_matrix(d.quats_wxyz), d.scales
        else:
            means, R_new, sc = _gaussians_ref(sk, mesh.faces, fi, bary, quats, scales)
        ((means * cm).sum() + (R_new * cr).sum() + (sc * cs).sum()).backward()
        results.append(([means, R_new, sc], [x.grad for x in xs]))
    for a_, b_ in zip(results[0][0], results[1][0]):
        torch.testing.assert_close(a_, b_, rtol=1e-10, atol=1e-12)
    for a_, b_ in zip(results[0][1], results[1][1]):
        torch.testing.assert_close(a_, b_, rtol=1e-8, atol=1e-10)
