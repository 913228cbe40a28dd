"""Volume preservation (pipeline.losses.volume): exact volumes, rigid and twist invariance,
a squeeze's analytic cost, segments, and the gradient against finite differences."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
import trimesh

from pipeline.losses.errors import LossError
from pipeline.losses.volume import (
    rest_volumes,
    segment_volumes,
    volume_change,
    volume_segments,
)


@pytest.fixture(scope="module")
def capsule():
    m = trimesh.creation.capsule(height=2.0, radius=0.3, count=[24, 24]).subdivide_to_size(0.08)
    v = torch.tensor(m.vertices, dtype=torch.float64)
    f = torch.tensor(m.faces, dtype=torch.long)
    return v, f, float(m.volume)


def _rotation(angle: float, axis) -> torch.Tensor:
    return torch.tensor(trimesh.transformations.rotation_matrix(angle, axis)[:3, :3])


def _twist(v: torch.Tensor, rate: float) -> torch.Tensor:
    ang = v[:, 2] * rate  # about the capsule's own axis (z)
    c, s = torch.cos(ang), torch.sin(ang)
    out = v.clone()
    out[:, 0] = c * v[:, 0] - s * v[:, 1]
    out[:, 1] = s * v[:, 0] + c * v[:, 1]
    return out


def test_one_segment_is_the_enclosed_volume(capsule):
    v, f, vol = capsule
    lab = volume_segments(v, f, 1)
    got = float(segment_volumes(v[None], f, lab, 1)[0, 0])
    assert got == pytest.approx(vol, rel=1e-12)
    # a unit cube's 12 triangles: exactly 1
    cube = trimesh.creation.box()
    cv = torch.tensor(cube.vertices, dtype=torch.float64)[None]
    cf = torch.tensor(cube.faces, dtype=torch.long)
    assert float(segment_volumes(cv, cf, torch.zeros(12, dtype=torch.long), 1)) == pytest.approx(1)


@pytest.mark.parametrize("n", [1, 8, 32])
def test_rigid_motion_and_twist_cost_nothing_a_squeeze_costs_its_analytic_amount(capsule, n):
    v, f, _ = capsule
    lab = volume_segments(v, f, n)
    assert set(lab.tolist()) == set(range(n))  # no empty segment
    v0 = rest_volumes(v, f, lab, n)
    moved = v @ _rotation(0.7, [1, 2, 3]).T + torch.tensor([0.3, -1.0, 2.0], dtype=v.dtype)
    assert float(volume_change(moved[None], f, lab, v0)) < 1e-20
    # squeeze x by c: every segment's volume scales by c, so each relative change is
    # (c - 1) V_s / (V / n); with one segment that is (c - 1)^2 exactly
    c = 0.8
    sq = v * torch.tensor([c, 1.0, 1.0], dtype=v.dtype)
    got = float(volume_change(sq[None], f, lab, v0))
    # a twist (0.5 rad per unit length, 1 rad end to end) keeps the enclosed volume (up to
    # the flat triangles' discretisation); an open segment's cone volume only nearly
    # (measured 8e-3 of the squeeze's cost at 32 segments)
    twisted = float(volume_change(_twist(v, 0.5)[None], f, lab, v0))
    assert twisted < (1e-7 if n == 1 else 0.01 * got)
    share = (v0 / (v0.sum() / n)).numpy()
    assert got == pytest.approx(float(np.mean(((c - 1) * share) ** 2)), rel=1e-9)
    if n == 1:
        assert got == pytest.approx((c - 1) ** 2, rel=1e-12)


def test_segments_are_local(capsule):
    """Half of the capsule squeezed: one segment sees only its own half's loss."""
    v, f, _ = capsule
    lab = volume_segments(v, f, 2)
    v0 = rest_volumes(v, f, lab, 2)
    top = v[:, 2] > 0
    sq = v.clone()
    sq[top, 0] *= 0.7
    per = segment_volumes(sq[None], f, lab, 2)[0] / v0
    cz = v[f].mean(1)[:, 2]
    top_seg = int(torch.mode(lab[cz > 0]).values)
    assert float(per[1 - top_seg]) == pytest.approx(1.0, abs=1e-3)
    assert float(per[top_seg]) < 0.75


def test_gradient_matches_finite_differences(capsule):
    v, f, _ = capsule
    lab = volume_segments(v, f, 4)
    v0 = rest_volumes(v, f, lab, 4)
    g = torch.Generator().manual_seed(0)
    x = (v + 0.02 * torch.randn(v.shape, generator=g, dtype=v.dtype))[None].requires_grad_(True)
    loss = volume_change(x, f, lab, v0)
    (grad,) = torch.autograd.grad(loss, x)
    d = torch.randn(x.shape, generator=g, dtype=v.dtype)
    eps = 1e-6
    with torch.no_grad():
        fd = (volume_change(x + eps * d, f, lab, v0) - volume_change(x - eps * d, f, lab, v0)) / (
            2 * eps
        )
    assert float((grad * d).sum()) == pytest.approx(float(fd), rel=1e-6)


def test_bad_input_is_a_clear_error(capsule):
    v, f, _ = capsule
    with pytest.raises(LossError, match="n_segments"):
        volume_segments(v, f, 0)
    with pytest.raises(LossError, match="verts must be"):
        segment_volumes(v, f, torch.zeros(len(f), dtype=torch.long), 1)
    flat = v.clone()
    flat[:, 2] = 0.0  # every point on one plane: no volume
    with pytest.raises(LossError, match="encloses no volume"):
        rest_volumes(flat, f, torch.zeros(len(f), dtype=torch.long), 1)
    assert math.isfinite(
        float(
            volume_change(
                v[None],
                f,
                torch.zeros(len(f), dtype=torch.long),
                rest_volumes(v, f, torch.zeros(len(f), dtype=torch.long), 1),
            )
        )
    )
