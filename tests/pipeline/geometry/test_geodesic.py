import numpy as np
import pytest
import scipy.sparse as sp
import trimesh
from scipy.sparse.csgraph import dijkstra
from skimage.measure import marching_cubes

from pipeline.geometry.geodesic import (
    DIJKSTRA_RINGS,
    augmented_edge_graph,
    component_labels,
    dijkstra_distances,
    euclidean_distances,
    heat_distances,
    nearest_sources,
)
from pipeline.geometry.sampling import farthest_point_sampling


def _mc_mesh(sdf, n=40, lo=-1.0, hi=1.0):
    """Marching-cubes mesh of an SDF: irregular triangles like a real reconstruction."""
    g = np.linspace(lo, hi, n)
    pts = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1)
    v, f, _, _ = marching_cubes(sdf(pts), 0.0, spacing=(g[1] - g[0],) * 3)
    return v + lo, np.ascontiguousarray(f[:, ::-1]).astype(np.int64)


def _capsule_sdf(p, r=0.3, h=0.5):
    q = p.copy()
    q[..., 1] = np.clip(q[..., 1], -h, h)
    return np.linalg.norm(p - q, axis=-1) - r


def _box_sdf(p, lo, hi):
    c, e = (np.asarray(lo) + hi) / 2, (np.asarray(hi) - lo) / 2
    d = np.abs(p - c) - e
    return np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(-1), 0)


def _u_shape_sdf(p, gap=0.06):
    """Two fingers along +Y joined by a base at the bottom; inner faces ``gap`` apart."""
    left = _box_sdf(p, (-0.5, -0.6, -0.2), (-gap / 2, 0.6, 0.2))
    right = _box_sdf(p, (gap / 2, -0.6, -0.2), (0.5, 0.6, 0.2))
    base = _box_sdf(p, (-0.5, -0.8, -0.2), (0.5, -0.5, 0.2))
    return np.minimum(np.minimum(left, right), base)


def _icosphere(sub=4):
    m = trimesh.creation.icosphere(subdivisions=sub)
    return np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)


# ------------------------------------------------------------------------- graph and fields


def test_augmented_graph_links_opposite_corners():
    # unit square split along (0, 2): the opposite corners 1 and 3 get a link of length sqrt 2
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], dtype=float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    g = augmented_edge_graph(v, f).toarray()
    assert g[1, 3] == pytest.approx(np.sqrt(2)) and g[3, 1] == g[1, 3]
    assert g[0, 1] == pytest.approx(1.0) and g[0, 2] == pytest.approx(np.sqrt(2))
    plain = augmented_edge_graph(v, f, opposite_links=False).toarray()
    assert plain[1, 3] == 0.0
    assert (g == g.T).all()


def test_duplicate_links_keep_the_shortest_length():
    # on a cube, opposite-corner links often coincide with mesh edges (a face diagonal is an
    # edge of one face pair and the opposite-corner link of another): lengths must not add up
    m = trimesh.creation.box()
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    g = augmented_edge_graph(v, f).tocoo()
    np.testing.assert_allclose(g.data, np.linalg.norm(v[g.row] - v[g.col], axis=1))


