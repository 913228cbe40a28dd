"""3DGS PLY and SPZ splat files, read back by maintained readers (plyfile, gsply): the
Gaussians of the result, exactly (PLY) or within SPZ's quantisation steps."""

from __future__ import annotations

import gsply
import numpy as np
import plyfile
import pytest
from dm4d_export_examples import synthetic_result

from pipeline.export import (
    SH_C0,
    ExportError,
    ply_property_names,
    sh0_to_rgb,
    write_splat_ply,
    write_splat_sequence,
    write_splat_spz,
)
from pipeline.export.splats import OPACITY_EPS, SPZ_FRACTIONAL_BITS

T = 4
FRAMES = (0, 3)  # frame 0 and a later, deformed one
INRIA_SH0 = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
             "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"]  # fmt: skip


@pytest.fixture(scope="module")
def result():
    r = synthetic_result(n_frames=T)
    # opacities across the whole range, the ends included (their logits are clipped)
    op = np.linspace(0.0, 1.0, r.n_gaussians).astype(np.float32)
    import dataclasses

    return dataclasses.replace(r, gs_opacities=op)


@pytest.fixture(scope="module")
def files(result, tmp_path_factory):
    out = tmp_path_factory.mktemp("splats")
    stream = result.stream()
    plys = write_splat_sequence(result, out, "ply")
    spzs = write_splat_sequence(stream, out, "spz")
    return plys, spzs


def _logit(p):
    p = np.clip(np.asarray(p, np.float64), OPACITY_EPS, 1 - OPACITY_EPS)
    return np.log(p / (1 - p))


def _sigmoid(x):
    return 1 / (1 + np.exp(-np.asarray(x, np.float64)))


def test_files_per_frame(files):
    plys, spzs = files
    assert [p.name for p in plys] == [f"splats_{t:04d}.ply" for t in range(T)]
    assert [p.name for p in spzs] == [f"splats_{t:04d}.spz" for t in range(T)]
    assert all(z.stat().st_size * 3 < p.stat().st_size for p, z in zip(plys, spzs))


def test_ply_layout_is_the_inria_one(files, result):
    ply = plyfile.PlyData.read(str(files[0][0]))
    assert not ply.text and ply.byte_order == "<"
    v = ply["vertex"]
    assert [p.name for p in v.properties] == INRIA_SH0 == ply_property_names(0)
    assert all(p.val_dtype in ("f4", "float32", "float") for p in v.properties)
    assert v.count == result.n_gaussians
    assert len(ply_property_names(3)) == 17 + 45
    assert ply_property_names(3)[9:54] == [f"f_rest_{k}" for k in range(45)]


@pytest.mark.parametrize("t", FRAMES)
def test_ply_read_back_by_plyfile_equals_the_gaussians(files, result, t):
    v = plyfile.PlyData.read(str(files[0][t]))["vertex"].data
    col = lambda *names: np.stack([v[n] for n in names], -1).astype(np.float64)  # noqa: E731
    np.testing.assert_array_equal(col("x", "y", "z"), result.gs_positions[t])
    np.testing.assert_allclose(np.exp(col("scale_0", "scale_1", "scale_2")),
                               result.gs_scales[t], rtol=1e-6)  # fmt: skip
    q = result.gs_quats_wxyz[t].astype(np.float64)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    np.testing.assert_allclose(col("rot_0", "rot_1", "rot_2", "rot_3"), q, atol=1e-7)
    op = _sigmoid(v["opacity"])
    want = np.clip(result.gs_opacities, OPACITY_EPS, 1 - OPACITY_EPS)
    np.testing.assert_allclose(op, want, atol=1e-6)
    rgb = 0.5 + SH_C0 * col("f_dc_0", "f_dc_1", "f_dc_2")
    np.testing.assert_allclose(rgb, sh0_to_rgb(result.gs_sh0), atol=1e-6)
    np.testing.assert_array_equal(col("nx", "ny", "nz"), 0.0)


@pytest.mark.parametrize("t", FRAMES)
def test_ply_read_back_by_gsply_equals_the_gaussians(files, result, t):
    d = gsply.plyread(str(files[0][t]))
    np.testing.assert_array_equal(d.means, result.gs_positions[t])
    np.testing.assert_allclose(np.exp(d.scales), result.gs_scales[t], rtol=1e-6)
    q = result.gs_quats_wxyz[t] / np.linalg.norm(result.gs_quats_wxyz[t], axis=1, keepdims=True)
    np.testing.assert_allclose(d.quats, q, atol=1e-7)  # gsply: wxyz, like the file
    np.testing.assert_allclose(_sigmoid(d.opacities), np.clip(result.gs_opacities, 1e-6, 1 - 1e-6),
                               atol=1e-6)  # fmt: skip
    np.testing.assert_allclose(d.sh0, result.gs_sh0, atol=1e-6)
    assert d.shN.shape == (result.n_gaussians, 0, 3)


