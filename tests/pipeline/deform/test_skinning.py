import math

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.conventions.rotations import quat_normalize, quat_to_matrix, so3_exp
from pipeline.deform import (
    DeformationNetwork,
    DeformError,
    DeformNetConfig,
    GraphConfig,
    NodeTransforms,
    build_deformation_graph,
    dqs,
    effective_strain,
    hybrid,
    lbs,
    skin,
)
from pipeline.structures import DeformationGraph, TriMesh

MODES = ("lbs", "dqs", "hybrid")


def _mesh(dtype=torch.float64) -> TriMesh:
    m = trimesh.creation.icosphere(subdivisions=2, radius=0.5)
    v = torch.tensor(m.vertices, dtype=dtype) * torch.tensor([1.0, 1.4, 0.8], dtype=dtype)
    return TriMesh(v, torch.tensor(m.faces))


def _graph(mesh, n=20, k=4) -> DeformationGraph:
    return build_deformation_graph(mesh, GraphConfig(n_nodes=n, k=k, metric="euclidean"))


def _random_tf(P, frames=(), *, seed=0, dtype=torch.float64, angle=1.5) -> NodeTransforms:
    g = torch.Generator().manual_seed(seed)
    shape = (*frames, P)
    axis = torch.nn.functional.normalize(torch.randn(*shape, 3, generator=g, dtype=dtype), dim=-1)
    theta = angle * torch.rand(*shape, 1, generator=g, dtype=dtype)
    q = torch.cat([torch.cos(theta / 2), axis * torch.sin(theta / 2)], -1)
    q = q * torch.where(torch.rand(*shape, 1, generator=g) < 0.5, -1.0, 1.0).to(dtype)  # q ~ -q
    a = 0.2 * torch.randn(*shape, 3, 3, generator=g, dtype=dtype)
    S = torch.eye(3, dtype=dtype) + 0.5 * (a + a.transpose(-1, -2))
    t = 0.3 * torch.randn(*shape, 3, generator=g, dtype=dtype)
    eta = torch.rand(*shape, generator=g, dtype=dtype)
    return NodeTransforms(q, S, t, eta)


# ------------------------------------------------------------------ reference twins


def _hamilton(a, b):
    a0, a1, a2, a3 = a.unbind(-1)
    b0, b1, b2, b3 = b.unbind(-1)
    return torch.stack(
        [
            a0 * b0 - a1 * b1 - a2 * b2 - a3 * b3,
            a0 * b1 + a1 * b0 + a2 * b3 - a3 * b2,
            a0 * b2 - a1 * b3 + a2 * b0 + a3 * b1,
            a0 * b3 + a1 * b2 - a2 * b1 + a3 * b0,
        ],
        -1,
    )


def _lbs_ref(v, graph, tf, S=None):
    """Σ_k w_k (R_k S_k (v - p_k) + p_k + t_k), one neighbour slot at a time."""
    S = tf.S if S is None else S
    R = quat_to_matrix(tf.quat_wxyz)
    p = graph.node_positions.to(v)
    out = torch.zeros(*tf.frame_shape, v.shape[0], 3, dtype=v.dtype)
    for k in range(graph.k):
        n = graph.neighbors[:, k]
        local = (v - p[n])[..., None]
        moved = (R[..., n, :, :] @ S[..., n, :, :] @ local)[..., 0] + p[n] + tf.t[..., n, :]
        out = out + graph.weights[:, k, None].to(v) * moved
    return out


