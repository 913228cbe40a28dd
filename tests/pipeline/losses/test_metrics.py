"""The evaluation metrics against known values: skimage's SSIM, identical inputs, a
hand-computed tilt, quadratic trajectories and closed-form Fréchet distances."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from pipeline.losses.metrics import (
    MetricError,
    frechet_distance,
    gaussian_stats,
    normal_agreement,
    normal_consistency,
    sample_with_normals,
    ssim,
    temporal_smoothness,
)


# -- SSIM ---------------------------------------------------------------------------------
def _skimage_ssim(a: np.ndarray, b: np.ndarray) -> float:
    from skimage.metrics import structural_similarity

    return float(
        structural_similarity(
            a, b, gaussian_weights=True, sigma=1.5, use_sample_covariance=False,
            data_range=1.0, channel_axis=-1 if a.ndim == 3 else None,
        )
    )  # fmt: skip


@pytest.mark.parametrize("shape", [(40, 52, 3), (33, 29), (64, 64, 3)])
def test_ssim_matches_skimage(shape):
    rng = np.random.default_rng(len(shape) + shape[0])
    a = rng.random(shape)
    b = np.clip(a + rng.normal(0, 0.1, shape), 0, 1)
    smooth = np.clip(a * 0.5 + 0.25, 0, 1)  # a contrast change: a different regime of SSIM
    for other in (b, smooth, rng.random(shape)):
        assert ssim(a, other) == pytest.approx(_skimage_ssim(a, other), abs=1e-4)


def test_ssim_of_identical_images_is_one_and_takes_tensors():
    a = np.random.default_rng(0).random((24, 24, 3)).astype(np.float32)
    assert ssim(a, a) == pytest.approx(1.0, abs=1e-12)
    assert ssim(torch.from_numpy(a), torch.from_numpy(a)) == pytest.approx(1.0, abs=1e-12)
    with pytest.raises(MetricError, match="differ in shape"):
        ssim(a, a[:-1])
    with pytest.raises(MetricError, match="at least 11"):
        ssim(a[:8, :8], a[:8, :8])


# -- normal consistency -------------------------------------------------------------------
def _cube() -> tuple[np.ndarray, np.ndarray]:
    v = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    quads = [(0, 1, 3, 2), (4, 6, 7, 5), (0, 4, 5, 1), (2, 3, 7, 6), (0, 2, 6, 4), (1, 5, 7, 3)]
    f = [t for a, b, c, d in quads for t in ((a, b, c), (a, c, d))]
    return v, np.array(f)


def _rot_z(a: float) -> np.ndarray:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_normal_consistency_of_identical_meshes_is_one():
    v, f = _cube()
    assert normal_consistency(v, f, v, f, n=3000) == pytest.approx(1.0, abs=1e-12)
    p, nrm = sample_with_normals(v, f, 500)
    np.testing.assert_allclose(normal_agreement(p, nrm, p, -nrm), 1.0)  # winding is ignored
    smooth = np.random.default_rng(0).normal(size=(400, 3))
    smooth /= np.linalg.norm(smooth, axis=1, keepdims=True)
    from scipy.spatial import ConvexHull

    hull = ConvexHull(smooth).simplices
    assert normal_consistency(smooth, hull, smooth, hull, n=2000) == pytest.approx(1.0, abs=1e-12)


def test_a_tilted_plate_scores_cos_of_the_tilt():
    v = np.array([[-0.5, -0.5, 0], [0.5, -0.5, 0], [0.5, 0.5, 0], [-0.5, 0.5, 0]], float)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    a = math.radians(20)
    tilted = (
        v @ np.array([[1, 0, 0], [0, math.cos(a), -math.sin(a)], [0, math.sin(a), math.cos(a)]]).T
    )
    assert normal_consistency(v, f, tilted, f, n=2000) == pytest.approx(math.cos(a), abs=1e-12)


def test_a_cube_turned_by_a_scores_cos_a_on_its_side_faces():
    """Turned about z by a: the top and bottom normals stay (|dot| 1), the four side normals
    turn by a (|dot| cos a) wherever the nearest sample is on the same face, i.e. away from
    the vertical edges; near them the nearest sample can be on the neighbouring face
    (|dot| sin a) or, from the top, on a side (0)."""
    v, f = _cube()
    a = math.radians(10)
    turned = v @ _rot_z(a).T
    pa, na = sample_with_normals(v, f, 6000, seed=0)
    pb, nb = sample_with_normals(turned, f, 6000, seed=1)
    agree = normal_agreement(pa, na, pb, nb)
    hand = np.array([0.0, math.sin(a), math.cos(a), 1.0])
    assert np.abs(agree[:, None] - hand).min(1).max() < 1e-12  # every value is one of these
    side = np.abs(na[:, 2]) < 0.5
    # distance of each sample to its face's border (the in-face coordinates)
    border = np.where(np.abs(na) > 0.5, np.inf, 0.5 - np.abs(pa)).min(1)
    inner = border > 0.2
    assert inner[side].sum() > 500 and inner[~side].sum() > 200
    np.testing.assert_allclose(agree[inner & side], math.cos(a), atol=1e-12)
    np.testing.assert_allclose(agree[inner & ~side], 1.0, atol=1e-12)
    value = normal_consistency(v, f, turned, f, n=6000)
    assert math.cos(a) - 0.2 < value < (2 + 4 * math.cos(a)) / 6


def test_mesh_arguments_are_checked():
    v, f = _cube()
    with pytest.raises(MetricError, match="verts must be"):
        normal_consistency(v[:, :2], f, v, f)
    with pytest.raises(MetricError, match="faces index"):
        normal_consistency(v, f + 8, v, f)


# -- temporal smoothness ------------------------------------------------------------------
def test_temporal_smoothness_of_still_and_linear_motion_is_zero():
    rest = np.random.default_rng(0).uniform(-1, 1, (50, 3))
    still = np.repeat(rest[None], 6, 0)
    assert temporal_smoothness(still) == 0.0
    linear = rest[None] + np.arange(6)[:, None, None] * np.array([0.1, -0.2, 0.05])
    assert temporal_smoothness(linear) == pytest.approx(0.0, abs=1e-12)


def test_temporal_smoothness_of_a_quadratic_trajectory():
    """v(t) = v0 + a t² per frame: the second difference is 2a, over the frame-0 diagonal."""
    cube = np.array([[x, y, z] for x in (0, 2) for y in (0, 1) for z in (0, 2)], float)
    accel = np.array([0.03, 0.0, -0.04])  # |2a| = 0.1
    t = np.arange(7, dtype=float)
    verts = cube[None] + (t**2)[:, None, None] * accel
    assert temporal_smoothness(verts) == pytest.approx(0.1 / 3.0, rel=1e-12)  # diagonal 3
    # invariant to the world's scale and offset
    moved = 2.5 * verts + [1, 2, 3]
    assert temporal_smoothness(moved) == pytest.approx(0.1 / 3.0, rel=1e-12)
    with pytest.raises(MetricError, match="at least 3 frames"):
        temporal_smoothness(verts[:2])


# -- Fréchet distance ---------------------------------------------------------------------
def test_frechet_distance_1d_and_diagonal():
    assert frechet_distance([1.0], [[4.0]], [3.0], [[9.0]]) == pytest.approx(4 + 1, abs=1e-12)
    m1, m2 = np.array([0.0, 1.0, 2.0]), np.array([1.0, 1.0, 0.0])
    v1, v2 = np.array([1.0, 4.0, 0.25]), np.array([4.0, 1.0, 1.0])
    want = ((m1 - m2) ** 2).sum() + ((np.sqrt(v1) - np.sqrt(v2)) ** 2).sum()  # 5 + 2.25
    got = frechet_distance(m1, np.diag(v1), m2, np.diag(v2))
    assert got == pytest.approx(want, abs=1e-10) and want == pytest.approx(7.25)
    assert frechet_distance(m1, np.diag(v1), m1, np.diag(v1)) == pytest.approx(0.0, abs=1e-10)


def test_frechet_distance_of_feature_sets():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(500, 4))
    mu, cov = gaussian_stats(x)
    np.testing.assert_allclose(cov, np.cov(x.T))
    assert frechet_distance(mu, cov, mu, cov) == pytest.approx(0.0, abs=1e-8)
    shifted = gaussian_stats(x + [0.5, 0, 0, 0])
    assert frechet_distance(mu, cov, *shifted) == pytest.approx(0.25, abs=1e-8)
    # fewer samples than dimensions: singular covariances still give a finite distance
    few = rng.normal(size=(3, 16))
    d = frechet_distance(*gaussian_stats(few), *gaussian_stats(few + 1.0))
    assert d == pytest.approx(16.0, rel=1e-3)
    with pytest.raises(MetricError, match="do not fit"):
        frechet_distance(mu, cov, mu[:2], cov)