def test_ply_with_45_rest_coefficients(result, tmp_path):
    p = write_splat_ply(result.static, result.frame(2), tmp_path / "deg3.ply", sh_degree=3)
    d = gsply.plyread(str(p))
    assert d.shN.shape == (result.n_gaussians, 15, 3) and not d.shN.any()
    np.testing.assert_array_equal(d.means, result.gs_positions[2])
    np.testing.assert_allclose(d.sh0, result.gs_sh0, atol=1e-6)


@pytest.mark.parametrize("t", FRAMES)
def test_spz_read_back_within_its_quantisation(files, result, t):
    d = gsply.read_spz(str(files[1][t]))
    N = result.n_gaussians
    assert d.means.shape == (N, 3)
    # positions: 24-bit fixed point, steps of 2^-12 m -> at most half a step off
    step = 2.0**-SPZ_FRACTIONAL_BITS
    assert np.abs(d.means - result.gs_positions[t]).max() <= 0.5 * step + 1e-7
    # log scales in steps of 1/16
    log_s = np.log(result.gs_scales[t].astype(np.float64))
    assert log_s.min() > -10 and log_s.max() < 5.9  # inside SPZ's range: no clipping
    assert np.abs(d.scales - log_s).max() <= 0.5 / 16 + 1e-6
    # opacity: 8 bits of the linear alpha
    assert np.abs(_sigmoid(d.opacities) - result.gs_opacities).max() <= 0.5 / 255 + 1e-6
    # colour: byte = sh0 * 0.15 * 255 + 127.5
    assert np.abs(d.sh0 - result.gs_sh0).max() <= 0.5 / (0.15 * 255) + 1e-6
    # rotations: smallest three, 9 bits over [-1/sqrt2, 1/sqrt2] each -> angle < 0.3 deg
    q = result.gs_quats_wxyz[t].astype(np.float64)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    dot = np.abs((d.quats.astype(np.float64) * q).sum(1))
    angle = np.degrees(2 * np.arccos(np.clip(dot, -1, 1)))
    assert angle.max() < 0.3, angle.max()


def test_spz_of_a_frame_differs_from_another_frame(files, result):
    a, b = (gsply.read_spz(str(files[1][t])) for t in FRAMES)
    moved = np.linalg.norm(result.gs_positions[3] - result.gs_positions[0], axis=1)
    assert moved.max() > 0.01
    np.testing.assert_allclose(np.linalg.norm(b.means - a.means, axis=1), moved, atol=3e-4)


def test_frames_name_the_time_codes(result, tmp_path):
    from pipeline.export import FrameStream

    stream = FrameStream(result.static, (result.frame(t) for t in (3, 1)), 2)
    paths = write_splat_sequence(stream, tmp_path, "ply", frames=[3, 1])
    assert [p.name for p in paths] == ["splats_0003.ply", "splats_0001.ply"]
    np.testing.assert_array_equal(gsply.plyread(str(paths[0])).means, result.gs_positions[3])


def test_bad_input_is_refused(result, tmp_path):
    s, f = result.static, result.frame(0)
    with pytest.raises(ExportError, match="must end in .ply"):
        write_splat_ply(s, f, tmp_path / "x.spz")
    with pytest.raises(ExportError, match="must end in .spz"):
        write_splat_spz(s, f, tmp_path / "x.ply")
    with pytest.raises(ExportError, match="sh_degree must be 0 or 3"):
        write_splat_ply(s, f, tmp_path / "x.ply", sh_degree=1)
    with pytest.raises(ExportError, match="fmt must be"):
        write_splat_sequence(result, tmp_path, "splat")
    with pytest.raises(ExportError, match="names 1 time codes"):
        write_splat_sequence(result, tmp_path, "ply", frames=[0])
    other = synthetic_result(n_frames=1, rings=5)
    with pytest.raises(ExportError, match="must have shape"):
        write_splat_ply(s, other.frame(0), tmp_path / "y.ply")
    assert not list(tmp_path.glob("*.partial*"))