def _dqs_ref(v, graph, tf):
    """Kavan et al.: blend (real, dual) with signs aligned to the heaviest node, normalise,
    translation 2 (c0 ce - ce0 c + c x ce)."""
    p = graph.node_positions.to(v)
    R = quat_to_matrix(tf.quat_wxyz)
    q = quat_normalize(tf.quat_wxyz)
    trans = p + tf.t - (R @ p[..., None])[..., 0]
    dual = 0.5 * _hamilton(torch.cat([torch.zeros_like(trans[..., :1]), trans], -1), q)
    w = graph.weights.to(v)
    pivot = q[..., graph.neighbors[torch.arange(len(v)), w.argmax(1)], :]
    br = torch.zeros(*tf.frame_shape, len(v), 4, dtype=v.dtype)
    bd = torch.zeros_like(br)
    for k in range(graph.k):
        n = graph.neighbors[:, k]
        sign = torch.where((q[..., n, :] * pivot).sum(-1, keepdim=True) < 0, -1.0, 1.0)
        br = br + w[:, k, None] * sign * q[..., n, :]
        bd = bd + w[:, k, None] * sign * dual[..., n, :]
    norm = br.norm(dim=-1, keepdim=True)
    c, ce = br / norm, bd / norm
    t = 2.0 * (
        c[..., :1] * ce[..., 1:]
        - ce[..., :1] * c[..., 1:]
        + torch.cross(c[..., 1:], ce[..., 1:], -1)
    )
    return (quat_to_matrix(c) @ v[..., None])[..., 0] + t


def _hybrid_ref(v, graph, tf):
    eta_v = (graph.weights.to(v) * tf.eta[..., graph.neighbors]).sum(-1)[..., None]
    eye = torch.eye(3, dtype=v.dtype)
    S_bar = (1 - tf.eta[..., None, None]) * tf.S + tf.eta[..., None, None] * eye
    return (1 - eta_v) * _lbs_ref(v, graph, tf, S_bar) + eta_v * _dqs_ref(v, graph, tf)


def _leaf_tf(tf):
    return NodeTransforms(
        *(x.detach().clone().requires_grad_(True) for x in (tf.quat_wxyz, tf.S, tf.t, tf.eta))
    )


@pytest.mark.parametrize(
    "fast, ref",
    [(lbs, _lbs_ref), (dqs, _dqs_ref), (hybrid, _hybrid_ref)],
    ids=["lbs", "dqs", "hybrid"],
)
def test_skinning_matches_reference_values_and_gradients(fast, ref):
    mesh = _mesh()
    graph = _graph(mesh)
    tf = _random_tf(graph.n_nodes, (3,), seed=1)
    weights = torch.randn(3, mesh.n_verts, 3, dtype=torch.float64)
    grads = []
    outs = []
    for fn in (fast, ref):
        leaf = _leaf_tf(tf)
        out = fn(mesh.verts, graph, leaf)
        (out * weights).sum().backward()
        outs.append(out.detach())
        grads.append([x.grad for x in (leaf.quat_wxyz, leaf.S, leaf.t, leaf.eta)])
    torch.testing.assert_close(outs[0], outs[1], atol=1e-12, rtol=1e-10)
    for g_fast, g_ref, name in zip(grads[0], grads[1], ("quat", "S", "t", "eta")):
        if g_ref is None:
            assert g_fast is None or torch.count_nonzero(g_fast) == 0, name
        else:
            torch.testing.assert_close(g_fast, g_ref, atol=1e-10, rtol=1e-8, msg=name)


# --------------------------------------------------------------------- properties


@pytest.mark.parametrize("mode", MODES)
def test_identity_transforms_leave_the_mesh_unchanged(mode):
    mesh = _mesh(torch.float32)
    graph = _graph(mesh)
    out = skin(mesh.verts, graph, NodeTransforms.identity(graph.n_nodes, (2,)), mode)
    assert out.verts.shape == (2, mesh.n_verts, 3)
    torch.testing.assert_close(out.verts, mesh.verts.expand(2, -1, -1), atol=1e-6, rtol=0)
    assert torch.count_nonzero(out.rot_log) == 0
    torch.testing.assert_close(out.strain, torch.eye(3).expand(2, mesh.n_verts, 3, 3))


