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
