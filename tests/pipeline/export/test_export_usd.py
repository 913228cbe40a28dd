"""USD result files: layout, round trip, validation, corruption, streaming, usdz."""

from __future__ import annotations

import json
import shutil
import zipfile

import numpy as np
import pytest
from dm4d_export_examples import synthetic_result, synthetic_stream
from pxr import Gf, Sdf, Usd, UsdGeom, UsdMedia, UsdVol, Vt

from pipeline.export import (
    ExportError,
    FrameStream,
    ResultFrame,
    open_usd,
    png_bytes,
    quats_from_vt,
    quats_to_vt,
    read_usd,
    srgb_to_linear,
    validate_usd,
    write_usd,
    write_usdz,
)
from pipeline.export.usd import (
    ATTR_BARYCENTRICS,
    ATTR_FACE_INDEX,
    ATTR_LOCAL_QUATS,
    GAUSSIANS_PATH,
    GUIDE_PATH,
    MESH_PATH,
    REL_MESH,
)

T = 5


@pytest.fixture(scope="module")
def result():
    return synthetic_result(n_frames=T, fps=24.0)


@pytest.fixture(scope="module")
def written(result, tmp_path_factory):
    d = tmp_path_factory.mktemp("usd")
    thumb = png_bytes(np.full((8, 10, 3), 0.25, np.float32))
    return write_usd(result, d / "result.usdc", thumbnail=thumb, guide_points=True)


@pytest.fixture(scope="module")
def stage(written):
    return Usd.Stage.Open(str(written.path))


def test_writes_final_file_only(written):
    d = written.path.parent
    assert sorted(p.name for p in d.iterdir()) == ["result.usdc", "result_thumbnail.png"]
    assert written.n_frames == T and written.size_bytes == written.path.stat().st_size
    assert written.warnings == ()


def test_stage_metadata(stage, result):
    assert stage.GetDefaultPrim().GetPath() == Sdf.Path("/Result")
    assert Usd.ModelAPI(stage.GetDefaultPrim()).GetKind() == "component"
    assert UsdGeom.GetStageUpAxis(stage) == "Y"
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == 24.0 and stage.GetFramesPerSecond() == 24.0
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, T - 1.0)
    data = stage.GetRootLayer().customLayerData["dm4d"]
    assert json.loads(data["provenanceJson"]) == result.provenance
    assert data["provenance"]["parameters"]["per_face"] == 6
    assert data["formatVersion"] == 1


def test_mesh_time_samples_match_input(stage, result):
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(MESH_PATH))
    assert mesh.GetSubdivisionSchemeAttr().Get() == "none"
    assert mesh.GetPointsAttr().GetTimeSamples() == [float(t) for t in range(T)]
    assert mesh.GetNormalsInterpolation() == "vertex"
    for t in range(T):
        pts = np.asarray(mesh.GetPointsAttr().Get(t))
        assert np.abs(pts - result.verts[t]).max() <= 1e-6
        ext = np.asarray(mesh.GetExtentAttr().Get(t))
        np.testing.assert_allclose(ext, [result.verts[t].min(0), result.verts[t].max(0)])
        n = np.asarray(mesh.GetNormalsAttr().Get(t))
        np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-5)
    # displayColor is linear (USD's convention) from the sRGB vertex colours
    col = np.asarray(mesh.GetDisplayColorPrimvar().Get())
    np.testing.assert_allclose(col, srgb_to_linear(result.vert_colors), atol=1e-7)
    pv = UsdGeom.PrimvarsAPI(mesh)
    off, cnt = pv.GetPrimvar("gs:gaussianOffset"), pv.GetPrimvar("gs:gaussianCount")
    assert off.GetInterpolation() == cnt.GetInterpolation() == "uniform"
    np.testing.assert_array_equal(np.asarray(cnt.Get()), np.full(result.n_faces, 6))
    np.testing.assert_array_equal(np.asarray(off.Get()), 6 * np.arange(result.n_faces))


