"""The export stage on a tiny real job (synth clip -> preprocess ... dynamic -> export):
the files hold exactly the dynamic stage's model, and everything opens."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.conventions.rotations import quat_multiply
from pipeline.export import (
    face_frames_wxyz,
    linear_to_srgb,
    quats_from_vt,
    read_glb,
    read_mp4,
    sh0_to_rgb,
    validate_usd,
)
from pipeline.geometry.binding import surface_gaussians_to_gaussians
from pipeline.runner import CollectingSink, StageInterrupted, run_stage
from pipeline.stages import dynamic, export, preprocess, refine


@pytest.fixture(scope="session")
def job(export_job) -> Path:
    return export_job


@pytest.fixture(scope="session")
def dyn(job):
    return dynamic.load(job / "dynamic")


@pytest.fixture(scope="session")
def stage(job):
    from pxr import Usd

    return Usd.Stage.Open(str(job / "export" / "result.usdc"))


def _mesh_and_splats(stage):
    from pxr import UsdGeom, UsdVol

    mesh = UsdGeom.Mesh(stage.GetPrimAtPath("/Result/Mesh"))
    gs = UsdVol.ParticleField3DGaussianSplat(stage.GetPrimAtPath("/Result/Gaussians"))
    return mesh, gs


def test_files_and_metrics(job, dyn):
    out = job / "export"
    res = export.load(out)
    for p in (res.usdc, res.usdz, res.glb, res.preview, res.poster):
        assert p is not None and p.is_file() and p.stat().st_size > 0
    assert not list(out.glob("*.partial*"))
    m = res.metrics
    T, V = dyn.verts.shape[:2]
    assert (m["frames"], m["vertices"], m["gaussians"]) == (T, V, dyn.gs_means.shape[1])
    assert m["faces"] == dyn.rest_mesh.faces.shape[0]
    for name, size in m["files"].items():
        assert (out / name).stat().st_size == size
    assert m["validation"]["errors"] == 0
    assert m["gs_means_binding_max_dev"] < 1e-6
    assert m["stages"]["dynamic"]["ref_psnr_mean"] == pytest.approx(dyn.metrics["ref_psnr_mean"])
    assert m["stages"]["refine"]["ref_psnr"] == refine.load(job / "refine").metrics["ref_psnr"]
    # the preview's reference renders are the dynamic stage's model seen from its camera
    np.testing.assert_allclose(m["preview"]["ref_psnr"], dyn.metrics["ref_psnr"], atol=2e-3)
    manifest = json.loads((out / "manifest.json").read_text())
    assert set(manifest["input_hashes"]) == {"input", "preprocess", "refine", "dynamic"}


def test_new_formats_input_camera_arkit_splats(job, dyn):
    """The export folder also holds the ARKit usdz and frame 0's splats (PLY, SPZ), listed
    in metrics; the result carries the preprocess crop's input camera."""
    import gsply

    from pipeline.export import read_usd

    out = job / "export"
    m = export.load(out).metrics
    for name in ("result_arkit.usdz", "result_splats.ply", "result_splats.spz"):
        assert m["files"][name] == (out / name).stat().st_size > 0
    r = read_usd(out / "result.usdc")
    rec = preprocess.load(job / "preprocess").record
    np.testing.assert_allclose(r.input_camera.K, rec.input_camera().K, rtol=1e-6)
    assert (r.input_camera.width, r.input_camera.height) == (rec.source_width, rec.source_height)
    d = gsply.plyread(str(out / "result_splats.ply"))
    np.testing.assert_array_equal(d.means, r.gs_positions[0])
    np.testing.assert_allclose(np.exp(d.scales), r.gs_scales[0], rtol=1e-6)


def test_usd_mesh_samples_are_the_dynamic_vertices(stage, dyn):
    mesh, _ = _mesh_and_splats(stage)
    T = dyn.verts.shape[0]
    assert list(mesh.GetPointsAttr().GetTimeSamples()) == [float(t) for t in range(T)]
    for t in range(T):
        pts = np.asarray(mesh.GetPointsAttr().Get(t))
        assert np.abs(pts - dyn.verts[t]).max() <= 1e-6
    faces = np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    np.testing.assert_array_equal(faces, dyn.rest_mesh.faces.numpy())
    assert stage.GetTimeCodesPerSecond() == pytest.approx(dyn.fps)
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0, T - 1)


