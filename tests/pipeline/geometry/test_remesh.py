"""Coarse-mesh clean-up: Taubin smoothing, decimation, orientation, watertightness."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from pipeline.geometry import remesh


def _sphere(sub=4, noise=0.0, seed=0):
    m = trimesh.creation.icosphere(subdivisions=sub, radius=0.5)
    v = np.asarray(m.vertices).copy()
    if noise:
        v += np.random.default_rng(seed).normal(0, noise, v.shape)
    return v, np.asarray(m.faces, np.int64)


def test_signed_volume_of_a_sphere():
    v, f = _sphere(5)
    assert remesh.signed_volume(v, f) == pytest.approx(4 / 3 * np.pi * 0.125, rel=2e-3)
    assert remesh.signed_volume(v, f[:, ::-1]) < 0


def test_taubin_removes_noise_without_shrinking():
    v, f = _sphere(4, noise=0.01)
    s = remesh.taubin_smooth(v, f, iterations=10)
    r_noisy = np.linalg.norm(v, axis=1)
    r = np.linalg.norm(s, axis=1)
    assert r.std() < 0.4 * r_noisy.std()
    assert r.mean() == pytest.approx(0.5, rel=0.02)
    np.testing.assert_array_equal(remesh.taubin_smooth(v, f, iterations=0), v)
    with pytest.raises(ValueError, match="lamb"):
        remesh.taubin_smooth(v, f, lamb=0.6, mu=-0.5)


def test_decimate_reaches_the_target_and_stays_closed():
    v, f = _sphere(5)
    dv, df = remesh.decimate(v, f, 1000)
    assert 900 <= len(df) <= 1000
    assert remesh.is_watertight(df)
    assert remesh.signed_volume(dv, df) == pytest.approx(remesh.signed_volume(v, f), rel=0.03)
    same = remesh.decimate(v, f, 10**6)
    assert same[1] is not None and len(same[1]) == len(f)


def test_orient_outward_repairs_flipped_faces():
    v, f = _sphere(2)
    bad = f.copy()
    bad[::3] = bad[::3, ::-1]
    fixed = remesh.orient_outward(v, bad[:, ::-1])
    assert remesh.is_watertight(fixed)
    assert remesh.signed_volume(v, fixed) == pytest.approx(remesh.signed_volume(v, f))


def test_watertight_check_and_component_filter():
    v, f = _sphere(2)
    assert remesh.is_watertight(f) and not remesh.is_watertight(f[1:])
    v2, f2 = _sphere(0)
    both_v = np.concatenate([v, v2 * 0.1 + 2])
    both_f = np.concatenate([f, f2 + len(v)])
    kv, kf = remesh.drop_small_components(both_v, both_f, min_fraction=0.1)
    assert len(kf) == len(f) and len(kv) == len(v)


def test_validation():
    with pytest.raises(ValueError, match="verts must have shape"):
        remesh.signed_volume(np.zeros((3, 2)), np.zeros((1, 3), int))
    with pytest.raises(ValueError, match="faces index outside"):
        remesh.signed_volume(np.zeros((3, 3)), np.array([[0, 1, 3]]))
