import math

import igl
import numpy as np
import pytest
import scipy.sparse as sp
import torch
import trimesh

from pipeline.geometry.cotangent import cotangent_edge_weights, cotangent_edge_weights_torch


def _bumpy_sphere(seed=0):
    """An icosphere with jittered vertices: many obtuse corners, some negative cot sums."""
    m = trimesh.creation.icosphere(subdivisions=3)
    rng = np.random.default_rng(seed)
    v = np.asarray(m.vertices) + rng.normal(scale=0.03, size=m.vertices.shape)
    return v, np.asarray(m.faces, dtype=np.int64)


def test_clamped_weights_match_igl_cotmatrix():
    v, f = _bumpy_sphere()
    e, w = cotangent_edge_weights(v, f)
    L = sp.csr_matrix(igl.cotmatrix(v, f))
    ref = np.asarray(L[e[:, 0], e[:, 1]]).ravel()
    assert (ref < 0).sum() > 0  # the test mesh has non-Delaunay edges
    np.testing.assert_allclose(w, np.maximum(ref, 0.0), rtol=1e-12, atol=1e-12)
    # every mesh edge is listed once, i < j
    assert len(e) == len(trimesh.Trimesh(v, f, process=False).edges_unique)
    assert (e[:, 0] < e[:, 1]).all()


def test_equilateral_and_right_triangles_analytic():
    # two equilateral triangles sharing edge (0, 1): w = (cot 60 + cot 60) / 2 = 1/sqrt(3)
    h = math.sqrt(3) / 2
    v = np.array([[0, 0, 0], [1, 0, 0], [0.5, h, 0], [0.5, -h, 0]], dtype=float)
    f = np.array([[0, 1, 2], [1, 0, 3]])
    e, w = cotangent_edge_weights(v, f)
    got = dict(zip(map(tuple, e), w))
    assert got[(0, 1)] == pytest.approx(1 / math.sqrt(3))
    assert got[(0, 2)] == pytest.approx(0.5 / math.sqrt(3))  # boundary edge: one face
    # right angle opposite the hypotenuse: cot 90 = 0; legs see 45 degrees: cot = 1
    v2 = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], dtype=float)
    e2, w2 = cotangent_edge_weights(v2, np.array([[0, 1, 2]]))
    got2 = dict(zip(map(tuple, e2), w2))
    assert got2[(1, 2)] == pytest.approx(0.0, abs=1e-15)
    assert got2[(0, 1)] == pytest.approx(0.5) and got2[(0, 2)] == pytest.approx(0.5)


def test_degenerate_faces_contribute_nothing():
    v = np.array([[0, 0, 0], [1, 0, 0], [2, 0, 0], [0, 1, 0]], dtype=float)
    f = np.array([[0, 1, 2], [0, 1, 3]])
    e, w = cotangent_edge_weights(v, f)
    assert np.isfinite(w).all() and (w >= 0).all()
    got = dict(zip(map(tuple, e), w))
    # edge (0, 1): the collinear corner at 2 is skipped; the 45-degree corner at 3 gives 1/2
    assert got[(0, 1)] == pytest.approx(0.5)


def test_intrinsic_delaunay_is_nonnegative_and_flips_a_bad_edge():
    # a flat rhombus split along its long diagonal (0, 2): that edge is not Delaunay
    v = np.array([[0, 0, 0], [1, 0.2, 0], [2, 0, 0], [1, -0.2, 0]], dtype=float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    e, w = cotangent_edge_weights(v, f)
    assert dict(zip(map(tuple, e), w))[(0, 2)] == 0.0  # clamped from a negative sum
    e2, w2 = cotangent_edge_weights(v, f, mode="intrinsic_delaunay")
    assert (w2 > 0).all()
    edges = set(map(tuple, e2))
    assert (1, 3) in edges and (0, 2) not in edges  # the diagonal was flipped


def test_intrinsic_delaunay_equals_clamped_on_a_delaunay_mesh():
    m = trimesh.creation.icosphere(subdivisions=2)
    v, f = np.asarray(m.vertices), np.asarray(m.faces)
    e1, w1 = cotangent_edge_weights(v, f)
    e2, w2 = cotangent_edge_weights(v, f, mode="intrinsic_delaunay")
    assert np.array_equal(e1, e2)
    np.testing.assert_allclose(w1, w2, rtol=1e-10)


def test_torch_variant_matches_and_keeps_dtype():
    v, f = _bumpy_sphere(1)
    e, w = cotangent_edge_weights(v, f)
    et, wt = cotangent_edge_weights_torch(torch.tensor(v, dtype=torch.float32), torch.tensor(f))
    assert et.dtype == torch.long and wt.dtype == torch.float32
    assert np.array_equal(et.numpy(), e)
    np.testing.assert_allclose(wt.numpy(), w, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(
    "v, f, kw, match",
    [
        (np.zeros((3, 2)), np.array([[0, 1, 2]]), {}, "verts"),
        (np.zeros((3, 3)), np.array([[0, 1, 3]]), {}, "outside"),
        (np.zeros((3, 3)), np.array([[0.0, 1.0, 2.0]]), {}, "integer"),
        (np.eye(3), np.array([[0, 1, 2]]), {"mode": "cubic"}, "mode"),
    ],
)
def test_validates_inputs(v, f, kw, match):
    with pytest.raises(ValueError, match=match):
        cotangent_edge_weights(v, f, **kw)
