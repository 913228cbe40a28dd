import logging

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pipeline.deform import (
    DeformError,
    GraphConfig,
    build_deformation_graph,
    load_graph,
    save_graph,
    sumner_weights,
)
from pipeline.structures import TriMesh


def _sphere(sub=3, dtype=torch.float32) -> TriMesh:
    m = trimesh.creation.icosphere(subdivisions=sub, radius=0.5)
    return TriMesh(torch.tensor(m.vertices, dtype=dtype), torch.tensor(m.faces))


# --------------------------------------------------------------------------- weights


def test_sumner_weights_analytic():
    d = np.array([[0.0, 1.0, 2.0, 3.0, 4.0]])
    w_hat = (1 - np.array([0, 1, 2, 3]) / 4.0) ** 2  # 1, 9/16, 1/4, 1/16
    np.testing.assert_allclose(sumner_weights(d)[0], w_hat / w_hat.sum())


def test_sumner_weights_degenerate_cases():
    # all K neighbours as far as the (K+1)-th: every ŵ is 0 -> uniform
    np.testing.assert_allclose(sumner_weights(np.full((1, 5), 0.3)), np.full((1, 4), 0.25))
    # coincident points: d_max = 0 -> ratio 0 -> uniform
    np.testing.assert_allclose(sumner_weights(np.zeros((1, 5))), np.full((1, 4), 0.25))
    # a vertex that is a node: it gets the largest weight, the rest stay positive
    w = sumner_weights(np.array([[0.0, 0.1, 0.1, 0.15, 0.2]]))[0]
    assert w.argmax() == 0 and (w > 0).all() and w.sum() == pytest.approx(1.0)


@settings(max_examples=60, deadline=None)
@given(arrays(np.float64, (6, 5), elements=st.floats(0.0, 10.0)))
def test_sumner_weights_properties(d):
    d = np.sort(d, axis=1)
    w = sumner_weights(d)
    assert (w >= 0).all()
    np.testing.assert_allclose(w.sum(1), 1.0, atol=1e-12)
    assert (np.diff(w, axis=1) <= 1e-12).all()  # nearer nodes never weigh less


def test_sumner_weights_validate():
    with pytest.raises(DeformError, match="shape"):
        sumner_weights(np.zeros((3, 1)))
    with pytest.raises(DeformError, match="finite"):
        sumner_weights(np.array([[0.0, np.inf]]))


# ---------------------------------------------------------------------------- graphs


@pytest.mark.parametrize("metric", ["heat", "dijkstra", "euclidean"])
def test_build_graph_structure(metric):
    mesh = _sphere(3)
    cfg = GraphConfig(n_nodes=100, k=4, metric=metric, seed=2)
    g = build_deformation_graph(mesh, cfg)
    assert g.n_nodes == 100 and g.k == 4
    assert g.neighbors.shape == (mesh.n_verts, 4) and g.weights.dtype == torch.float32
    assert len(torch.unique(g.node_vertex)) == 100
    assert torch.equal(g.node_positions, mesh.verts[g.node_vertex])
    # each node's own vertex has that node as its nearest neighbour, with the most weight
    assert torch.equal(g.neighbors[g.node_vertex, 0], torch.arange(100))
    assert (g.weights[g.node_vertex].argmax(1) == 0).all()
    assert g.metric == {"heat": "geodesic:heat", "dijkstra": "geodesic:dijkstra"}.get(
        metric, "euclidean"
    )
    torch.testing.assert_close(g.weights.sum(1), torch.ones(mesh.n_verts))
    # deterministic
    g2 = build_deformation_graph(mesh, cfg)
    assert torch.equal(g.neighbors, g2.neighbors) and torch.equal(g.weights, g2.weights)


def test_graph_weights_use_the_chosen_metric():
    """Weights are Sumner weights of the same metric that picked the neighbours."""
    from pipeline.geometry.geodesic import heat_distances

    mesh = _sphere(2, dtype=torch.float64)
    g = build_deformation_graph(mesh, GraphConfig(n_nodes=30, k=3, metric="heat"))
    v, f = mesh.verts.numpy(), mesh.faces.numpy()
    full = heat_distances(v, f, g.node_vertex.numpy()).T  # [V, P]
    d = np.sort(full, axis=1)[:, :4]
    np.testing.assert_allclose(g.weights.numpy(), sumner_weights(d), atol=1e-12)


def test_graph_clamps_node_count_with_a_warning(caplog):
    mesh = _sphere(0)  # 12 vertices
    with caplog.at_level(logging.WARNING):
        g = build_deformation_graph(mesh, GraphConfig(n_nodes=1024, k=4))
    assert g.n_nodes == 12
    assert "asked for 1024 samples of 12 points" in caplog.text


def test_graph_validation():
    with pytest.raises(DeformError, match="TriMesh"):
        build_deformation_graph("mesh")  # type: ignore[arg-type]
    with pytest.raises(DeformError, match="metric"):
        GraphConfig(metric="manhattan")  # type: ignore[arg-type]
    with pytest.raises(DeformError, match="k must"):
        GraphConfig(k=0)
    tiny = TriMesh(torch.eye(3), torch.tensor([[0, 1, 2]]))
    with pytest.raises(DeformError, match="at least k \\+ 1"):
        build_deformation_graph(tiny, GraphConfig(k=4))


def test_save_load_round_trip_and_stale_cache(tmp_path):
    mesh = _sphere(2)
    cfg = GraphConfig(n_nodes=40, metric="dijkstra")
    g = build_deformation_graph(mesh, cfg)
    path = save_graph(tmp_path / "dynamic" / "graph.npz", g, config=cfg, mesh=mesh)
    assert sorted(p.name for p in path.parent.iterdir()) == ["graph.npz"]  # no temp left
    back = load_graph(path, mesh=mesh, config=cfg)
    for name in ("node_positions", "node_vertex", "neighbors", "weights"):
        assert torch.equal(getattr(back, name), getattr(g, name))
    assert back.metric == g.metric
    other = mesh.with_verts(mesh.verts * 1.01)
    with pytest.raises(DeformError, match="another mesh"):
        load_graph(path, mesh=other)
    with pytest.raises(DeformError, match="config"):
        load_graph(path, config=GraphConfig(n_nodes=41, metric="dijkstra"))
    with pytest.raises(DeformError, match="no deformation graph"):
        load_graph(tmp_path / "missing.npz")