def test_flat_grid_distances_are_close_to_euclidean():
    # on a plane the geodesic distance is the straight-line distance
    n = 31
    x, y = np.meshgrid(np.linspace(-1, 1, n), np.linspace(-1, 1, n))
    rng = np.random.default_rng(0)
    v = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], 1)
    v[:, :2] += rng.uniform(-0.01, 0.01, size=(n * n, 2))
    tri = []
    for i in range(n - 1):
        for j in range(n - 1):
            a, b, c, d = i * n + j, i * n + j + 1, (i + 1) * n + j, (i + 1) * n + j + 1
            tri += [[a, b, d], [a, d, c]]
    f = np.array(tri)
    src = np.array([n * n // 2])  # the centre
    truth = np.linalg.norm(v - v[src], axis=1)
    far = truth > 0.3
    rel = {}
    for name, d in (
        ("heat", heat_distances(v, f, src)[0]),
        ("dijkstra", dijkstra_distances(v, f, src)[0]),
        ("edges only", dijkstra_distances(v, f, src, opposite_links=False, rings=1)[0]),
    ):
        rel[name] = np.abs(d[far] - truth[far]) / truth[far]
    assert np.median(rel["heat"]) < 0.02
    assert np.median(rel["dijkstra"]) < 0.05
    # the opposite-corner links are what makes Dijkstra usable
    assert np.median(rel["edges only"]) > 1.5 * np.median(rel["dijkstra"])


def test_sphere_distances_against_great_circles():
    v, f = _icosphere(4)
    src = np.array([0, 100, 2000])
    truth = np.arccos(np.clip(v[src] @ v.T, -1, 1))
    mask = truth > 0.2
    for d in (heat_distances(v, f, src), dijkstra_distances(v, f, src)):
        rel = np.abs(d - truth)[mask] / truth[mask]
        assert np.median(rel) < 0.03
    e = euclidean_distances(v, src)
    np.testing.assert_allclose(e, 2 * np.sin(truth / 2), atol=1e-9)


def test_heat_is_infinite_on_other_components():
    a = trimesh.creation.icosphere(2)
    b = trimesh.creation.icosphere(1)
    b.vertices += [3.0, 0, 0]
    m = trimesh.util.concatenate([a, b])
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    labels = component_labels(f, len(v))
    assert len(np.unique(labels)) == 2
    d = heat_distances(v, f, np.array([0, len(a.vertices)]))
    na = len(a.vertices)
    assert np.isinf(d[0, na:]).all() and np.isfinite(d[0, :na]).all()
    assert np.isinf(d[1, :na]).all() and np.isfinite(d[1, na:]).all()
    assert d[0, 0] == 0.0


# ----------------------------------------------------------------------- nearest sources


@pytest.mark.parametrize("backend", ["heat", "dijkstra", "euclidean"])
def test_nearest_sources_matches_brute_force(backend):
    v, f = _mc_mesh(_capsule_sdf, 30)
    src = farthest_point_sampling(v, 96, seed=1)
    k = 5
    got = nearest_sources(v, f, src, k, backend=backend)
    match backend:
        case "heat":
            full = heat_distances(v, f, src)
        case "dijkstra":
            full = dijkstra(
                augmented_edge_graph(v, f, rings=DIJKSTRA_RINGS), indices=src
            )  # no search radius
        case _:
            full = euclidean_distances(v, src)
    full = full.T  # [V, S]
    ref_d = np.sort(full, axis=1)[:, :k]
    np.testing.assert_allclose(got.distance, ref_d, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(np.take_along_axis(full, got.index, 1), got.distance, atol=1e-12)
    assert (np.diff(got.distance, axis=1) >= 0).all()
    assert not got.fallback.any()
    # a source vertex's nearest source is itself, at distance 0
    assert np.array_equal(got.index[src, 0], np.arange(len(src)))
    assert np.allclose(got.distance[src, 0], 0.0)


def test_dijkstra_bounded_search_recovers_from_a_tiny_radius():
    v, f = _mc_mesh(_capsule_sdf, 24)
    src = farthest_point_sampling(v, 40, seed=0)
    a = nearest_sources(v, f, src, 5, backend="dijkstra", dijkstra_radius_factor=0.3)
    b = nearest_sources(v, f, src, 5, backend="dijkstra", dijkstra_radius_factor=50.0)
    np.testing.assert_allclose(a.distance, b.distance, rtol=1e-12)


def test_too_few_reachable_sources_fall_back_to_euclidean(caplog):
    a = trimesh.creation.icosphere(2)
    b = trimesh.creation.icosphere(1)
    b.vertices += [3.0, 0, 0]
    m = trimesh.util.concatenate([a, b])
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    na = len(a.vertices)
    src = np.concatenate([np.arange(0, na, 20), [na]])  # only one source on the small sphere
    for backend in ("heat", "dijkstra"):
        got = nearest_sources(v, f, src, 3, backend=backend)
        assert got.fallback[na:].all() and not got.fallback[:na].any()
        e = nearest_sources(v, f, src, 3, backend="euclidean")
        np.testing.assert_allclose(got.distance[na:], e.distance[na:])
    assert "fewer than 3 sources" in caplog.text


def _crossings(verts, psi_fn, nodes, idx):
    side = np.sign(psi_fn(verts))
    nb = nodes[idx]
    return (side[:, None] != side[nb]).any(1)


def test_geodesic_neighbours_never_cross_the_gap_of_the_touching_scene():
    from pipeline.synthetic import get_scene

    s = get_scene("touching")
    v, f = s.rest_mesh.verts.double().numpy(), s.rest_mesh.faces.numpy()
    psi = np.arctan2(v[:, 0], -v[:, 1])  # ring angle: 0 at the bottom, +-pi at the gap
    upper = np.abs(psi) > np.pi / 2  # the two arms' upper halves, far apart along the ring
    nodes = farthest_point_sampling(v, 64, seed=0)
    counts = {}
    for backend in ("heat", "dijkstra", "euclidean"):
        nb = nodes[nearest_sources(v, f, nodes, 5, backend=backend).index[:, :4]]
        cross = (np.sign(psi)[:, None] != np.sign(psi[nb])) & upper[:, None] & upper[nb]
        counts[backend] = int(cross.any(1).sum())
    assert counts["heat"] == 0 and counts["dijkstra"] == 0
    assert counts["euclidean"] > 50, counts


def test_geodesic_neighbours_never_cross_between_fingers():
    v, f = _mc_mesh(_u_shape_sdf, 56)
    finger = v[:, 1] > -0.3  # above the base: the two fingers
    nodes = farthest_point_sampling(v, 96, seed=0)
    counts = {}
    for backend in ("heat", "dijkstra", "euclidean"):
        nb = nodes[nearest_sources(v, f, nodes, 5, backend=backend).index[:, :4]]
        cross = (np.sign(v[:, 0])[:, None] != np.sign(v[nb, 0])) & finger[:, None] & finger[nb]
        counts[backend] = int(cross.any(1).sum())
    assert counts["heat"] == 0 and counts["dijkstra"] == 0
    assert counts["euclidean"] > 20, counts


def _sumner(d):
    r = np.clip(d[:, :-1] / d[:, -1:], 0, 1)
    w = (1 - r) ** 2
    return w / w.sum(1, keepdims=True)


@pytest.mark.parametrize(
    "mesh, n_nodes, min_strict",
    [(lambda: _mc_mesh(_capsule_sdf, 40), 256, 0.85), (lambda: _icosphere(4), 256, 0.95)],
    ids=["mc-capsule-3200", "icosphere-2562"],
)
def test_dijkstra_agrees_with_heat(mesh, n_nodes, min_strict):
    """The 4-nearest-node sets are equal on >= 95 % of vertices of a well-shaped mesh (86 % on
    raw marching-cubes output, whose slivers make both metrics noisier). The remaining swaps
    are near-ties between the 4th and 5th node, at distance ~d_max, whose weight is
    ~(1 - d/d_max)^2 ~ 0: the weight the two sets do not share stays tiny on both."""
    v, f = mesh()
    nodes = farthest_point_sampling(v, n_nodes, seed=0)
    h = nearest_sources(v, f, nodes, 5, backend="heat")
    d = nearest_sources(v, f, nodes, 5, backend="dijkstra")
    hk, dk = h.index[:, :4], d.index[:, :4]
    w = _sumner(h.distance)
    missing = np.array([w[i][~np.isin(hk[i], dk[i])].sum() for i in range(len(v))])
    strict = np.mean([set(a) == set(b) for a, b in zip(hk, dk)])
    recall = np.mean([len(set(a) & set(b)) / 4 for a, b in zip(hk, dk)])
    agree = np.mean(missing < 0.05)
    print(
        f"strict {strict:.3f} recall {recall:.3f} weight-aware {agree:.4f} "
        f"mean missing weight {missing.mean():.5f}"
    )
    assert strict >= min_strict
    assert agree >= 0.99
    assert recall >= 0.96
    assert missing.mean() < 0.01


def test_validation():
    v, f = _icosphere(1)
    src = np.array([0, 1, 2])
    with pytest.raises(ValueError, match="k must be"):
        nearest_sources(v, f, src, 4)
    with pytest.raises(ValueError, match="backend"):
        nearest_sources(v, f, src, 2, backend="fast-marching")
    with pytest.raises(ValueError, match="sources"):
        nearest_sources(v, f, np.array([0, 10_000]), 1)
    with pytest.raises(ValueError, match="faces"):
        nearest_sources(v, f[:, :2], src, 1)
    with pytest.raises(ValueError, match="verts"):
        nearest_sources(v[:, :2], f, src, 1)


def test_sparse_helpers_are_sparse():
    v, f = _icosphere(2)
    g = augmented_edge_graph(v, f)
    assert sp.issparse(g) and g.nnz < 20 * len(v)
    g3 = augmented_edge_graph(v, f, rings=3)
    assert sp.issparse(g3) and g3.nnz < 60 * len(v)
