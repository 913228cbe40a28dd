"""The evaluate stage end to end on a tiny synthetic job: metrics.json follows the contract
(every key, null with a reason when absent), a real result scores finite values, and the
ground truth fed through the same code path as the result scores as the truth should."""

from __future__ import annotations

import dataclasses
import json
import math
import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.config import DEFAULT_STAGES, STAGES
from pipeline.runner import StageContext, read_manifest, run_pipeline, run_stage
from pipeline.stages import evaluate
from pipeline.stages.artifacts import load_dynamic, load_preprocess
from pipeline.stages.dynamic_eval import WorldMap
from pipeline.structures import TriMesh

N_FRAMES, RES = 4, 64
TINY = [
    f"preprocess.n_frames={N_FRAMES}", f"preprocess.resolution={RES}", "coarse.grid=32",
    "coarse.target_faces=300", "refine.steps=10", "dynamic.steps=6", "dynamic.n_nodes=16",
    "dynamic.frames_per_step=2", "evaluate.chamfer_samples=3000",
]  # fmt: skip


def _config(*extra: str):
    from pipeline.config import preset

    return preset().with_overrides([*TINY, *extra])


def write_truth(scene: Path, dest: Path) -> Path:
    """A ``dm4d synth`` folder in the normalized truth form (contract §1): truth.json, the
    test views' frames, gt_meshes.npz and cameras.json."""
    cams = json.loads((scene / "cameras.json").read_text())
    views = {}
    for name, cam in cams["views"].items():
        if name == "ref":
            continue
        frames = sorted(p.name for p in (scene / cam["folder"]).glob("frame_*.png"))
        shutil.copytree(scene / cam["folder"], dest / "views" / name)
        views[name] = {
            "folder": f"views/{name}", "azimuth": cam["azimuth_deg"],
            "elevation": cam["elevation_deg"], "distance": cam["distance"],
            "fov": cam["fov_y_deg"], "width": cam["width"], "height": cam["height"],
            "frames": frames,
        }  # fmt: skip
    for name in ("gt_meshes.npz", "cameras.json"):
        shutil.copy(scene / name, dest / name)
    truth = {"layout": "synth", "item": scene.name, "fps": cams["fps"], "views": views,
             "meshes": "gt_meshes.npz"}  # fmt: skip
    (dest / "truth.json").write_text(json.dumps(truth))
    return dest


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    """(scene folder, job folder finished up to dynamic, without truth/)."""
    from pipeline.synthetic import get_scene, write_dataset

    base = tmp_path_factory.mktemp("evaluate")
    scene = base / "twist"
    write_dataset(get_scene("twist"), scene, n_frames=N_FRAMES, resolution=RES)
    j = base / "job"
    run_pipeline(scene / "ref.mp4", j, _config(), until="dynamic")
    return scene, j


def _check_contract(m: dict) -> None:
    assert m["version"] == 1
    assert set(m["metrics"]) == set(evaluate.METRIC_KEYS)
    for key, value in m["metrics"].items():
        if value is None:
            assert isinstance(m["absent"].get(key), str) and m["absent"][key], key
        else:
            assert math.isfinite(value) and key not in m["absent"], key
    assert set(m["absent"]) <= set(evaluate.METRIC_KEYS)
    assert {"per_frame", "per_view", "stages", "thumbnails"} <= set(m)


def test_a_plain_run_stops_before_evaluate():
    assert STAGES[-1] == "evaluate" and "evaluate" not in DEFAULT_STAGES
    assert DEFAULT_STAGES == STAGES[:-1]


