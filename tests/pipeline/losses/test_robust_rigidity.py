"""The robust (Cauchy) option of the rigidity terms: quadratic for small edge changes, cheap
for a few large ones (a hinge, a gap the static mesh closed), still costly for a squeeze."""

from __future__ import annotations

import pytest
import torch
import trimesh

from pipeline.conventions.rotations import so3_exp
from pipeline.geometry.mesh_ops import unique_edges
from pipeline.losses import arap_energy, arap_weights
from pipeline.losses.arap import cauchy
from pipeline.losses.tracks import edge_strain


def _sphere():
    m = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    return torch.tensor(m.vertices, dtype=torch.float64), torch.tensor(m.faces)


def test_cauchy_is_quadratic_below_its_scale_and_below_quadratic_above():
    sq = torch.tensor([0.0, 1e-8, 1e-4, 1e-2, 1.0, 100.0], dtype=torch.float64)
    assert torch.equal(cauchy(sq, 0.0), sq)
    c = 0.1
    out = cauchy(sq, c)
    # c² log(1 + x/c²) = x - x²/(2c²) + ...: relative error x / (2 c²)
    assert torch.allclose(out[:3], sq[:3], rtol=1e-2 / 2 * 1.01, atol=0)
    assert torch.all(out <= sq)
    assert float(out[-1]) == pytest.approx(c * c * torch.log1p(sq[-1] / (c * c)).item())
    x = torch.tensor([0.0], dtype=torch.float64, requires_grad=True)
    cauchy(x, c).sum().backward()
    assert float(x.grad) == pytest.approx(1.0)  # slope 1 at 0: the same weight as quadratic


def test_robust_terms_match_quadratic_for_small_changes_and_vanish_for_rigid_motion():
    v, f = _sphere()
    w = arap_weights(v, f)
    e = unique_edges(f)
    rest_len = (v[e[:, 0]] - v[e[:, 1]]).norm(dim=-1)
    s = 1e-3
    scaled = (v * (1 + s))[None]
    eye = torch.eye(3, dtype=v.dtype).expand(1, len(v), 3, 3)
    quad = arap_energy(w, scaled, eye)
    rob = arap_energy(w, scaled, eye, robust=0.1)
    assert float(quad) == pytest.approx(s * s, rel=1e-9)
    assert float(rob) == pytest.approx(float(quad), rel=1e-3)
    assert float(edge_strain(scaled, e, rest_len, robust=0.1)) == pytest.approx(s * s, rel=1e-3)
    R = so3_exp(torch.tensor([[0.3, -1.2, 0.7]], dtype=v.dtype))
    moved = torch.einsum("tij,vj->tvi", R, v) + 0.2
    rot = R[:, None].expand(1, len(v), 3, 3)
    assert float(arap_energy(w, moved, rot, robust=0.1)) < 1e-20
    assert float(edge_strain(moved, e, rest_len, robust=0.1)) < 1e-20


def test_a_local_tear_costs_less_than_a_squeeze_of_equal_quadratic_energy():
    """Quadratic terms cannot tell a few edges stretched a lot from many stretched a little;
    the robust ones prefer the former: that is what lets a hinge or a wrongly closed gap open
    while a squeezed part (every edge a little shorter) stays expensive."""
    v, f = _sphere()
    e = unique_edges(f)
    rest_len = (v[e[:, 0]] - v[e[:, 1]]).norm(dim=-1)
    tear = v.clone()
    tear[v[:, 2] > 0.45] += torch.tensor([0.0, 0.0, 0.04], dtype=v.dtype)  # pull a cap off
    q_tear = float(edge_strain(tear[None], e, rest_len))
    # the squeeze in x with the same quadratic strain energy (bisection on the factor)
    lo, hi = 0.0, 0.9
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        sq = v * torch.tensor([1 - mid, 1.0, 1.0], dtype=v.dtype)
        lo, hi = (mid, hi) if float(edge_strain(sq[None], e, rest_len)) < q_tear else (lo, mid)
    squeeze = v * torch.tensor([1 - lo, 1.0, 1.0], dtype=v.dtype)
    assert float(edge_strain(squeeze[None], e, rest_len)) == pytest.approx(q_tear, rel=1e-6)
    r_tear = float(edge_strain(tear[None], e, rest_len, robust=0.1))
    r_squeeze = float(edge_strain(squeeze[None], e, rest_len, robust=0.1))
    assert r_tear < 0.5 * r_squeeze
