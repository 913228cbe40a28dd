"""Ground-truth scoring of dynamic results: the synthetic -> pipeline world map, Chamfer
distance, high-motion frames and test-view IoU."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline.config import preset
from pipeline.conventions.cameras import orbit_camera, reference_camera
from pipeline.geometry.binding import bind_surface_gaussians, surface_gaussians_to_gaussians
from pipeline.losses.image import mask_iou
from pipeline.render import render
from pipeline.runner import run_pipeline
from pipeline.stages.artifacts import CropRecord, load_preprocess
from pipeline.stages.dynamic_eval import (
    GroundTruth,
    WorldMap,
    chamfer,
    evaluate,
    high_motion_frames,
    sample_surface,
    to_source_gaussians,
)
from pipeline.structures import Gaussians, TriMesh

RES = 96
T = 4


def _record(**kw) -> CropRecord:
    base = dict(
        source_name="x", kind="folder", decoder="opencv", source_width=320, source_height=240,
        n_source_frames=1, source_fps=24.0, fps=24.0, frame_indices=[0], crop_x0=61,
        crop_y0=-17, crop_side=203, scale=128 / 203, resolution=128, mask_method="alpha",
    )  # fmt: skip
    base.update(kw)
    return CropRecord(**base)


def _project(cam, pts: np.ndarray) -> np.ndarray:
    uv, _ = cam.project(torch.from_numpy(pts))
    return uv.numpy()


def _err(rec, src, wm, pts):
    work = reference_camera(rec.resolution)
    return np.abs(_project(work, wm.to_pipeline(pts)) - rec.to_working(_project(src, pts)))


def test_world_map_of_a_centred_crop_is_exact_on_the_object_plane():
    src = orbit_camera(0.0, resolution=(320, 240))
    rec = _record(crop_x0=58, crop_y0=18, crop_side=204, scale=128 / 204)  # centre (160, 120)
    wm = WorldMap.from_crop(rec, src)
    np.testing.assert_allclose(wm.rotation, np.eye(3), atol=1e-12)
    assert wm.scale == pytest.approx(128 / 204 * src.focal / reference_camera(128).focal)
    pts = np.random.default_rng(0).uniform(-0.5, 0.5, (500, 3))
    assert _err(rec, src, wm, pts * [1, 1, 0]).max() < 1e-9
    # off the plane z = 0 only the perspective of the rescaled object differs: per image axis
    # s f x (1 / (D - s z) - 1 / (D - z)), at most ~1.8 px at 128 px for a +-0.5 cube
    s_, f, D = wm.scale, reference_camera(128).focal, 3.8
    bound = s_ * f * 0.5 * (1 / (D - 0.5 * s_) - 1 / (D - 0.5)) * (1 + 1e-9)
    assert 0 < _err(rec, src, wm, pts).max() < bound
    np.testing.assert_allclose(wm.to_source(wm.to_pipeline(pts)), pts, atol=1e-12)
    same = WorldMap.from_crop(
        _record(
            source_width=128, source_height=128, crop_x0=0, crop_y0=0, crop_side=128, scale=1.0
        ),  # fmt: skip
        orbit_camera(0.0, resolution=128),
    )
    assert same.scale == pytest.approx(1.0) and np.abs(same.offset).max() < 1e-12


def test_world_map_of_an_offset_crop_turns_the_view():
    src = orbit_camera(0.0, resolution=(320, 240))
    rec = _record()  # crop centre 35 px above and 2 px right of the principal point
    wm = WorldMap.from_crop(rec, src)
    angle = np.degrees(np.arccos((np.trace(wm.rotation) - 1) / 2))
    assert 2.5 < angle < 3.5  # atan(35.6 / 680)
    np.testing.assert_allclose(wm.rotation @ wm.rotation.T, np.eye(3), atol=1e-12)
    # the source ray through the crop centre becomes the optical axis, at every depth
    centre = rec.to_source(np.array([64.0, 64.0]))
    ray = np.linalg.solve(src.K, [centre[0], centre[1], 1.0])
    R, C = src.viewmat[:3, :3], src.position
    on_ray = C + (R.T @ ray)[None] * np.linspace(3.3, 4.3, 7)[:, None]
    np.testing.assert_allclose(_project(reference_camera(128), wm.to_pipeline(on_ray)), 64.0,
                               atol=1e-9)  # fmt: skip
    # a thin object (|z| <= 0.1, like the synthetic scenes) lands within a pixel of its crop
    pts = np.random.default_rng(1).uniform(-0.5, 0.5, (500, 3)) * [1, 1, 0.2]
    assert _err(rec, src, wm, pts).max() < 1.1


def test_sample_surface_and_chamfer():
    # a unit square in z = 0, two triangles
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float64)
    f = np.array([[0, 1, 2], [0, 2, 3]])
    p = sample_surface(v, f, 5000, seed=3)
    assert p.shape == (5000, 3) and np.all(p[:, 2] == 0)
    assert p[:, :2].min() >= 0 and p[:, :2].max() <= 1
    assert abs(p[:, 0].mean() - 0.5) < 0.02 and abs(p[:, 1].mean() - 0.5) < 0.02
    np.testing.assert_array_equal(p, sample_surface(v, f, 5000, seed=3))
    assert chamfer(v, f, v, f, n=4000) < 0.01  # only the sampling gap
    lifted = v + [0, 0, 0.05]
    assert chamfer(v, f, lifted, f, n=4000) == pytest.approx(0.05, abs=0.01)


def test_high_motion_frames():
    verts = np.zeros((9, 5, 3))
    verts[:, :, 0] = np.array([0, 1, 2, 8, 7, 3, 4, 6, 5])[:, None]
    assert high_motion_frames(verts).tolist() == [3, 4, 7]


@pytest.fixture(scope="module")
def preprocessed(tmp_path_factory):
    from pipeline.synthetic import get_scene, write_dataset

    data = tmp_path_factory.mktemp("limb")
    write_dataset(get_scene("limb"), data, n_frames=T, resolution=RES, supersample=3)
    job = tmp_path_factory.mktemp("job")
    cfg = preset().with_overrides([f"preprocess.n_frames={T}", f"preprocess.resolution={RES}"])
    run_pipeline(data / "ref_rgba", job, cfg, until="preprocess")
    return data, load_preprocess(job / "preprocess")


def test_mapped_truth_matches_the_preprocessed_masks(preprocessed):
    from pipeline.synthetic import render_mesh

    data, pre = preprocessed
    truth = GroundTruth.load(data)
    wm = truth.world_map(pre.record)
    assert wm.scale != pytest.approx(1.0, abs=1e-3)  # the crop really rescales
    cam = reference_camera(pre.record.resolution)
    for i in range(T):
        v = torch.from_numpy(wm.to_pipeline(truth.verts[pre.record.frame_indices[i]])).float()
        rgba = render_mesh(v, torch.from_numpy(truth.faces), torch.ones_like(v), cam, supersample=3)
        assert mask_iou(rgba[..., 3], pre.frames.masks[i]) > 0.98


def _bound_gaussians(verts: np.ndarray, faces: np.ndarray):
    mesh = TriMesh(torch.from_numpy(verts).float(), torch.from_numpy(faces))
    sg = bind_surface_gaussians(mesh, opacity=0.99)
    return surface_gaussians_to_gaussians(mesh.verts, mesh.faces, sg)


def test_evaluate_the_truth_itself(preprocessed):
    data, pre = preprocessed
    truth = GroundTruth.load(data)
    wm = truth.world_map(pre.record)
    faces = truth.faces
    src = pre.record.frame_indices
    verts = np.stack([wm.to_pipeline(truth.verts[i]) for i in src])
    gs = [_bound_gaussians(verts[i], faces) for i in range(T)]
    out = evaluate(verts, verts[0], faces, gs, pre.record, truth, chamfer_samples=5000)
    assert max(out["chamfer_learned"]) < 0.006  # sampling gap only
    assert out["chamfer_static"][0] < 0.006
    assert out["chamfer_static_hi"] > 5 * out["chamfer_learned_hi"]
    assert out["hi_frames"] == [2, 3]
    # the truth's own motion, mapped there and back: surface-motion fidelity 1
    assert out["motion_fidelity"] == pytest.approx(1.0, abs=1e-6)
    assert out["motion_frames"] == [2, 3] and out["motion_truth_hi"] > 0.05
    # the same Gaussians bound in the source world and rendered there directly
    direct = []
    for view in ("az090_el00", "az180_el00", "az270_el00", "az045_el30"):
        cam = truth.camera(view)
        for i in range(T):
            a = render(_bound_gaussians(truth.verts[src[i]], faces), cam, None).alpha
            direct.append(mask_iou(a, truth.view_alpha(view, src[i])))
    assert out["test_mask_iou"] == pytest.approx(np.mean(direct), abs=2e-3)
    # untrained flat splats on a thin limb at 96 px spill past the silhouette: only a sanity bound
    assert out["test_mask_iou"] > 0.65


def test_to_source_gaussians_maps_covariances():
    from pipeline.conventions.rotations import quat_to_matrix, so3_exp

    rot = so3_exp(torch.tensor([0.3, -0.2, 0.5], dtype=torch.float64)).numpy()
    wm = WorldMap(1.3, rot, np.array([0.1, -0.2, 0.05]))
    g = torch.Generator().manual_seed(0)
    n = 50
    q = torch.randn(n, 4, generator=g, dtype=torch.float64)
    gp = Gaussians(
        torch.randn(n, 3, generator=g, dtype=torch.float64),
        q / q.norm(dim=-1, keepdim=True),
        torch.rand(n, 3, generator=g, dtype=torch.float64) + 0.1,
        torch.rand(n, generator=g, dtype=torch.float64),
        torch.rand(n, 3, generator=g, dtype=torch.float64),
    )
    gs = to_source_gaussians(gp, wm)

    def cov(x):
        R = quat_to_matrix(x.quats_wxyz)
        return R @ torch.diag_embed(x.scales**2) @ R.transpose(-1, -2)

    M = torch.from_numpy(rot)
    want = M.T @ cov(gp) @ M / wm.scale**2  # x_src = M^T (x - o) / s
    torch.testing.assert_close(cov(gs), want, atol=1e-12, rtol=1e-10)
    np.testing.assert_allclose(gs.means.numpy(), wm.to_source(gp.means.numpy()), atol=1e-12)
    assert torch.equal(gs.opacities, gp.opacities) and torch.equal(gs.colors, gp.colors)