def test_without_truth_reference_metrics_only(job):
    _, j = job
    run_stage(j, "evaluate", _config())
    m = json.loads((j / "evaluate" / "metrics.json").read_text())
    _check_contract(m)
    v = m["metrics"]
    assert v["ref_psnr"] > 15 and 0.5 < v["ref_ssim"] <= 1 and v["ref_mask_iou"] > 0.6
    # the dynamic stage's own reference-view numbers, from the same renders
    dyn = json.loads((j / "dynamic" / "metrics.json").read_text())
    np.testing.assert_allclose(m["per_frame"]["ref_psnr"], dyn["ref_psnr"], atol=1e-6)
    np.testing.assert_allclose(m["per_frame"]["ref_mask_iou"], dyn["ref_mask_iou"], atol=1e-9)
    assert v["temporal_smoothness"] >= 0
    for key in ("test_psnr", "chamfer", "normal_consistency", "motion_fidelity"):
        assert v[key] is None and "no ground truth" in m["absent"][key]
    for key in ("lpips", "clip", "fvd"):
        assert v[key] is None and m["absent"][key]
    # the stage costs come from the manifests, which now carry the peak memory
    for stage in ("preprocess", "coarse", "refine", "tracks", "dynamic"):
        cost = m["stages"][stage]
        assert cost["seconds"] > 0 and cost["peak_rss_mb"] > 50
        assert cost["peak_cuda_mb"] is None or cost["peak_cuda_mb"] >= 0
        assert read_manifest(j / stage)["peak_rss_mb"] == cost["peak_rss_mb"]
    assert m["thumbnails"] == {"ref": "evaluate/thumb_ref.png"}
    assert (j / m["thumbnails"]["ref"]).is_file()


def test_with_truth_every_ground_truth_metric(job, tmp_path):
    scene, j0 = job
    j = tmp_path / "job"
    shutil.copytree(j0, j)
    write_truth(scene, j / "truth")
    out = run_stage(j, "evaluate", _config())
    m = evaluate.load(out).metrics
    _check_contract(m)
    v = m["metrics"]
    views = ["az090_el00", "az180_el00", "az270_el00", "az045_el30"]
    assert sorted(m["per_view"]) == sorted(views)
    for key in ("test_psnr", "test_ssim", "test_mask_iou", "chamfer", "normal_consistency",
                "motion_fidelity"):  # fmt: skip
        assert v[key] is not None, (key, m["absent"].get(key))
    assert v["test_psnr"] > 8 and 0 < v["test_mask_iou"] <= 1 and 0 < v["test_ssim"] <= 1
    assert 0 < v["chamfer"] < 0.2 and 0.3 < v["normal_consistency"] <= 1
    assert v["motion_fidelity"] < 1
    assert len(m["per_frame"]["chamfer"]) == N_FRAMES
    assert len(m["per_frame"]["test_psnr"]) == N_FRAMES
    for name in views:
        assert (j / m["thumbnails"][name]).is_file()
    assert "LPIPS" in m["absent"]["lpips"] and "evaluate.lpips_path" in m["absent"]["lpips"]
    # a changed truth folder re-runs the stage; an unchanged one is skipped
    before = (j / "evaluate" / "manifest.json").read_text()
    run_stage(j, "evaluate", _config())
    assert (j / "evaluate" / "manifest.json").read_text() == before
    assert read_manifest(j / "evaluate")["input_hashes"]["truth"] != "absent"


def _lpips_folder(folder: Path) -> Path:
    from pipeline.losses.learned import LPIPS_FILE, Lpips

    torch.manual_seed(0)
    folder.mkdir()
    net = Lpips()
    for k in range(5):  # the heads are non-negative, as the trained ones
        getattr(net, f"lin{k}").model[1].weight.data.abs_()
    torch.save(net.state_dict(), folder / LPIPS_FILE)
    return folder