def test_usd_gaussians_follow_the_stored_binding(stage, dyn):
    mesh, gs = _mesh_and_splats(stage)
    prim = gs.GetPrim()
    faces = np.asarray(mesh.GetFaceVertexIndicesAttr().Get()).reshape(-1, 3)
    fi = np.asarray(prim.GetAttribute("dm4d:binding:faceIndex").Get())
    bary = np.asarray(prim.GetAttribute("dm4d:binding:barycentrics").Get(), dtype=np.float64)
    # the tiny job's Gaussians are face-sorted already, so the order is the dynamic stage's
    np.testing.assert_array_equal(fi, dyn.gaussians.face_index.numpy())
    tri = faces[fi]
    for t in range(dyn.verts.shape[0]):
        pts = np.asarray(mesh.GetPointsAttr().Get(t), dtype=np.float64)
        rec = (pts[tri] * bary[:, :, None]).sum(1)
        pos = np.asarray(gs.GetPositionsAttr().Get(t))
        assert np.abs(rec - pos).max() < 1e-6
        assert np.abs(pos - dyn.gs_means[t]).max() <= 1e-6
        q = quats_from_vt(gs.GetOrientationsAttr().Get(t)).astype(np.float64)
        assert np.abs(np.linalg.norm(q, axis=1) - 1).max() < 1e-6
        assert np.abs(np.abs((q * dyn.gs_quats_wxyz[t]).sum(1)) - 1).max() < 1e-5
        np.testing.assert_allclose(np.asarray(gs.GetScalesAttr().Get(t)), dyn.gs_scales[t])
    assert validate_usd(Path(stage.GetRootLayer().realPath)) == []


def test_local_binding_is_relative_to_the_pipeline_face_frame(stage, dyn):
    """q_face(rest) ⊗ localOrientation and localScales rebuild the refine stage's rest
    Gaussians (pipeline.geometry.binding) exactly."""
    _, gs = _mesh_and_splats(stage)
    prim = gs.GetPrim()
    lq = quats_from_vt(prim.GetAttribute("dm4d:binding:localOrientations").Get())
    ls = np.asarray(prim.GetAttribute("dm4d:binding:localScales").Get())
    rest = dyn.rest_mesh
    g0 = surface_gaussians_to_gaussians(rest.verts.double(), rest.faces, dyn.gaussians)
    qf = face_frames_wxyz(rest.verts.double().numpy(), rest.faces.numpy())
    qf = qf[dyn.gaussians.face_index.numpy()]
    world = quat_multiply(torch.from_numpy(qf), torch.from_numpy(lq.astype(np.float64))).numpy()
    assert np.abs(np.abs((world * g0.quats_wxyz.numpy()).sum(1)) - 1).max() < 1e-6
    np.testing.assert_allclose(ls, g0.scales.numpy(), rtol=1e-6)


def test_usd_colours_and_provenance(stage, dyn, job):
    mesh, gs = _mesh_and_splats(stage)
    disp = np.asarray(mesh.GetDisplayColorPrimvar().Get())
    np.testing.assert_allclose(linear_to_srgb(disp), dyn.rest_mesh.vert_colors.numpy(), atol=1e-4)
    sh = np.asarray(gs.GetRadianceSphericalHarmonicsCoefficientsAttr().Get())
    np.testing.assert_allclose(sh0_to_rgb(sh), dyn.gs_colors, atol=1e-6)
    np.testing.assert_allclose(np.asarray(gs.GetOpacitiesAttr().Get()), dyn.gs_opacities)
    prov = json.loads(stage.GetRootLayer().customLayerData["dm4d"]["provenanceJson"])
    src = job / "input" / "ref.mp4"
    assert prov["job_id"] == job.name
    assert prov["input"] == {
        "name": "ref.mp4",
        "sha256": hashlib.sha256(src.read_bytes()).hexdigest(),
    }
    assert prov["config"] == json.loads((job / "config.json").read_text())
    manifest = json.loads((job / "export" / "manifest.json").read_text())
    assert prov["code_version"] == manifest["code_version"]
    assert prov["stage_config_hashes"]["export"] == manifest["config_hash"]


def test_glb_holds_the_same_animation(job, stage):
    import trimesh

    mesh, _ = _mesh_and_splats(stage)
    anim = read_glb(job / "export" / "result.glb")  # pygltflib
    T = len(mesh.GetPointsAttr().GetTimeSamples())
    assert anim.verts.shape[0] == T
    for t in range(T):
        assert np.abs(anim.verts[t] - np.asarray(mesh.GetPointsAttr().Get(t))).max() < 1e-6
    assert anim.times == pytest.approx(np.arange(T) / stage.GetTimeCodesPerSecond())
    scene = trimesh.load(job / "export" / "result.glb", process=False)  # an independent reader
    (geom,) = scene.geometry.values()
    np.testing.assert_allclose(geom.vertices, np.asarray(mesh.GetPointsAttr().Get(0)), atol=1e-6)
    assert len(geom.faces) == len(anim.faces)


