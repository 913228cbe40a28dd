"""coarse (inflate / provided) and refine stages on a small synthetic clip, through the runner."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import trimesh

from pipeline.config import preset
from pipeline.geometry import remesh
from pipeline.runner import CollectingSink, StageInterrupted, run_pipeline, run_stage
from pipeline.stages import coarse, refine
from pipeline.stages.errors import BadMeshFile, GuidanceUnavailable

SMALL = [
    "preprocess.n_frames=2",
    "preprocess.resolution=64",
    "coarse.grid=40",
    "coarse.target_faces=400",
    "refine.steps=40",
    "checkpoint_every=10",
]


@pytest.fixture(scope="module")
def clip(tmp_path_factory, si):
    d = tmp_path_factory.mktemp("clip")
    imgs, _ = si.frames(4, 96, 120)
    return si.write_pngs(d / "frames", imgs)


@pytest.fixture(scope="module")
def done_job(tmp_path_factory, clip):
    job = tmp_path_factory.mktemp("job")
    sink = CollectingSink()
    run_pipeline(clip, job, preset().with_overrides(SMALL), until="refine", sink=sink)
    return job, sink


def test_coarse_inflate_artifact(done_job):
    job, _ = done_job
    res = coarse.load(job / "coarse")
    v, f = res.mesh.verts.numpy(), res.mesh.faces.numpy()
    assert res.metrics["watertight"] and remesh.is_watertight(f)
    assert remesh.signed_volume(v, f) > 0
    assert 360 <= len(f) <= 400
    # 400 faces of even size lose a little of the rim (qslim's uneven ones 0.97+); at the
    # default 3000 the bench scenes measure 0.994-0.997
    assert res.metrics["silhouette_iou"] >= 0.96
    r = np.linalg.norm(v, axis=1).max()
    assert 0.35 < r < 0.65  # normalised by the crop to about the radius-0.5 sphere
    c = res.mesh.vert_colors.numpy()
    # Colours come from the object (warm texture: red high, blue low), not the background.
    assert c[:, 0].mean() > 0.6 and c[:, 2].mean() < 0.3
    assert (job / "coarse" / "mesh.ply").exists()


def test_refine_improves_the_reference_fit(done_job):
    job, sink = done_job
    res = refine.load(job / "refine")
    m = res.metrics
    # 40 steps on 400 faces at 64 px (the quality targets are checked by bench/static.py).
    assert m["ref_psnr"] > m["initial"]["ref_psnr"] + 3.0
    assert m["ref_mask_iou"] > m["initial"]["ref_mask_iou"] + 0.01
    assert res.gaussians.n == 6 * res.mesh.n_faces == m["gaussians"]
    assert res.mesh.vert_colors is not None
    assert (job / "refine" / "reference.png").exists()
    assert json.loads((job / "refine" / "metrics.json").read_text())["steps"] == 40
    reports = [p for p in sink.reports if p.stage == "refine"]
    assert reports[-1].step == 40 and set(reports[-1].losses) >= {"rgb", "mask", "normal"}
    assert any(p.preview_png and p.preview_png[:4] == b"\x89PNG" for p in reports)


def test_refine_resume_matches_a_straight_run(done_job, tmp_path):
    job, _ = done_job
    import shutil

    for name in ("input", "preprocess", "coarse", "config.json", "input.json"):
        src = job / name
        (shutil.copytree if src.is_dir() else shutil.copy2)(src, tmp_path / name)
    cfg = preset().with_overrides(SMALL)
    calls = {"n": 0}

    def stop():
        calls["n"] += 1
        return calls["n"] > 15

    with pytest.raises(StageInterrupted) as e:
        run_stage(tmp_path, "refine", cfg, should_stop=stop)
    assert e.value.step == 15 and (tmp_path / "refine" / "checkpoint.pt").exists()
    sink = CollectingSink()
    run_stage(tmp_path, "refine", cfg, sink=sink)
    assert sink.started == [("refine", 15)]
    a, b = refine.load(tmp_path / "refine"), refine.load(job / "refine")
    assert a.metrics["resumed_from_step"] == 15
    torch.testing.assert_close(a.mesh.verts, b.mesh.verts, atol=1e-5, rtol=0)
    torch.testing.assert_close(a.gaussians.colors, b.gaussians.colors, atol=1e-4, rtol=0)


def test_guidance_without_a_model_folder_is_unavailable(done_job, tmp_path):
    job, _ = done_job
    cfg = preset().with_overrides([*SMALL, "refine.guidance=zero123"])
    with pytest.raises(GuidanceUnavailable, match="guidance.model_path is not set") as e:
        refine.run(cfg, None, refine.Inputs(None, None))  # type: ignore[arg-type]
    assert e.value.code == "guidance_unavailable"


@pytest.mark.parametrize("ext", ["obj", "ply", "glb"])
def test_provided_mesh_is_normalised_and_oriented(tmp_path, done_job, ext):
    job, _ = done_job
    box = trimesh.creation.box(extents=(4.0, 2.0, 2.0))
    box.apply_translation((10.0, -3.0, 5.0))
    box.faces = box.faces[:, ::-1]  # inside out: the stage must fix it
    path = tmp_path / f"user.{ext}"
    box.export(path)
    cfg = preset().with_overrides([*SMALL, "coarse.method=provided", f"coarse.mesh_path={path}"])
    out = coarse.run(
        cfg,
        _ctx(tmp_path),
        coarse.Inputs(
            __import__("pipeline.stages.preprocess", fromlist=["load"]).load(job / "preprocess")
        ),
    )
    v, f = out.mesh.verts.numpy().astype(np.float64), out.mesh.faces.numpy()
    assert np.linalg.norm(v, axis=1).max() == pytest.approx(0.5, rel=1e-5)
    np.testing.assert_allclose(0.5 * (v.min(0) + v.max(0)), 0, atol=1e-6)
    assert remesh.is_watertight(f) and remesh.signed_volume(v, f) > 0
    assert out.metrics["method"] == "provided"


def test_replacing_the_provided_mesh_file_reruns_coarse(tmp_path, done_job):
    """The mesh file's contents are a coarse input: same path, new contents -> re-run."""
    import shutil

    from pipeline.runner import run_stage

    src, _ = done_job
    job = tmp_path / "job"
    shutil.copytree(src, job)
    path = tmp_path / "user.ply"
    trimesh.creation.box(extents=(1.0, 1.0, 1.0)).export(path)
    cfg = preset().with_overrides([*SMALL, "coarse.method=provided", f"coarse.mesh_path={path}"])
    run_stage(job, "coarse", cfg)
    first = (job / "coarse" / "manifest.json").read_bytes()
    run_stage(job, "coarse", cfg)  # unchanged: skipped, manifest untouched
    assert (job / "coarse" / "manifest.json").read_bytes() == first
    trimesh.creation.box(extents=(2.0, 1.0, 1.0)).export(path)
    run_stage(job, "coarse", cfg)
    assert (job / "coarse" / "manifest.json").read_bytes() != first
    v = coarse.load(job / "coarse").mesh.verts.numpy()
    extent = v.max(0) - v.min(0)
    assert extent[0] == pytest.approx(2 * extent[1], rel=1e-4)  # the new box


def _ctx(tmp_path):
    from pipeline.stages.context import StageContext

    return StageContext("coarse", tmp_path / "coarse_stage")


def test_provided_mesh_errors(tmp_path, done_job):
    job, _ = done_job
    from pipeline.stages import preprocess

    pre = coarse.Inputs(preprocess.load(job / "preprocess"))
    cases = {
        "missing": (tmp_path / "nope.obj", "not a file"),
        "format": (tmp_path / "x.txt", "must be one of"),
        "garbage": (tmp_path / "bad.ply", "bad.ply"),
    }
    (tmp_path / "x.txt").write_text("v 0 0 0")
    (tmp_path / "bad.ply").write_bytes(b"ply\nformat nonsense\n")
    for path, msg in cases.values():
        cfg = preset().with_overrides({"coarse.method": "provided", "coarse.mesh_path": str(path)})
        with pytest.raises(BadMeshFile, match=msg) as e:
            coarse.run(cfg, _ctx(tmp_path), pre)
        assert e.value.code == "bad_mesh"
    cfg = preset().with_overrides(["coarse.method=provided"])
    with pytest.raises(BadMeshFile, match="mesh_path is not set"):
        coarse.run(cfg, _ctx(tmp_path), pre)