def test_gaussian_positions_follow_the_stored_binding(stage, result):
    prim = stage.GetPrimAtPath(GAUSSIANS_PATH)
    gs = UsdVol.ParticleField3DGaussianSplat(prim)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(MESH_PATH))
    faces = np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    fi = np.asarray(prim.GetAttribute(ATTR_FACE_INDEX).Get())
    bary = np.asarray(prim.GetAttribute(ATTR_BARYCENTRICS).Get()).astype(np.float64)
    assert [str(p) for p in prim.GetRelationship(REL_MESH).GetTargets()] == [MESH_PATH]
    assert gs.GetPositionsAttr().GetTimeSamples() == [float(t) for t in range(T)]
    for t in range(T):
        pts = np.asarray(mesh.GetPointsAttr().Get(t)).astype(np.float64)
        rec = np.einsum("nk,nkd->nd", bary, pts[faces[fi]])
        stored = np.asarray(gs.GetPositionsAttr().Get(t))
        assert np.abs(rec - stored).max() < 1e-6
    assert gs.GetRadianceSphericalHarmonicsDegreeAttr().Get() == 0
    sh = np.asarray(gs.GetRadianceSphericalHarmonicsCoefficientsAttr().Get())
    np.testing.assert_array_equal(sh, result.gs_sh0)
    np.testing.assert_array_equal(np.asarray(gs.GetOpacitiesAttr().Get()), result.gs_opacities)
    assert not gs.GetOpacitiesAttr().GetTimeSamples()  # static


def test_quaternions_unit_and_wxyz_round_trip(stage, result):
    gs = UsdVol.ParticleField3DGaussianSplat(stage.GetPrimAtPath(GAUSSIANS_PATH))
    for t in (0, T - 1):
        vt = gs.GetOrientationsAttr().Get(t)
        first = vt[0]  # a Gf.Quatf: (real, imaginary) = (w, (x, y, z))
        w, x, y, z = result.gs_quats_wxyz[t, 0]
        assert first.GetReal() == pytest.approx(w) and tuple(first.GetImaginary()) == pytest.approx(
            (x, y, z)
        )
        q = quats_from_vt(vt)
        np.testing.assert_array_equal(q, result.gs_quats_wxyz[t])
        np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-6)
    local = stage.GetPrimAtPath(GAUSSIANS_PATH).GetAttribute(ATTR_LOCAL_QUATS).Get()
    np.testing.assert_array_equal(quats_from_vt(local), result.gs_local_quat_wxyz)


def test_quat_boundary_against_gf():
    q = np.array([[0.9, 0.1, 0.2, 0.3742]], np.float32)
    q /= np.linalg.norm(q)
    vt = quats_to_vt(q)
    gf = Gf.Quatf(float(q[0, 0]), Gf.Vec3f(*map(float, q[0, 1:])))
    assert vt[0] == gf
    assert Vt.QuatfArray([gf]) == vt
    np.testing.assert_array_equal(quats_from_vt(Vt.QuatfArray([gf])), q)


def test_read_back_equals_input(written, result):
    back = read_usd(written.path)
    for name in (
        "faces",
        "gs_face_index",
        "gs_barycentrics",
        "gs_local_quat_wxyz",
        "gs_local_scales",
    ):
        np.testing.assert_array_equal(getattr(back, name), getattr(result, name), err_msg=name)
    for name in ("verts", "gs_positions", "gs_quats_wxyz", "gs_scales", "gs_opacities", "gs_sh0"):
        np.testing.assert_array_equal(getattr(back, name), getattr(result, name), err_msg=name)
    np.testing.assert_allclose(back.vert_colors, result.vert_colors, atol=2e-6)
    assert back.fps == 24.0 and back.provenance == result.provenance


def test_validation_is_clean_and_runs_usd_validators(written):
    assert validate_usd(written.path) == []
    from pxr import UsdValidation

    assert len(UsdValidation.ValidationRegistry().GetOrLoadAllValidators()) > 10


def test_thumbnail_and_guide_points(stage, written):
    th = UsdMedia.AssetPreviewsAPI(stage.GetDefaultPrim()).GetDefaultThumbnails()
    assert th.defaultImage.path == "./result_thumbnail.png"
    assert (written.path.parent / "result_thumbnail.png").read_bytes().startswith(b"\x89PNG")
    guide = UsdGeom.Points(stage.GetPrimAtPath(GUIDE_PATH))
    assert guide.GetPurposeAttr().Get() == "guide"
    gs = UsdVol.ParticleField3DGaussianSplat(stage.GetPrimAtPath(GAUSSIANS_PATH))
    assert guide.GetPointsAttr().Get(2) == gs.GetPositionsAttr().Get(2)


