"""What a USD result holds beyond the mesh and splats: the displayColor material, default
values (frame 0), and the ARKit-safe USDZ (no splat prim) with its checks."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import zipfile
from pathlib import Path

import numpy as np
import pytest
from dm4d_export_examples import synthetic_result

from pipeline.conventions import crop_camera, reference_camera
from pipeline.export import (
    ExportError,
    arkit_problems,
    srgb_to_linear,
    validate_usd,
    write_usd,
    write_usdz_arkit,
)

T = 4
SUPPORT = Path(__file__).resolve().parents[2] / "support"


@pytest.fixture(scope="module")
def result():
    r = synthetic_result(n_frames=T)
    return dataclasses.replace(
        r, input_camera=crop_camera(reference_camera(64), 12, 3, 0.5, 180, 140)
    )


@pytest.fixture(scope="module")
def usdc(result, tmp_path_factory) -> Path:
    from pipeline.export import png_bytes

    out = tmp_path_factory.mktemp("scene") / "result.usdc"
    thumb = png_bytes(np.full((8, 8, 3), 0.5, np.float32))
    return write_usd(result, out, thumbnail=thumb, guide_points=True).path


def _stage(path: Path):
    from pxr import Usd

    return Usd.Stage.Open(str(path))


def test_material_reads_display_color_and_is_bound(usdc, result):
    from pxr import UsdGeom, UsdShade

    stage = _stage(usdc)
    mesh = stage.GetPrimAtPath("/Result/Mesh")
    material, _ = UsdShade.MaterialBindingAPI(mesh).ComputeBoundMaterial()
    assert material and str(material.GetPath()) == "/Result/Materials/VertexColor"
    assert mesh.HasAPI(UsdShade.MaterialBindingAPI)
    surface = material.ComputeSurfaceSource()[0]
    assert surface.GetShaderId() == "UsdPreviewSurface"
    src = surface.GetInput("diffuseColor").GetConnectedSource()
    reader = UsdShade.Shader(src[0].GetPrim())
    assert reader.GetShaderId() == "UsdPrimvarReader_float3"
    varname = reader.GetInput("varname").Get()
    assert varname == "displayColor"
    pv = UsdGeom.PrimvarsAPI(mesh).GetPrimvar(varname)
    np.testing.assert_allclose(np.asarray(pv.Get()), srgb_to_linear(result.vert_colors), atol=1e-6)


def test_default_values_are_frame_0(usdc, result):
    from pxr import UsdGeom, UsdVol

    stage = _stage(usdc)
    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Result/Mesh"))
    gs = UsdVol.ParticleField3DGaussianSplat(stage.GetPrimAtPath("/Result/Gaussians"))
    np.testing.assert_array_equal(np.asarray(mesh.GetPointsAttr().Get()), result.verts[0])
    np.testing.assert_array_equal(np.asarray(gs.GetPositionsAttr().Get()), result.gs_positions[0])
    np.testing.assert_array_equal(np.asarray(gs.GetScalesAttr().Get()), result.gs_scales[0])
    for attr in (mesh.GetNormalsAttr(), mesh.GetExtentAttr(), gs.GetOrientationsAttr(),
                 gs.GetExtentAttr()):  # fmt: skip
        assert attr.Get() is not None and attr.Get() == attr.Get(0)
        assert len(attr.GetTimeSamples()) == T
    # the time samples are still the frames (frame 2 is not frame 0)
    assert not np.array_equal(np.asarray(mesh.GetPointsAttr().Get(2)), result.verts[0])


def test_full_usd_passes_every_validator(usdc):
    assert [str(p) for p in validate_usd(usdc) if p.severity == "error"] == []


@pytest.fixture(scope="module")
def arkit(usdc) -> Path:
    return write_usdz_arkit(usdc)


def test_arkit_usdz_holds_mesh_material_animation_camera_no_splats(arkit, usdc, result):
    from pxr import UsdGeom, UsdShade

    assert arkit.name == "result_arkit.usdz" and arkit.parent == usdc.parent
    names = zipfile.ZipFile(arkit).namelist()
    assert names[0].endswith(".usdc") and "result_thumbnail.png" in names
    stage = _stage(arkit)
    assert str(stage.GetDefaultPrim().GetPath()) == "/Result"
    types = {str(p.GetPath()): p.GetTypeName() for p in stage.Traverse()}
    assert "/Result/Gaussians" not in types and "/Result/GaussianCentres" not in types
    assert set(types.values()) <= {"Xform", "Mesh", "Scope", "Material", "Shader", "Camera"}
    mesh = stage.GetPrimAtPath("/Result/Mesh")
    assert not [p for p in mesh.GetPropertyNames() if p.startswith("primvars:gs:")]
    pts = UsdGeom.Mesh(mesh).GetPointsAttr()
    assert list(pts.GetTimeSamples()) == [float(t) for t in range(T)]
    for t in range(T):
        np.testing.assert_array_equal(np.asarray(pts.Get(t)), result.verts[t])
    material, _ = UsdShade.MaterialBindingAPI(mesh).ComputeBoundMaterial()
    assert material
    assert stage.GetPrimAtPath("/Result/InputCamera").IsA(UsdGeom.Camera)
    assert stage.GetTimeCodesPerSecond() == result.fps
    # the full result is untouched
    assert _stage(usdc).GetPrimAtPath("/Result/Gaussians")
    assert not list(usdc.parent.glob("*.partial*"))


def test_arkit_usdz_passes_the_usdz_validators(arkit):
    from pipeline.export.usd.validate import _usd_validators

    assert [str(p) for p in _usd_validators(arkit, package=True) if p.severity == "error"] == []
    # usd-core 26 no longer ships the ARKit ComplianceChecker: the in-process check says so
    from pxr import UsdUtils

    if not hasattr(UsdUtils, "ComplianceChecker"):
        assert arkit_problems(arkit) is None


def _arkit_python() -> str | None:
    """A Python with a usd-core that still has ComplianceChecker (e.g. 24.11):
    DM4D_ARKIT_PYTHON (docs/results.md, "ARKit checks")."""
    exe = os.environ.get("DM4D_ARKIT_PYTHON")
    return exe if exe and Path(exe).is_file() else None


def _compliance(exe: str, path: Path) -> dict:
    script = SUPPORT / "dm4d_arkit_check.py"
    out = subprocess.run([exe, str(script), str(path)], capture_output=True, text=True,
                         timeout=300, check=True).stdout  # fmt: skip
    return json.loads(out.strip().splitlines()[-1])


_NO_SHADER_DEFS = "has invalid shader node.  (fails 'ShaderPropertyTypeConformanceChecker')"


def _control_material(path: Path) -> Path:
    """The smallest stage with a UsdPreviewSurface material: what a checker without
    shader definitions fails regardless of the file."""
    from pxr import Sdf, Usd, UsdGeom, UsdShade

    stage = Usd.Stage.CreateNew(str(path))
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    root = UsdGeom.Xform.Define(stage, "/Root")
    stage.SetDefaultPrim(root.GetPrim())
    material = UsdShade.Material.Define(stage, "/Root/M")
    shader = UsdShade.Shader.Define(stage, "/Root/M/S")
    shader.CreateIdAttr("UsdPreviewSurface")
    out = shader.CreateOutput("surface", Sdf.ValueTypeNames.Token)
    material.CreateSurfaceOutput().ConnectToSource(out)
    stage.Save()
    return path


def test_arkit_usdz_passes_the_arkit_compliance_checker(arkit, usdc, tmp_path):
    exe = _arkit_python()
    if exe is None:
        pytest.skip("set DM4D_ARKIT_PYTHON to a python with usd-core <= 25 (ComplianceChecker)")
    got = _compliance(exe, arkit)
    failed = got["failed"]
    if not got["shader_defs"]:
        # that usd-core cannot know UsdPreviewSurface: it fails any material so (shown on a
        # one-shader control file); UsdValidation's ShaderSdrCompliance (usd-core 26, with
        # the definitions) checks those shaders instead, in test_full_usd_passes...
        control = _compliance(exe, _control_material(tmp_path / "control.usda"))
        assert control["failed"] and all(_NO_SHADER_DEFS in f for f in control["failed"])
        failed = [f for f in failed if _NO_SHADER_DEFS not in f]
    assert got["errors"] == [] and failed == [], got
    # the checker does fail the full result (the splat prim), so it is really checking
    full = _compliance(exe, usdc)
    assert any("ParticleField3DGaussianSplat" in f for f in full["failed"]), full


def test_arkit_bad_input(tmp_path, usdc):
    with pytest.raises(ExportError, match="existing file"):
        write_usdz_arkit(tmp_path / "nothing.usdc")
    with pytest.raises(ExportError, match="must end in .usdz"):
        write_usdz_arkit(usdc, tmp_path / "x.usdc")