@pytest.mark.parametrize("mode", MODES)
def test_network_at_init_leaves_the_mesh_unchanged(mode):
    mesh = _mesh(torch.float32)
    graph = _graph(mesh)
    net = DeformationNetwork(DeformNetConfig(width=32, depth=3, skips=(2,)))
    tf = net(graph.node_positions, torch.linspace(0, 1, 4))
    out = skin(mesh.verts, graph, tf, mode)
    torch.testing.assert_close(out.verts, mesh.verts.expand(4, -1, -1), atol=1e-6, rtol=0)
    torch.testing.assert_close(out.rotation_matrices(), torch.eye(3).expand(4, mesh.n_verts, 3, 3))


def _random_rigid(seed):
    g = torch.Generator().manual_seed(seed)
    omega = math.pi * (2 * torch.rand(3, generator=g, dtype=torch.float64) - 1)
    return so3_exp(omega), torch.randn(3, generator=g, dtype=torch.float64)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1))
def test_dqs_of_one_rigid_motion_is_exact(seed):
    """Every node carries the same world motion x -> R x + T (some quaternions negated):
    DQS reproduces it exactly; so does LBS (the blended map is the same affine map)."""
    mesh = _mesh()
    graph = _graph(mesh, n=12, k=4)
    R, T = _random_rigid(seed)
    P = graph.n_nodes
    tf = NodeTransforms.from_world_rigid(R.expand(P, 3, 3), T.expand(P, 3), graph.node_positions)
    flip = torch.where(torch.arange(P) % 3 == 0, -1.0, 1.0).to(torch.float64)[:, None]
    tf = NodeTransforms(tf.quat_wxyz * flip, tf.S, tf.t, tf.eta)
    want = mesh.verts @ R.T + T
    for mode in MODES:
        torch.testing.assert_close(
            skin(mesh.verts, graph, tf, mode).verts, want, atol=1e-12, rtol=0
        )


def test_dqs_single_node_and_k1_graph_is_exact():
    """K = 1: each vertex follows one node rigidly (and DQS equals that rigid map)."""
    mesh = _mesh()
    graph = _graph(mesh, n=6, k=1)
    tf = _random_tf(graph.n_nodes, seed=3).with_eta(1.0)
    R = quat_to_matrix(tf.quat_wxyz)
    p = graph.node_positions
    n = graph.neighbors[:, 0]
    want = (R[n] @ (mesh.verts - p[n])[..., None])[..., 0] + p[n] + tf.t[n]
    torch.testing.assert_close(dqs(mesh.verts, graph, tf), want, atol=1e-12, rtol=0)


def test_dqs_does_not_depend_on_quaternion_signs():
    mesh = _mesh()
    graph = _graph(mesh)
    tf = _random_tf(graph.n_nodes, seed=4)
    neg = NodeTransforms(-tf.quat_wxyz, tf.S, tf.t, tf.eta)
    torch.testing.assert_close(dqs(mesh.verts, graph, tf), dqs(mesh.verts, graph, neg))


def test_hybrid_interpolates_lbs_and_dqs():
    mesh = _mesh()
    graph = _graph(mesh)
    tf = _random_tf(graph.n_nodes, (2,), seed=5)
    for eta, mode in ((0.0, "lbs"), (1.0, "dqs")):
        a = skin(mesh.verts, graph, tf.with_eta(eta), "hybrid")
        b = skin(mesh.verts, graph, tf, mode)  # lbs/dqs ignore η
        for name in ("verts", "rot_log", "strain", "eta"):
            torch.testing.assert_close(getattr(a, name), getattr(b, name), msg=f"{mode} {name}")
    torch.testing.assert_close(
        hybrid(mesh.verts, graph, tf.with_eta(0.0)), lbs(mesh.verts, graph, tf)
    )
    # in between: the exact convex combination with η_v
    half = skin(mesh.verts, graph, tf.with_eta(0.5), "hybrid").verts
    S_bar = effective_strain(tf.with_eta(0.5))
    want = 0.5 * lbs(mesh.verts, graph, tf, strain=S_bar) + 0.5 * dqs(mesh.verts, graph, tf)
    torch.testing.assert_close(half, want)