def test_usdz_packages_layer_and_thumbnail(written, tmp_path):
    src = tmp_path / "result.usdc"
    shutil.copy(written.path, src)
    shutil.copy(written.path.parent / "result_thumbnail.png", tmp_path)
    z = write_usdz(src)
    assert z == tmp_path / "result.usdz" and not (tmp_path / "result.partial.usdz").exists()
    names = zipfile.ZipFile(z).namelist()
    assert names[0] == "result.usdc" and "result_thumbnail.png" in names
    stage = Usd.Stage.Open(str(z))
    th = UsdMedia.AssetPreviewsAPI(stage.GetDefaultPrim()).GetDefaultThumbnails()
    assert th.defaultImage.resolvedPath.endswith("result.usdz[result_thumbnail.png]")
    assert validate_usd(z) == []
    assert np.asarray(
        UsdGeom.Mesh(stage.GetPrimAtPath(MESH_PATH)).GetPointsAttr().Get(3)
    ).shape == (96, 3)


# ------------------------------------------------------------------ corruption


def _corrupt(src, dst, edit):
    shutil.copy(src, dst)
    shutil.copy(src.parent / "result_thumbnail.png", dst.parent)  # keep the reference resolvable
    layer = Sdf.Layer.FindOrOpen(str(dst))
    edit(layer)
    layer.Save()
    return dst


def _codes(problems):
    return {(p.code, p.severity) for p in problems}


def test_short_points_array_is_caught(written, tmp_path):
    def edit(layer):
        spec = layer.GetAttributeAtPath(f"{MESH_PATH}.points")
        pts = np.asarray(layer.QueryTimeSample(spec.path, 3))[:-4]
        layer.SetTimeSample(spec.path, 3, Vt.Vec3fArray.FromNumpy(pts))

    probs = validate_usd(_corrupt(written.path, tmp_path / "short.usdc", edit))
    msgs = [p.message for p in probs if p.severity == "error"]
    assert any("points length != V=96" in m and "[3]" in m for m in msgs), msgs


def test_nan_positions_are_caught(written, tmp_path):
    def edit(layer):
        path = Sdf.Path(f"{GAUSSIANS_PATH}.positions")
        pos = np.asarray(layer.QueryTimeSample(path, 1)).copy()
        pos[5, 0] = np.nan
        layer.SetTimeSample(path, 1, Vt.Vec3fArray.FromNumpy(pos))

    probs = validate_usd(_corrupt(written.path, tmp_path / "nan.usdc", edit))
    assert any("positions not N=1152 finite" in p.message and "[1]" in p.message for p in probs)
    with pytest.raises(ExportError, match="time code 1"):
        read_usd(tmp_path / "nan.usdc")


def test_missing_time_sample_and_bad_runs_are_caught(written, tmp_path):
    def edit(layer):
        layer.EraseTimeSample(Sdf.Path(f"{GAUSSIANS_PATH}.scales"), 2)
        path = Sdf.Path(f"{MESH_PATH}.primvars:gs:gaussianCount")
        cnt = np.asarray(layer.GetAttributeAtPath(path).default).copy()
        cnt[0] += 1
        layer.GetAttributeAtPath(path).default = Vt.IntArray.FromNumpy(cnt)

    probs = validate_usd(_corrupt(written.path, tmp_path / "gap.usdc", edit))
    msgs = " | ".join(p.message for p in probs)
    assert "scales has 4 time samples, points have 5" in msgs
    assert "disagree with dm4d:binding:faceIndex" in msgs


def test_moved_gaussians_off_the_mesh_are_caught(written, tmp_path):
    def edit(layer):
        path = Sdf.Path(f"{GAUSSIANS_PATH}.positions")
        pos = np.asarray(layer.QueryTimeSample(path, 4)).copy()
        pos[100] += 0.01
        layer.SetTimeSample(path, 4, Vt.Vec3fArray.FromNumpy(pos))

    probs = validate_usd(_corrupt(written.path, tmp_path / "off.usdc", edit))
    assert any("positions off the bound mesh" in p.message and "[4]" in p.message for p in probs)
    assert validate_usd(tmp_path / "off.usdc", check_binding=False) == []


