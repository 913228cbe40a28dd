"""Mesh regularisers against loop references (values and gradients) and analytic cases."""

from __future__ import annotations

import math

import igl
import numpy as np
import pytest
import torch
import trimesh

from pipeline.losses.mesh_reg import (
    cot_laplacian,
    face_pairs,
    laplacian_smoothing,
    normal_consistency,
    uniform_laplacian,
)


def _sphere(sub=2, noise=0.02, seed=0):
    m = trimesh.creation.icosphere(subdivisions=sub, radius=0.5)
    v = torch.tensor(m.vertices)
    v = v + noise * torch.randn(
        v.shape, generator=torch.Generator().manual_seed(seed), dtype=v.dtype
    )
    return v, torch.tensor(m.faces, dtype=torch.int64)


def _normal_consistency_naive(v, f):
    """Loop over all face pairs sharing an edge (PyTorch3D's definition, oriented mesh)."""
    edges = {}
    for fi, tri in enumerate(f.tolist()):
        for k in range(3):
            e = tuple(sorted((tri[k], tri[(k + 1) % 3])))
            edges.setdefault(e, []).append(fi)
    terms = []
    for fs in edges.values():
        if len(fs) != 2:
            continue
        ns = []
        for fi in fs:
            a, b, c = (v[i] for i in f[fi].tolist())
            n = torch.linalg.cross(b - a, c - a)
            ns.append(n / torch.linalg.norm(n))
        terms.append(1 - torch.dot(ns[0], ns[1]))
    return torch.stack(terms).mean()


def _laplacian_naive(v, f, weights):
    nbrs = {}
    for tri in f.tolist():
        for k in range(3):
            i, j, o = tri[k], tri[(k + 1) % 3], tri[(k + 2) % 3]
            nbrs.setdefault(i, {})
            nbrs.setdefault(j, {})
            w = weights(v, i, j, o)
            nbrs[i][j] = nbrs[i].get(j, 0.0) + w
            nbrs[j][i] = nbrs[j].get(i, 0.0) + w
    out = []
    for i in range(len(v)):
        ws = nbrs[i]
        tot = sum(ws.values())
        avg = sum(w * v[j] for j, w in ws.items()) / tot
        out.append(torch.linalg.norm(avg - v[i]))
    return torch.stack(out).mean()


def _uniform_w(v, i, j, o):
    return 0.5  # each interior edge appears in two faces -> total 1 per neighbour


def _cot_w(v, i, j, o):
    a, b = (v[i] - v[o]).detach(), (v[j] - v[o]).detach()
    return 0.5 * float(torch.dot(a, b) / torch.linalg.norm(torch.linalg.cross(a, b)))


def test_normal_consistency_matches_the_loop_values_and_gradients():
    v, f = _sphere()
    v1 = v.clone().requires_grad_(True)
    v2 = v.clone().requires_grad_(True)
    a = normal_consistency(v1, f)
    b = _normal_consistency_naive(v2, f)
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(torch.autograd.grad(a, v1)[0], torch.autograd.grad(b, v2)[0])


def test_normal_consistency_analytic():
    # Two triangles folded by angle phi about their shared edge: 1 - cos(phi).
    phi = 0.7
    v = torch.tensor(
        [[0, 0, 0], [1, 0, 0], [0.5, 1, 0], [0.5, -math.cos(phi), math.sin(phi)]],
        dtype=torch.float64,
    )
    f = torch.tensor([[0, 1, 2], [1, 0, 3]])
    assert float(normal_consistency(v, f)) == pytest.approx(1 - math.cos(phi), rel=1e-12)
    flat = v.clone()
    flat[3] = torch.tensor([0.5, -1.0, 0.0], dtype=torch.float64)
    assert float(normal_consistency(flat, f)) == pytest.approx(0.0, abs=1e-15)
    assert face_pairs(f).tolist() == [[0, 1]]


@pytest.mark.parametrize("kind", ["uniform", "cot"])
def test_laplacian_smoothing_matches_the_loop(kind):
    v, f = _sphere(1)
    L = uniform_laplacian(f, len(v)) if kind == "uniform" else cot_laplacian(v, f)
    v1 = v.clone().requires_grad_(True)
    v2 = v.clone().requires_grad_(True)
    a = laplacian_smoothing(v1, L)
    b = _laplacian_naive(v2, f, _uniform_w if kind == "uniform" else _cot_w)
    torch.testing.assert_close(a, b)
    torch.testing.assert_close(torch.autograd.grad(a, v1)[0], torch.autograd.grad(b, v2)[0])


def test_cot_weights_match_libigl():
    v, f = _sphere(2)
    L = cot_laplacian(v, f).to_dense().numpy()
    C = igl.cotmatrix(v.numpy(), f.numpy().astype(np.int32)).toarray()
    off = C - np.diag(np.diag(C))
    np.testing.assert_allclose(L, off / off.sum(1, keepdims=True), atol=1e-10)


def test_laplacian_properties():
    v, f = _sphere(2, noise=0.0)
    L = uniform_laplacian(f, len(v))
    dense = L.to_dense()
    torch.testing.assert_close(dense.sum(1), torch.ones(len(v), dtype=dense.dtype))
    # Translation invariant; zero for constant positions (a mesh collapsed to a point).
    shift = torch.tensor([0.3, -0.2, 1.0], dtype=v.dtype)
    assert float(laplacian_smoothing(v + shift, L)) == pytest.approx(
        float(laplacian_smoothing(v, L)), rel=1e-5
    )
    assert float(laplacian_smoothing(torch.zeros_like(v) + shift, L)) == pytest.approx(0, abs=1e-6)
    noisy, _ = _sphere(2, noise=0.03)
    assert float(laplacian_smoothing(noisy, L)) > float(laplacian_smoothing(v, L))
    with pytest.raises(ValueError, match="L must be"):
        laplacian_smoothing(v[:5], L)
