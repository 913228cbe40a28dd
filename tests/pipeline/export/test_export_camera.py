"""The input camera: the crop record's map as a pinhole camera, and that camera in USD
(``/Result/InputCamera``) and glTF, each checked by projecting points through the file
format's own camera model (GfCamera's frustum, glTF's perspective matrix)."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pygltflib
import pytest
from dm4d_export_examples import OFF_CENTRE_CROP, off_centre_camera, project, synthetic_result

from pipeline.conventions import PinholeCamera, orbit_camera, reference_camera
from pipeline.export import (
    ExportError,
    camera_summary,
    describe_usd,
    gltf_camera,
    read_glb,
    read_usd,
    validate_usd,
    write_glb,
    write_usd,
)

CROP = OFF_CENTRE_CROP


@pytest.fixture(scope="module")
def camera() -> PinholeCamera:
    return off_centre_camera()


@pytest.fixture(scope="module")
def points() -> np.ndarray:
    return np.random.default_rng(3).uniform(-0.5, 0.5, (200, 3))


def test_crop_record_input_camera(camera, points):
    """The record's own pixel map (to_source) and its camera agree."""
    from pipeline.stages.artifacts import CropRecord

    rec = CropRecord(
        source_name="x.mp4", kind="video", decoder="opencv", source_width=160,
        source_height=90, n_source_frames=4, source_fps=12.0, fps=12.0,
        frame_indices=[0, 1, 2, 3], crop_x0=37, crop_y0=-9, crop_side=83, scale=64 / 83,
        resolution=64, mask_method="alpha",
    )  # fmt: skip
    cam = rec.input_camera()
    np.testing.assert_allclose(cam.K, camera.K)
    want = rec.to_source(project(reference_camera(64), points))
    np.testing.assert_allclose(project(cam, points), want, atol=1e-9)


@pytest.fixture(scope="module")
def result(camera):
    r = synthetic_result(n_frames=3)
    return dataclasses.replace(r, input_camera=camera)


@pytest.fixture(scope="module")
def usdc(result, tmp_path_factory) -> Path:
    return write_usd(result, tmp_path_factory.mktemp("cam") / "result.usdc").path


def test_usd_camera_round_trip(usdc, camera):
    got = read_usd(usdc).input_camera
    assert got is not None and (got.width, got.height) == (160, 90)
    np.testing.assert_allclose(got.K, camera.K, rtol=1e-6)  # USD stores floats
    np.testing.assert_allclose(got.viewmat, camera.viewmat, atol=1e-9)
    assert not [p for p in validate_usd(usdc) if p.severity == "error"]


def test_usd_camera_projects_like_k(usdc, camera, points):
    """GfCamera's own frustum (what usdview, Hydra and DCC importers use) puts every point
    on the pixel K/viewmat put it on."""
    from pxr import Gf, Usd, UsdGeom

    stage = Usd.Stage.Open(str(usdc))
    prim = stage.GetPrimAtPath("/Result/InputCamera")
    assert prim.IsA(UsdGeom.Camera)
    frustum = UsdGeom.Camera(prim).GetCamera(Usd.TimeCode.Default()).frustum
    M = frustum.ComputeViewMatrix() * frustum.ComputeProjectionMatrix()
    ndc = np.array([list(M.Transform(Gf.Vec3d(*map(float, p)))) for p in points])
    uv = np.stack([(ndc[:, 0] + 1) / 2 * 160, (1 - ndc[:, 1]) / 2 * 90], -1)
    np.testing.assert_allclose(uv, project(camera, points), atol=1e-3)


def test_describe_and_summary(usdc, camera):
    info = describe_usd(usdc)
    c = info["input_camera"]
    assert (c["width"], c["height"]) == (160, 90)
    np.testing.assert_allclose([c["cx"], c["cy"]], camera.K[:2, 2], rtol=1e-6)
    np.testing.assert_allclose(c["position"], [0, 0, 3.8], atol=1e-6)
    np.testing.assert_allclose(c["forward"], [0, 0, -1], atol=1e-9)
    f = camera.K[1, 1]
    assert c["fov_y_deg"] == pytest.approx(np.degrees(2 * np.arctan(45 / f)), rel=1e-6)
    assert info["material"] == "/Result/Materials/VertexColor"
    assert camera_summary(camera)["fx"] == pytest.approx(camera.K[0, 0])