def test_truncated_and_metadata_damage_are_caught(written, tmp_path):
    data = written.path.read_bytes()
    (tmp_path / "trunc.usdc").write_bytes(data[: len(data) // 2])
    probs = validate_usd(tmp_path / "trunc.usdc")
    assert ("unreadable", "error") in _codes(probs)

    def edit(layer):
        layer.defaultPrim = ""
        layer.pseudoRoot.SetInfo("upAxis", "Z")

    probs = validate_usd(_corrupt(written.path, tmp_path / "meta.usdc", edit))
    codes = _codes(probs)
    assert ("defaultPrim", "error") in codes and ("upAxis", "error") in codes
    # OpenUSD's own validator agrees about the missing default prim
    assert any(p.source == "usdValidation" and p.code == "MissingDefaultPrim" for p in probs)


# ------------------------------------------------------------------ writer behaviour


def test_writer_fails_loudly_and_keeps_no_final_file(result, tmp_path):
    def frames():
        for t, f in enumerate(result.frames()):
            pos = f.gs_positions + (0.02 if t == 2 else 0.0)  # off the binding at frame 2
            yield ResultFrame(f.verts, pos, f.gs_quats_wxyz, f.gs_scales)

    with pytest.raises(ExportError, match=r"(?s)failed validation.*off the bound mesh.*\[2\]"):
        write_usd(FrameStream(result.static, frames(), T), tmp_path / "bad.usdc")
    assert not (tmp_path / "bad.usdc").exists() and (tmp_path / "bad.partial.usdc").exists()
    ok = write_usd(
        FrameStream(result.static, frames(), T), tmp_path / "bad.usdc", check_binding=False
    )
    assert ok.path.exists() and not (tmp_path / "bad.partial.usdc").exists()
    with pytest.raises(ExportError, match="must end in one of"):
        write_usd(result, tmp_path / "x.usda")
    with pytest.raises(ExportError, match="source must be an AnimatedResult or a FrameStream"):
        write_usd([1, 2], tmp_path / "x.usdc")


def test_streamed_write_equals_in_memory_write(result, tmp_path):
    stream = synthetic_stream(n_frames=T, fps=24.0)
    w = write_usd(stream, tmp_path / "s.usdc", save_every=2)
    back = open_usd(w.path)
    assert back.n_frames == T
    for t, f in enumerate(back.checked()):
        np.testing.assert_array_equal(f.verts, result.verts[t])
        np.testing.assert_array_equal(f.gs_quats_wxyz, result.gs_quats_wxyz[t])


def test_overwrite_replaces_open_layer(result, tmp_path):
    p = tmp_path / "r.usdc"
    write_usd(synthetic_result(n_frames=2), p)
    held = Usd.Stage.Open(str(p))  # keeps the old layer alive in the registry
    write_usd(result, p)
    assert Usd.Stage.Open(str(p)).GetEndTimeCode() == T - 1
    assert held.GetEndTimeCode() == T - 1  # reloaded, not stale


def test_single_frame_result(tmp_path):
    r = synthetic_result(n_frames=1)
    w = write_usd(r, tmp_path / "one.usdc")
    stage = Usd.Stage.Open(str(w.path))
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, 0.0)
    np.testing.assert_array_equal(read_usd(w.path).verts, r.verts)


def test_short_stream_fails_and_leaves_no_final_file(result, tmp_path):
    stream = FrameStream(result.static, list(result.frames())[:3], n_frames=T)
    with pytest.raises(ExportError, match="yielded 3 frames, expected 5"):
        write_usd(stream, tmp_path / "short.usdc")
    assert not (tmp_path / "short.usdc").exists()


def test_rewrite_while_a_failed_partial_layer_is_still_open(result, tmp_path):
    write_usd(synthetic_result(n_frames=2), tmp_path / "a.usdc")
    partial = tmp_path / "a.partial.usdc"
    held = Usd.Stage.CreateNew(str(partial))  # as if a failed write's traceback kept it
    UsdGeom.Xform.Define(held, "/Stale")
    held.Save()
    w = write_usd(result, tmp_path / "a.usdc")
    assert not partial.exists() and validate_usd(w.path) == []
    assert not Usd.Stage.Open(str(w.path)).GetPrimAtPath("/Stale")