def test_vertex_rotation_and_strain_are_weighted_blends():
    mesh = _mesh()
    graph = _graph(mesh)
    tf = _random_tf(graph.n_nodes, seed=6, angle=2.5)
    out = skin(mesh.verts, graph, tf, "hybrid")
    from pipeline.conventions.rotations import quat_log

    logs = quat_log(tf.quat_wxyz)
    want_log = (graph.weights[..., None] * logs[graph.neighbors]).sum(1)
    torch.testing.assert_close(out.rot_log, want_log)
    S_bar = effective_strain(tf)
    torch.testing.assert_close(
        out.strain, (graph.weights[..., None, None] * S_bar[graph.neighbors]).sum(1)
    )


def test_frames_are_independent():
    mesh = _mesh()
    graph = _graph(mesh)
    tf = _random_tf(graph.n_nodes, (3,), seed=7)
    batched = skin(mesh.verts, graph, tf, "hybrid")
    for i in range(3):
        one = NodeTransforms(tf.quat_wxyz[i], tf.S[i], tf.t[i], tf.eta[i])
        single = skin(mesh.verts, graph, one, "hybrid")
        torch.testing.assert_close(batched.verts[i], single.verts)
        torch.testing.assert_close(batched.strain[i], single.strain)


def test_skinning_validates_inputs():
    mesh = _mesh()
    graph = _graph(mesh)
    tf = _random_tf(graph.n_nodes)
    with pytest.raises(DeformError, match="mode"):
        skin(mesh.verts, graph, tf, "spline")  # type: ignore[arg-type]
    with pytest.raises(DeformError, match="nodes"):
        lbs(mesh.verts, graph, _random_tf(graph.n_nodes + 1))
    with pytest.raises(DeformError, match="vertices"):
        dqs(mesh.verts[:-1], graph, tf)
    with pytest.raises(DeformError, match="shape"):
        NodeTransforms(tf.quat_wxyz, tf.S, tf.t[:-1], tf.eta)


# --------------------------------------------------------------------- candy wrapper


def _twist_setup():
    from pipeline.synthetic import get_scene

    scene = get_scene("twist")
    v = scene.rest_mesh.verts.double()
    y = v[:, 1]
    y_mid = y[y.abs().argmin()]
    ring = torch.nonzero((y - y_mid).abs() < 1e-6).flatten()
    ring = ring[torch.atan2(v[ring, 2], v[ring, 0]).argsort()]
    return scene, v, ring


def _xz_area(pts):
    x, z = pts[:, 0], pts[:, 2]
    return 0.5 * abs(float((x * torch.roll(z, -1) - torch.roll(x, -1) * z).sum()))


def _known_motion(scene, graph, tau):
    R, t = scene.transform_at(graph.node_positions.float(), tau)
    return NodeTransforms.from_world_rigid(R.double(), t.double(), graph.node_positions.double())