def test_a_broken_camera_is_an_error(usdc, tmp_path):
    from pxr import Usd

    bad = tmp_path / "bad.usdc"
    shutil.copy(usdc, bad)
    stage = Usd.Stage.Open(str(bad))
    stage.GetPrimAtPath("/Result/InputCamera").GetAttribute("dm4d:imageWidth").Set(0)
    stage.Save()
    codes = [p.code for p in validate_usd(bad) if p.severity == "error"]
    assert codes == ["inputCamera"]
    with pytest.raises(ExportError, match="imageWidth"):
        read_usd(bad)
    assert describe_usd(bad)["input_camera"] is None  # the summary still works


def test_results_without_a_camera_have_none(tmp_path):
    path = write_usd(synthetic_result(n_frames=2), tmp_path / "r.usdc").path
    assert read_usd(path).input_camera is None
    assert describe_usd(path)["input_camera"] is None


def _gltf_pixels(g: pygltflib.GLTF2, pts: np.ndarray) -> np.ndarray:
    """Project through the GLB's camera node as a glTF viewer does (its perspective
    matrix, viewport renderSize), then cut the crop window of extras.dm4d."""
    node = next(n for n in g.nodes if n.camera is not None)
    cam = g.cameras[node.camera]
    p, ex = cam.perspective, cam.extras["dm4d"]
    c2w = np.array(node.matrix, dtype=np.float64).reshape(4, 4, order="F")
    w2c = np.linalg.inv(c2w)
    cam_pts = pts @ w2c[:3, :3].T + w2c[:3, 3]
    t = np.tan(p.yfov / 2)
    ndc_x = cam_pts[:, 0] / (-cam_pts[:, 2] * t * p.aspectRatio)
    ndc_y = cam_pts[:, 1] / (-cam_pts[:, 2] * t)
    rw, rh = ex["renderSize"]
    u = (ndc_x + 1) / 2 * rw - ex["cropOrigin"][0]
    v = (1 - ndc_y) / 2 * rh - ex["cropOrigin"][1]
    return np.stack([u, v], -1)


def test_glb_camera_reproduces_the_input_pixels(result, camera, points, tmp_path):
    glb = write_glb(result, tmp_path / "r.glb")
    g = pygltflib.GLTF2().load_binary(str(glb.path))
    assert [n.name for n in g.nodes] == ["Result", "InputCamera"]
    assert g.scenes[0].nodes == [0, 1] and g.cameras[0].type == "perspective"
    np.testing.assert_allclose(_gltf_pixels(g, points), project(camera, points), atol=1e-6)
    # the morph-target animation is unchanged
    assert glb.n_targets == 2
    np.testing.assert_allclose(read_glb(glb.path).verts, result.verts, atol=1e-6)
    # a centred camera needs no widening
    orbit = orbit_camera(0, 0, resolution=(80, 60))
    persp, _, extras = gltf_camera(PinholeCamera(orbit.viewmat, orbit.K, 80, 60))
    assert extras["renderSize"] == [80, 60] and extras["cropOrigin"] == [0, 0]
    assert persp["yfov"] == pytest.approx(np.radians(20.0))


def _gltf_validator() -> Path | None:
    """A gltf-validator npm package (DM4D_GLTF_VALIDATOR = its node_modules folder)."""
    folder = os.environ.get("DM4D_GLTF_VALIDATOR")
    if not folder or not shutil.which("node"):
        return None
    p = Path(folder)
    return p if (p / "gltf-validator").is_dir() else None


@pytest.mark.parametrize("with_camera", [True, False])
def test_glb_passes_the_khronos_validator(result, tmp_path, with_camera):
    modules = _gltf_validator()
    if modules is None:
        pytest.skip("set DM4D_GLTF_VALIDATOR to a node_modules with gltf-validator")
    r = result if with_camera else dataclasses.replace(result, input_camera=None)
    glb = write_glb(r, tmp_path / "r.glb").path
    script = (
        "const v=require('gltf-validator');const fs=require('fs');"
        "v.validateBytes(new Uint8Array(fs.readFileSync(process.argv[1])))"
        ".then(r=>console.log(JSON.stringify(r.issues)))"
    )
    out = subprocess.run(
        ["node", "-e", script, str(glb)], capture_output=True, text=True, timeout=120,
        env={**os.environ, "NODE_PATH": str(modules)}, check=True,
    ).stdout  # fmt: skip
    issues = json.loads(out)
    counts = [issues[k] for k in ("numErrors", "numWarnings", "numInfos", "numHints")]
    assert counts == [0, 0, 0, 0], issues["messages"]
