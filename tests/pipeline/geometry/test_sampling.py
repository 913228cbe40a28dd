import logging

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given, settings
from hypothesis import strategies as st

from pipeline.geometry.sampling import covering_radius, farthest_point_sampling


def _fps_naive(points: np.ndarray, n: int, start: int) -> np.ndarray:
    """Reference: recompute every candidate's distance to the whole chosen set each step."""
    chosen = [start]
    for _ in range(n - 1):
        best, best_d = -1, -1.0
        for i in range(len(points)):
            if i in chosen:
                continue
            d = min(float(np.sum((points[i] - points[j]) ** 2)) for j in chosen)
            if d > best_d:
                best, best_d = i, d
        chosen.append(best)
    return np.array(chosen)


@settings(max_examples=25, deadline=None)
@given(st.integers(5, 40), st.integers(1, 12), st.integers(0, 2**31 - 1))
def test_fps_matches_the_naive_reference(n_pts, n, seed):
    pts = np.random.default_rng(seed).normal(size=(n_pts, 3))
    n = min(n, n_pts)
    got = farthest_point_sampling(pts, n, seed=seed)
    assert np.array_equal(got, _fps_naive(pts, n, int(got[0])))


def test_fps_exact_count_distinct_and_seeded():
    m = trimesh.creation.icosphere(subdivisions=4)
    v = np.asarray(m.vertices)
    a = farthest_point_sampling(v, 1024, seed=3)
    assert a.shape == (1024,) and a.dtype == np.int64
    assert len(np.unique(a)) == 1024
    assert np.array_equal(a, farthest_point_sampling(torch.tensor(v), 1024, seed=3))
    assert not np.array_equal(a, farthest_point_sampling(v, 1024, seed=4))


def test_fps_covers_the_surface_evenly():
    # 256 samples on a unit sphere: each covers ~4π/256 ≈ 0.049 sr, i.e. a cap of radius
    # ~0.125; greedy FPS is within a factor 2 of the optimal covering radius.
    v = np.asarray(trimesh.creation.icosphere(subdivisions=4).vertices)
    r = covering_radius(v, farthest_point_sampling(v, 256, seed=0))
    assert 0.1 < r < 0.25


def test_fps_starts_at_the_point_farthest_from_the_seeded_probe():
    bar = trimesh.creation.box(extents=(0.3, 1.0, 0.15))
    v = np.asarray(trimesh.remesh.subdivide_to_size(bar.vertices, bar.faces, 0.03)[0])
    for seed in range(8):
        probe = int(np.random.default_rng(seed).integers(len(v)))
        got = farthest_point_sampling(v, 3, seed=seed)
        d = ((v - v[probe]) ** 2).sum(1)
        assert d[got[0]] == d.max()
        assert abs(v[got[0], 1]) == pytest.approx(0.5)  # an end of the bar


def test_fps_clamps_to_the_point_count_with_a_warning(caplog):
    pts = np.random.default_rng(0).normal(size=(7, 3))
    with caplog.at_level(logging.WARNING):
        got = farthest_point_sampling(pts, 10)
    assert sorted(got.tolist()) == list(range(7))
    assert "asked for 10 samples of 7 points" in caplog.text


def test_fps_never_repeats_duplicate_points():
    pts = np.repeat(np.eye(3), 4, axis=0)  # 3 distinct positions, 4 copies each
    got = farthest_point_sampling(pts, 12, seed=1)
    assert len(np.unique(got)) == 12
    assert len({tuple(p) for p in pts[got[:3]]}) == 3  # distinct positions come first


@pytest.mark.parametrize(
    "pts, n, match",
    [
        (np.zeros((4, 2)), 2, "shape"),
        (np.zeros((4, 3)), 0, "positive integer"),
        (np.full((4, 3), np.nan), 2, "NaN"),
        ([[0.0, 0.0, 0.0]], 1, "numpy array"),
    ],
)
def test_fps_validates_inputs(pts, n, match):
    with pytest.raises((ValueError, TypeError), match=match):
        farthest_point_sampling(pts, n)