def test_preview_is_h264_reference_beside_input_then_turntable(job, dyn, export_job_helpers):
    import cv2

    ej = export_job_helpers
    frames, codec, fps = read_mp4(job / "export" / "preview.mp4")
    T, R = dyn.verts.shape[0], ej.RES
    assert codec == "h264" and fps == pytest.approx(dyn.fps)
    assert frames.shape == (T + ej.TURNTABLE, R, 2 * R + export.PREVIEW_GAP, 3)
    pre = preprocess.load(job / "preprocess")
    for t in range(T):
        ref = cv2.imread(str(job / "dynamic" / "ref_render" / f"frame_{t:04d}.png"))[..., ::-1]
        left = frames[t, :, :R].astype(np.float64)
        right = frames[t, :, R + export.PREVIEW_GAP :].astype(np.float64)
        mse_l = np.mean((left - ref) ** 2)
        mse_r = np.mean((right - np.round(pre.frames.rgb[t] * 255)) ** 2)
        assert 10 * np.log10(255**2 / mse_l) > 28  # H.264 of a 64 px frame
        assert 10 * np.log10(255**2 / mse_r) > 28
    # the turntable turns: its first and middle frames differ, both show the object
    tt = frames[T:].astype(np.float64)
    assert (tt.min(-1) < 200).mean(axis=(1, 2)).min() > 0.02
    assert np.abs(tt[0] - tt[len(tt) // 2]).mean() > 2.0


def test_turntable_schedule():
    s = export.turntable_schedule(8, 4)
    assert [a for a, _ in s] == [45.0 * k for k in range(8)]
    assert [t for _, t in s] == [0, 0, 1, 1, 2, 2, 3, 3]
    assert [t for _, t in export.turntable_schedule(3, 9)] == [0, 3, 6]


def test_rerun_is_skipped_and_interrupt_restarts(job, tmp_path, export_job_helpers):
    import shutil

    cfg = export_job_helpers.tiny_config()
    sink = CollectingSink()
    run_stage(job, "export", cfg, sink=sink)
    assert sink.finished[-1][:2] == ("export", True)
    # an interrupted export leaves no final files behind and the next run completes
    copy = tmp_path / job.name
    shutil.copytree(job, copy, ignore=shutil.ignore_patterns("export"))
    calls = {"n": 0}

    def stop() -> bool:
        calls["n"] += 1
        return calls["n"] > 3

    with pytest.raises(StageInterrupted):
        run_stage(copy, "export", cfg, should_stop=stop)
    assert not (copy / "export" / "result.usdc").exists()
    assert not (copy / "export" / "manifest.json").exists()
    sink = CollectingSink()
    run_stage(copy, "export", cfg.with_overrides(["export.preview=false"]), sink=sink)
    res = export.load(copy / "export")
    assert res.preview is None and res.usdc.is_file() and res.glb is not None
    assert sink.reports and sink.reports[-1].step == sink.reports[-1].total
    # other settings: files of the earlier run do not linger as this run's output
    lean = ["export.preview=false", "export.glb=false", "export.mesh_sequence=ply"]
    run_stage(copy, "export", cfg.with_overrides(lean))
    res = export.load(copy / "export")
    assert res.glb is None and not (copy / "export" / "result.glb").exists()
    no_usdz = cfg.with_overrides([*lean, "export.usdz=false"])
    run_stage(copy, "export", no_usdz)
    assert not (copy / "export" / "result_arkit.usdz").exists()
    assert [p.name for p in res.mesh_sequence] == [f"frame_{t:04d}.ply" for t in range(4)]
    assert res.metrics["files"]["frames"] == sum(p.stat().st_size for p in res.mesh_sequence)


def test_invalid_dynamic_output_fails_the_export(dyn):
    verts = dyn.verts.copy()
    verts[1, 3, 0] = np.nan
    bad = dataclasses.replace(dyn, verts=verts)
    with pytest.raises(export.ExportFailed) as exc:
        export.build_result(bad, {})
    assert exc.value.code == "export_failed" and "verts" in exc.value.message
