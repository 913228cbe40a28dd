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


def _edge_lengths(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    return np.linalg.norm(v[e[:, 0]] - v[e[:, 1]], axis=1)


def test_shortest_edge_decimation_keeps_a_tube_bendable():
    """A long capsule (a limb) decimated to 1500 faces: shortest-edge collapse keeps every
    edge near one length, quadric collapse leaves needles along the body (why it is not the
    default: a bend needs vertices along the length)."""
    from skimage import measure

    h = 0.01  # marching cubes of the capsule's distance field, as the coarse stage meshes
    a, b = np.arange(-0.13, 0.13 + h, h), np.arange(-0.48, 0.48 + h, h)
    x, y, z = np.meshgrid(a, a, b, indexing="ij")
    sdf = np.sqrt(x**2 + y**2 + np.maximum(np.abs(z) - 0.35, 0) ** 2) - 0.1
    mv, mf, _, _ = measure.marching_cubes(sdf, 0.0, spacing=(h, h, h))
    v, f = remesh.remove_unreferenced(mv - mv.mean(0), np.asarray(mf, np.int64))
    volume = np.pi * 0.1**2 * 0.7 + 4 / 3 * np.pi * 0.1**3
    for method in ("shortest_edge", "qslim"):
        dv, df = remesh.decimate(v, f, 1500, method)
        assert 1300 <= len(df) <= 1500 and remesh.is_watertight(df), method
        assert abs(remesh.signed_volume(dv, df)) == pytest.approx(volume, rel=0.05), method
    sv, sf = remesh.decimate(v, f, 1500, "shortest_edge")
    qv, qf = remesh.decimate(v, f, 1500, "qslim")
    ls, lq = _edge_lengths(sv, sf), _edge_lengths(qv, qf)
    assert ls.max() < 3.0 * np.median(ls)  # even
    assert lq.max() > 0.3 > 10.0 * np.median(lq)  # needles spanning most of the 0.7 body
    # vertices spread with the area (the body |z| < 0.3 is 0.6 of the 0.9 length), not
    # piled on the caps
    assert (np.abs(sv[:, 2]) < 0.3).mean() > 0.5 > 0.2 > (np.abs(qv[:, 2]) < 0.3).mean()
    with pytest.raises(ValueError, match="method"):
        remesh.decimate(v, f, 1500, "fastest")  # type: ignore[arg-type]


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