def _fvd_file(path: Path) -> Path:
    class Net(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.input_size = 16
            self.conv = torch.nn.Conv3d(3, 4, 3, padding=1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return torch.relu(self.conv(x)).mean(dim=(2, 3, 4))

    torch.manual_seed(0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        torch.jit.script(Net()).save(str(path))
    return path


def test_the_truth_itself_scores_as_the_truth(job, tmp_path):
    """The ground-truth mesh mapped into the pipeline world and fed through the stage as the
    result: Chamfer ~ 0 (the sampling gap), normal consistency ~ 1, motion fidelity 1; the
    learned metrics run from the tiny weights given, an unreadable path is absent."""
    from pipeline.geometry.binding import bind_surface_gaussians, surface_gaussians_to_gaussians

    scene, j0 = job
    truth_dir = write_truth(scene, tmp_path / "truth")
    pre = load_preprocess(j0 / "preprocess")
    dyn = load_dynamic(j0 / "dynamic")
    with np.load(truth_dir / "gt_meshes.npz") as z:
        gt_v, gt_f, gt_c = z["verts"], z["faces"], z["vert_colors"]
    wm = WorldMap.from_crop(pre.record, evaluate.source_camera(pre))
    src = pre.record.frame_indices
    verts = np.stack([wm.to_pipeline(gt_v[s]) for s in src]).astype(np.float32)
    faces = torch.from_numpy(gt_f)
    rest = TriMesh(torch.from_numpy(verts[0]), faces, torch.from_numpy(gt_c))
    sg = bind_surface_gaussians(rest, opacity=0.99)
    gs = [surface_gaussians_to_gaussians(torch.from_numpy(v), faces, sg) for v in verts]
    fake = dataclasses.replace(
        dyn, rest_mesh=rest, gaussians=sg, verts=verts,
        vert_rot_log=np.zeros_like(verts),
        gs_means=np.stack([g.means.numpy() for g in gs]),
        gs_quats_wxyz=np.stack([g.quats_wxyz.numpy() for g in gs]),
        gs_scales=np.stack([g.scales.numpy() for g in gs]),
        gs_opacities=gs[0].opacities.numpy(), gs_colors=gs[0].colors.numpy(),
    )  # fmt: skip
    cfg = _config(
        f"evaluate.lpips_path={_lpips_folder(tmp_path / 'lpips')}",
        f"evaluate.fvd_path={_fvd_file(tmp_path / 'i3d.pt')}",
        f"evaluate.clip_path={tmp_path / 'no_clip_here'}",
    )
    ctx = StageContext("evaluate", tmp_path / "job" / "evaluate")
    m = evaluate.run(cfg, ctx, evaluate.Inputs(pre, fake, truth_dir)).metrics
    _check_contract(m)
    v = m["metrics"]
    assert v["chamfer"] < 0.01  # only the gap between 3000 samples of each
    assert v["normal_consistency"] > 0.97
    assert v["motion_fidelity"] == pytest.approx(1.0, abs=1e-5)
    # the test views: the same Gaussians bound in the source world and rendered there
    # directly score the same (the world map and the Gaussians' mapping are right)
    from pipeline.losses.image import mask_iou
    from pipeline.render import render
    from pipeline.stages.truth import load_truth

    truth = load_truth(truth_dir)
    src_mesh = TriMesh(torch.from_numpy(gt_v[src[0]]), faces, torch.from_numpy(gt_c))
    src_sg = bind_surface_gaussians(src_mesh, opacity=0.99)
    for name, view in truth.views.items():
        direct = []
        for s in src:
            g = surface_gaussians_to_gaussians(torch.from_numpy(gt_v[s]), faces, src_sg)
            direct.append(mask_iou(render(g, view.camera, None).alpha, view.alpha(s)))
        assert m["per_view"][name]["mask_iou"] == pytest.approx(np.mean(direct), abs=5e-3)
    assert v["test_mask_iou"] > 0.7 and v["ref_mask_iou"] > 0.7  # untrained flat splats, 64 px
    assert v["lpips"] is not None and v["lpips"] >= 0 and len(m["per_frame"]["lpips"]) == 4
    assert v["fvd"] is not None and v["fvd"] >= 0
    assert v["clip"] is None and "do not exist" in m["absent"]["clip"]
    # the renders themselves are scored on white against the truth on white: a blank
    # render against the same truth scores lower everywhere
    blank = dataclasses.replace(fake, gs_opacities=np.zeros_like(fake.gs_opacities))
    ctx2 = StageContext("evaluate", tmp_path / "job2" / "evaluate")
    b = evaluate.run(_config(), ctx2, evaluate.Inputs(pre, blank, truth_dir)).metrics["metrics"]
    assert b["test_psnr"] < v["test_psnr"] and b["test_mask_iou"] < 0.01
