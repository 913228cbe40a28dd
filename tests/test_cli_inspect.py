"""``dm4d inspect``: counts, bounds, time range, provenance and validation of a result;
``dm4d export``: OBJ/PLY/GLB/USDZ conversions of it."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from pipeline.cli import main


@pytest.fixture(scope="session")
def job(export_job) -> Path:
    return export_job


@pytest.fixture(scope="session")
def dyn(job):
    from pipeline.stages import dynamic

    return dynamic.load(job / "dynamic")


def test_help(capsys):
    with pytest.raises(SystemExit) as e:
        main(["inspect", "--help"])
    assert e.value.code == 0
    out = capsys.readouterr().out
    for word in ("RESULT", "--json", "--no-validate", "provenance", "exit codes", "UsdValidation"):
        assert word in out


def test_text_report_has_the_counts(job, dyn, capsys):
    assert main(["inspect", str(job)]) == 0
    out = capsys.readouterr().out
    T, V = dyn.verts.shape[:2]
    F, N = dyn.rest_mesh.faces.shape[0], dyn.gs_means.shape[1]
    assert f"frames:      {T} at {dyn.fps:g} fps (time codes 0-{T - 1}" in out
    assert f"vertices:    {V}\n" in out
    assert f"faces:       {F}\n" in out
    assert f"gaussians:   {N} (SH degree 0)" in out
    assert f"job id:      {job.name}" in out
    assert "input:       ref.mp4 (sha256 " in out
    assert "validation:  valid (0 errors" in out


def test_json_report(job, dyn, capsys):
    assert main(["inspect", str(job / "export" / "result.usdz"), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    T, V = dyn.verts.shape[:2]
    assert (info["frames"], info["vertices"], info["gaussians"]) == (T, V, dyn.gs_means.shape[1])
    assert info["faces"] == dyn.rest_mesh.faces.shape[0]
    assert info["fps"] == pytest.approx(dyn.fps)
    assert info["duration_s"] == pytest.approx((T - 1) / dyn.fps)
    assert (info["start_time_code"], info["end_time_code"]) == (0, T - 1)
    lo, hi = np.array(info["bounds"])
    flat = dyn.verts.reshape(-1, 3)
    np.testing.assert_allclose(lo, flat.min(0), atol=1e-6)
    np.testing.assert_allclose(hi, flat.max(0), atol=1e-6)
    assert (np.array(info["splat_bounds"][0]) <= lo).all()
    src = job / "input" / "ref.mp4"
    assert info["provenance"]["input"]["sha256"] == hashlib.sha256(src.read_bytes()).hexdigest()
    assert info["provenance"]["job_id"] == job.name
    assert info["validation"] == {"checked": True, "valid": True, "errors": [], "warnings": []}
    assert info["up_axis"] == "Y" and info["thumbnail"] == "./result_thumbnail.png"


def test_corrupted_file_is_reported_invalid(job, tmp_path, capsys):
    from pxr import Usd, UsdGeom, Vt

    bad = tmp_path / "bad.usdc"
    shutil.copy(job / "export" / "result.usdc", bad)
    stage = Usd.Stage.Open(str(bad))
    pts = UsdGeom.Mesh(stage.GetPrimAtPath("/Result/Mesh")).GetPointsAttr()
    short = np.asarray(pts.Get(2))[:-5]
    pts.Set(Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(short)), 2)
    stage.Save()
    del stage, pts
    assert main(["inspect", str(bad)]) == 1
    out = capsys.readouterr().out
    assert "validation:  INVALID" in out and "points length != V" in out
    assert main(["inspect", str(bad), "--no-validate"]) == 0
    assert "not checked" in capsys.readouterr().out


def test_inspect_errors(tmp_path, capsys):
    (tmp_path / "junk.usdc").write_bytes(b"not a usd file at all")
    for arg, code in ((str(tmp_path / "junk.usdc"), "invalid_result"),
                      (str(tmp_path / "none.usdc"), "missing_result"),
                      (str(tmp_path), "missing_result")):  # fmt: skip
        assert main(["inspect", arg]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"dm4d inspect: error [{code}]"), err


def test_export_obj_ply_glb_usdz(job, dyn, tmp_path, capsys):
    import trimesh

    from pipeline.export import read_glb, validate_usd

    T = dyn.verts.shape[0]
    assert main(["export", str(job), "--format", "obj", "--out", str(tmp_path / "obj")]) == 0
    objs = sorted((tmp_path / "obj").glob("frame_*.obj"))
    assert len(objs) == T
    last = trimesh.load(objs[-1], process=False)
    np.testing.assert_allclose(last.vertices, dyn.verts[-1], atol=1e-6)
    assert main(["export", str(job), "--format", "ply", "--out", str(tmp_path / "ply")]) == 0
    ply = trimesh.load(tmp_path / "ply" / "frame_0001.ply", process=False)
    np.testing.assert_allclose(ply.vertices, dyn.verts[1], atol=0)
    assert main(["export", str(job), "--format", "glb", "--out", str(tmp_path / "g")]) == 0
    assert np.abs(read_glb(tmp_path / "g" / "result.glb").verts - dyn.verts).max() < 1e-6
    assert main(["export", str(job), "--format", "usdz", "--out", str(tmp_path / "z")]) == 0
    assert [p for p in validate_usd(tmp_path / "z" / "result.usdz") if p.severity == "error"] == []
    capsys.readouterr()
    assert main(["export", str(tmp_path / "nope"), "--format", "obj", "--out", str(tmp_path)]) == 2
    assert "dm4d export: error [missing_result]" in capsys.readouterr().err


def test_inspect_shows_the_input_camera(job, capsys):
    from pipeline.stages import preprocess

    rec = preprocess.load(job / "preprocess").record
    cam = rec.input_camera()
    assert main(["inspect", str(job), "--no-validate"]) == 0
    out = capsys.readouterr().out
    assert f"camera:      input view {rec.source_width}x{rec.source_height} px" in out
    assert f"principal point ({cam.K[0, 2]:.2f}, {cam.K[1, 2]:.2f})" in out
    assert "material:    /Result/Materials/VertexColor" in out
    assert main(["inspect", str(job), "--json", "--no-validate"]) == 0
    c = json.loads(capsys.readouterr().out)["input_camera"]
    np.testing.assert_allclose(c["K"], cam.K, rtol=1e-6)
    np.testing.assert_allclose(c["viewmat"], cam.viewmat, atol=1e-9)


def test_export_splats_and_arkit(job, dyn, tmp_path, capsys):
    import gsply

    from pipeline.export import read_usd

    result = read_usd(job / "export" / "result.usdc")
    out = tmp_path / "s"
    argv = ["export", str(job), "--format", "splat-ply", "--frames", "0,3", "--out", str(out)]
    assert main(argv) == 0
    assert "wrote 2 PLY files (splats_0000.ply" in capsys.readouterr().out
    assert sorted(p.name for p in out.iterdir()) == ["splats_0000.ply", "splats_0003.ply"]
    d = gsply.plyread(str(out / "splats_0003.ply"))
    np.testing.assert_array_equal(d.means, result.gs_positions[3])
    np.testing.assert_allclose(d.means, dyn.gs_means[3][np.argsort(
        dyn.gaussians.face_index.numpy(), kind="stable")], atol=1e-6)  # fmt: skip
    assert main(["export", str(job), "--format", "spz", "--out", str(tmp_path / "z")]) == 0
    assert len(list((tmp_path / "z").glob("splats_*.spz"))) == dyn.verts.shape[0]
    z = gsply.read_spz(str(tmp_path / "z" / "splats_0001.spz"))
    assert np.abs(z.means - result.gs_positions[1]).max() <= 2.0**-13 + 1e-7
    assert main(["export", str(job), "--format", "usdz-arkit", "--out", str(tmp_path / "a")]) == 0
    assert (tmp_path / "a" / "result_arkit.usdz").is_file()
    capsys.readouterr()
    assert main(["export", str(job), "--format", "glb", "--frames", "1", "--out", str(out)]) == 2
    assert "[bad_options]" in capsys.readouterr().err
    assert main(["export", str(job), "--format", "spz", "--frames", "9", "--out", str(out)]) == 2
    assert "[bad_frames]" in capsys.readouterr().err


def test_export_help_lists_the_formats(capsys):
    with pytest.raises(SystemExit):
        main(["export", "--help"])
    out = capsys.readouterr().out
    for word in ("splat-ply", "spz", "usdz-arkit", "f_dc_0", "wxyz", "--frames", "logit"):
        assert word in out