def test_candy_wrapper_two_bones():
    """The classic case: two nodes at the bar's ends, weights linear along the bar. At the
    full 180-degree twist LBS collapses the middle cross-section; DQS keeps it."""
    scene, v, ring = _twist_setup()
    ends = torch.tensor([scene.landmarks["bottom"], scene.landmarks["top"]])
    y = v[:, 1]
    u = ((y - y.min()) / (y.max() - y.min())).clamp(0, 1)
    graph = DeformationGraph(
        node_positions=v[ends],
        node_vertex=ends,
        neighbors=torch.tensor([[0, 1]]).expand(len(v), 2).clone(),
        weights=torch.stack([1 - u, u], 1),
    )
    tf = _known_motion(scene, graph, 1.0)
    rest = _xz_area(v[ring])
    assert _xz_area(scene.verts_at(1.0).double()[ring]) == pytest.approx(rest, rel=1e-5)
    ratio = {m: _xz_area(skin(v, graph, tf, m).verts[ring]) / rest for m in MODES}
    for eta in (0.5, 0.9, 0.95, 1.0):
        out = skin(v, graph, tf.with_eta(eta), "hybrid").verts[ring]
        ratio[f"hybrid(eta={eta})"] = _xz_area(out) / rest
    print({k: round(r, 3) for k, r in ratio.items()})
    assert ratio["lbs"] < 0.2  # collapsed
    assert abs(ratio["dqs"] - 1) < 0.1
    assert abs(ratio["hybrid(eta=1.0)"] - 1) < 0.1
    assert abs(ratio["hybrid(eta=0.95)"] - 1) < 0.1
    # the hybrid moves monotonically from the LBS collapse to the DQS answer as η grows
    seq = [ratio["lbs"]] + [ratio[f"hybrid(eta={e})"] for e in (0.5, 0.9, 0.95, 1.0)]
    assert all(a < b for a, b in zip(seq, seq[1:]))


def _axis_moment(pts):
    """Mean squared distance from the twist axis (Y): the cross-section's size."""
    return float((pts[:, 0] ** 2 + pts[:, 2] ** 2).mean())


def test_candy_wrapper_with_few_geodesic_nodes():
    """3-8 farthest-point nodes (geodesic graph), node transforms from the known motion.

    DQS and hybrid (η = 1) keep every mid-section vertex at its distance from the twist axis
    (the section's size, to 1e-6) and the section's area within 10 % (the area can still
    change because ring vertices with different node weights turn by different angles,
    which distorts the outline without shrinking it); LBS shrinks the section, by over
    20 % on average."""
    scene, v, ring = _twist_setup()
    mesh = scene.rest_mesh
    rest = _xz_area(v[ring])
    rest_moment = _axis_moment(v[ring])
    lbs_ratios = []
    for seed in range(3):
        for n in (3, 4, 5, 6, 8):
            graph = build_deformation_graph(
                mesh, GraphConfig(n_nodes=n, k=min(4, n - 1), metric="dijkstra", seed=seed)
            )
            tf = _known_motion(scene, graph, 1.0)
            out = {m: skin(v, graph, tf, m).verts[ring] for m in MODES}
            out["hybrid"] = skin(v, graph, tf.with_eta(1.0), "hybrid").verts[ring]
            for m in ("dqs", "hybrid"):
                assert _axis_moment(out[m]) / rest_moment == pytest.approx(1.0, abs=1e-6)
                assert abs(_xz_area(out[m]) / rest - 1) < 0.1, (seed, n, m)
            lbs_ratios.append(_axis_moment(out["lbs"]) / rest_moment)
    print("lbs section-size ratios", np.round(lbs_ratios, 3), "mean", np.mean(lbs_ratios))
    assert np.mean(lbs_ratios) < 0.8
    assert max(lbs_ratios) < 0.99


@pytest.mark.gpu
def test_cuda_matches_cpu():
    """The same skinning on CUDA (graph on the CPU: it follows the transforms' device)."""
    mesh = _mesh(torch.float32)
    graph = _graph(mesh)
    tf = _random_tf(graph.n_nodes, (2,), seed=9, dtype=torch.float32)
    tf_cuda = NodeTransforms(*(x.cuda() for x in (tf.quat_wxyz, tf.S, tf.t, tf.eta)))
    for mode in MODES:
        a = skin(mesh.verts, graph, tf, mode)
        b = skin(mesh.verts.cuda(), graph, tf_cuda, mode)
        assert b.verts.is_cuda
        torch.testing.assert_close(b.verts.cpu(), a.verts, atol=1e-5, rtol=1e-5)
        torch.testing.assert_close(b.strain.cpu(), a.strain, atol=1e-5, rtol=1e-5)
