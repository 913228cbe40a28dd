import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.conventions.rotations import so3_exp
from pipeline.deform import GraphConfig, NodeTransforms, build_deformation_graph, skin
from pipeline.losses import LossError, arap_energy, arap_energy_dense, arap_weights


def _sphere(sub=2, dtype=torch.float64):
    m = trimesh.creation.icosphere(subdivisions=sub, radius=0.5)
    v = torch.tensor(m.vertices, dtype=dtype) * torch.tensor([1.0, 1.3, 0.8], dtype=dtype)
    return v, torch.tensor(m.faces)


def _dense_weights(w, n):
    W = torch.zeros(n, n, dtype=w.weights.dtype)
    W[w.edges[:, 0], w.edges[:, 1]] = w.weights
    W[w.edges[:, 1], w.edges[:, 0]] = w.weights
    return W


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_rigid_motion_has_zero_energy(seed):
    v, f = _sphere(1)
    w = arap_weights(v, f)
    g = torch.Generator().manual_seed(seed)
    R = so3_exp(3.0 * (2 * torch.rand(2, 3, generator=g, dtype=torch.float64) - 1))  # [T=2]
    T = torch.randn(2, 3, generator=g, dtype=torch.float64)
    moved = torch.einsum("tij,vj->tvi", R, v) + T[:, None]
    rot = R[:, None].expand(2, len(v), 3, 3)
    e = arap_energy(w, moved, rot)
    assert e.shape == (2,)
    assert float(e.abs().max()) < 1e-20


def test_rigid_motion_through_skinning_has_zero_energy():
    v, f = _sphere(2)
    from pipeline.structures import TriMesh

    mesh = TriMesh(v, f)
    graph = build_deformation_graph(mesh, GraphConfig(n_nodes=30, metric="dijkstra"))
    R = so3_exp(torch.tensor([0.4, 1.2, -0.3], dtype=torch.float64))
    P = graph.n_nodes
    tf = NodeTransforms.from_world_rigid(
        R.expand(P, 3, 3), torch.ones(P, 3, dtype=torch.float64), graph.node_positions
    )
    w = arap_weights(v, f)
    for mode in ("lbs", "dqs", "hybrid"):
        out = skin(v, graph, tf, mode)
        assert float(arap_energy(w, out.verts, out.rotation_matrices())) < 1e-20


@pytest.mark.parametrize("mode", ["clamped", "intrinsic_delaunay"])
def test_sparse_energy_equals_dense_reference_values_and_gradients(mode):
    v, f = _sphere(1)
    rng = torch.Generator().manual_seed(1)
    v = v + 0.03 * torch.randn(v.shape, generator=rng, dtype=torch.float64)  # obtuse corners
    w = arap_weights(v, f, mode=mode)
    W = _dense_weights(w, len(v))
    moved = (
        v + 0.05 * torch.randn(3, *v.shape, generator=rng, dtype=torch.float64)
    ).requires_grad_()
    omega = (0.3 * torch.randn(3, len(v), 3, generator=rng, dtype=torch.float64)).requires_grad_()
    e_fast = arap_energy(w, moved, so3_exp(omega))
    (e_fast * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)).sum().backward()
    g_fast = (moved.grad.clone(), omega.grad.clone())
    moved.grad = None
    omega.grad = None
    e_ref = arap_energy_dense(v, moved, so3_exp(omega), W)
    (e_ref * torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)).sum().backward()
    torch.testing.assert_close(e_fast, e_ref, rtol=1e-10, atol=1e-14)
    torch.testing.assert_close(g_fast[0], moved.grad, rtol=1e-8, atol=1e-12)
    torch.testing.assert_close(g_fast[1], omega.grad, rtol=1e-8, atol=1e-12)
    assert float(e_fast.detach().min()) > 0


def test_dense_reference_is_the_papers_per_vertex_sum():
    """Σ_v Σ_{n in one-ring(v)} ω ||(ṽ - ṽ_n) - R_v (v - v_n)||², looped, over the same
    normaliser, equals the vectorised dense reference."""
    v, f = _sphere(0)
    w = arap_weights(v, f)
    W = _dense_weights(w, len(v))
    g = torch.Generator().manual_seed(2)
    moved = v + 0.1 * torch.randn(v.shape, generator=g, dtype=torch.float64)
    R = so3_exp(0.5 * torch.randn(len(v), 3, generator=g, dtype=torch.float64))
    ring = trimesh.Trimesh(v.numpy(), f.numpy(), process=False).vertex_neighbors
    num = 0.0
    for i in range(len(v)):
        for n in ring[i]:
            r = (moved[i] - moved[n]) - R[i] @ (v[i] - v[n])
            num += float(W[i, n]) * float(r @ r)
    assert float(arap_energy_dense(v, moved, R, W)) == pytest.approx(num / float(w.normaliser))


@pytest.mark.parametrize("s", [0.1, -0.2])
def test_uniform_scaling_gives_s_squared(s):
    v, f = _sphere(2)
    w = arap_weights(v, f)
    eye = torch.eye(3, dtype=torch.float64).expand(len(v), 3, 3)
    assert float(arap_energy(w, (1 + s) * v, eye)) == pytest.approx(s * s, rel=1e-12)


def test_energy_does_not_depend_on_mesh_resolution():
    stretch = torch.diag(torch.tensor([1.15, 1.0, 0.95], dtype=torch.float64))
    e = {}
    for sub in (2, 3, 4):
        v, f = _sphere(sub)
        w = arap_weights(v, f)
        eye = torch.eye(3, dtype=torch.float64).expand(len(v), 3, 3)
        e[sub] = float(arap_energy(w, v @ stretch.T, eye))
    assert e[2] == pytest.approx(e[4], rel=0.05) and e[3] == pytest.approx(e[4], rel=0.02)
    # and not on the object's size
    v, f = _sphere(3)
    w2 = arap_weights(3 * v, f)
    eye = torch.eye(3, dtype=torch.float64).expand(len(v), 3, 3)
    assert float(arap_energy(w2, 3 * v @ stretch.T, eye)) == pytest.approx(e[3], rel=1e-10)


def test_float32_on_device_of_input():
    v, f = _sphere(2, torch.float32)
    w = arap_weights(v, f)
    assert w.weights.dtype == torch.float32
    e = arap_energy(w, v * 1.1, torch.eye(3).expand(len(v), 3, 3))
    assert e.dtype == torch.float32 and float(e) == pytest.approx(0.01, rel=1e-4)


def test_arap_validation():
    v, f = _sphere(1)
    w = arap_weights(v, f)
    eye = torch.eye(3, dtype=torch.float64).expand(len(v), 3, 3)
    with pytest.raises(LossError, match="verts"):
        arap_energy(w, v[:-1], eye[:-1])
    with pytest.raises(LossError, match="rotations"):
        arap_energy(w, v, eye[:, :2])
    with pytest.raises(LossError, match="rest_verts"):
        arap_weights(v[:, :2], f)
    with pytest.raises(LossError, match="positive cotangent"):
        arap_weights(torch.zeros(3, 3), torch.tensor([[0, 1, 2]]))
    assert np.isfinite(w.weights.numpy()).all()
