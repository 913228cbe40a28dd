"""coarse.method=gaussians: free Gaussians -> SuGaR regularisers -> screened Poisson mesh."""

from __future__ import annotations

import itertools

import numpy as np
import pytest
import torch

from pipeline.config import preset
from pipeline.conventions.cameras import reference_camera, sample_orbit_cameras
from pipeline.geometry import remesh
from pipeline.geometry.poisson import PoissonError, poisson_surface
from pipeline.runner import CollectingSink, StageInterrupted, run_pipeline
from pipeline.stages import coarse, coarse_gaussians, preprocess
from pipeline.stages.context import StageContext
from pipeline.stages.errors import GuidanceUnavailable
from pipeline.structures import Gaussians

FEW = [
    "preprocess.n_frames=2",
    "preprocess.resolution=48",
    "coarse.method=gaussians",
    "coarse.gs_steps=80",
    "coarse.gs_init=300",
    "coarse.gs_max=600",
    "coarse.gs_densify_every=10",
    "coarse.poisson_grid=24",
    "coarse.target_faces=1000",
    "checkpoint_every=10",
]


@pytest.fixture(scope="module")
def done_job(tmp_path_factory, si):
    """A 60x60 two-frame clip through preprocess and the gaussians route."""
    clip = si.write_pngs(tmp_path_factory.mktemp("clip") / "frames", si.frames(2, 60, 60)[0])
    job = tmp_path_factory.mktemp("job")
    sink = CollectingSink()
    run_pipeline(clip, job, preset().with_overrides(FEW), until="coarse", sink=sink)
    return job, sink


def _sphere_points(n: int, r: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    p = rng.normal(size=(n, 3))
    p /= np.linalg.norm(p, axis=1, keepdims=True)
    return r * p, p.copy()


def test_poisson_recovers_a_sphere():
    p, n = _sphere_points(6000, 0.4)
    res = poisson_surface(p, n, grid=32)
    radius = np.linalg.norm(res.verts, axis=1)
    assert remesh.is_watertight(res.faces)
    assert remesh.signed_volume(res.verts, res.faces) == pytest.approx(
        4 / 3 * np.pi * 0.4**3, rel=0.03
    )
    assert abs(radius.mean() - 0.4) < 0.004 and radius.std() < 0.003
    assert 0.45 < res.info["iso"] < 0.55  # the area weights give chi its unit jump


def test_poisson_closes_a_one_sided_patch_and_keeps_one_piece():
    """A front cap seen from both sides (normals each way): a thin closed shell."""
    p, n = _sphere_points(8000, 0.4, seed=1)
    cap = p[:, 2] > 0.2
    pts = np.concatenate([p[cap], p[cap] * 0.95])
    nrm = np.concatenate([n[cap], -n[cap]])
    far = np.array([[3.0, 3.0, 3.0]]) + 0.01 * np.random.default_rng(2).normal(size=(30, 3))
    res = poisson_surface(np.concatenate([pts, far]), np.concatenate([nrm, nrm[:30]]), grid=48)
    assert remesh.is_watertight(res.faces) and remesh.signed_volume(res.verts, res.faces) > 0
    assert res.verts[:, 2].min() > 0.1  # no surface far from the cap: the stray piece went
    assert np.linalg.norm(res.verts, axis=1).max() < 0.45


def test_poisson_rejects_bad_points():
    p, n = _sphere_points(100, 0.4)
    with pytest.raises(PoissonError, match="normals must have"):
        poisson_surface(p, n[:10])
    with pytest.raises(PoissonError, match="at least 16"):
        poisson_surface(p[:5], n[:5])
    with pytest.raises(PoissonError, match="non-zero"):
        poisson_surface(p, np.zeros_like(n))


def test_entropy_and_density_regularisers():
    o = torch.tensor([1e-6, 0.5, 1 - 1e-6])
    assert float(coarse_gaussians.opacity_entropy(o)) == pytest.approx(np.log(2) / 3, rel=1e-3)
    # A lone Gaussian, at points drawn from itself: |d - d*| = d* (1 - o exp(-r^2 / 2)) with
    # d* = exp(-z^2 / 2) (z along the shortest axis, in its sigmas) and r^2 ~ chi^2_2 over
    # the other two, so E = (1 / sqrt 2)(1 - o / 2): 0.354 flat and opaque, 0.530 for a
    # ball at opacity 0.5. The term prefers flat, opaque Gaussians.
    gen = torch.Generator().manual_seed(0)
    nb = torch.zeros(1, 1, dtype=torch.long)
    q = torch.tensor([[1.0, 0, 0, 0]])
    flat = Gaussians(torch.zeros(1, 3), q, torch.tensor([[0.1, 0.1, 1e-4]]), torch.ones(1),
                     torch.ones(1, 3))  # fmt: skip
    ball = Gaussians(torch.zeros(1, 3), q, torch.full((1, 3), 0.1), torch.full((1,), 0.5),
                     torch.ones(1, 3))  # fmt: skip
    d_flat = float(coarse_gaussians.density_regulariser(flat, nb, 20_000, gen))
    d_ball = float(coarse_gaussians.density_regulariser(ball, nb, 20_000, gen))
    assert d_flat == pytest.approx(0.5 / np.sqrt(2), abs=0.01)
    assert d_ball == pytest.approx(0.75 / np.sqrt(2), abs=0.01)


def test_densify_and_prune_keeps_adam_state_aligned():
    gen = torch.Generator().manual_seed(0)
    init = coarse_gaussians.init_params(2000, 0.5, gen)
    params = {k: v.requires_grad_(True) for k, v in init.items()}
    opt = coarse_gaussians._make_optimizer(params)
    loss = sum((v**2).sum() for v in params.values())
    loss.backward()
    opt.step()
    with torch.no_grad():
        params["opacity_logit"][:5] = -10.0  # pruned (opacity < 0.01)
    grad = torch.arange(2000, dtype=torch.float32)  # the top 10% are the last 200
    out, opt2, stats = coarse_gaussians.densify_and_prune(
        params, opt, grad, fraction=0.1, max_count=4000, radius=0.5, gen=gen
    )
    assert stats["pruned"] == 5
    assert stats["cloned"] + stats["split"] == 200
    new = stats["cloned"] + 2 * stats["split"]
    assert stats["count"] == 2000 - 5 - stats["split"] + new == out["means"].shape[0]
    for v in out.values():
        st = opt2.state[v]
        assert st["exp_avg"].shape == v.shape and st["exp_avg_sq"].shape == v.shape
        assert float(st["exp_avg"][-new:].abs().sum()) == 0  # the new ones start afresh
        assert int(st["step"]) == 1
    torch.testing.assert_close(
        opt2.state[out["means"]]["exp_avg"][0], opt.state[params["means"]]["exp_avg"][5]
    )


def test_view_points_of_a_rendered_sphere_face_the_camera():
    cam = reference_camera(64)
    gen = torch.Generator().manual_seed(0)
    p, n = _sphere_points(3000, 0.3)
    g = Gaussians(torch.from_numpy(p).float(), torch.tensor([[1.0, 0, 0, 0]]).repeat(3000, 1),
                  torch.full((3000, 3), 0.02), torch.full((3000,), 0.9),
                  torch.rand(3000, 3, generator=gen))  # fmt: skip
    out = coarse_gaussians.render(g, cam, background=(1.0, 1.0, 1.0))
    pts, nrm = coarse_gaussians.view_points(out, cam)
    assert len(pts) > 500  # the disc is ~14 px in radius
    r = np.linalg.norm(pts, axis=1)
    assert abs(np.median(r) - 0.3) < 0.03  # on the shell (blurred by the Gaussians' width)
    radial = (nrm * pts / r[:, None]).sum(1)
    assert np.median(radial) > 0.9  # normals point outwards, towards the camera


def test_gaussians_route_end_to_end_is_watertight(done_job):
    job, sink = done_job
    res = coarse.load(job / "coarse")
    m = res.metrics
    v, f = res.mesh.verts.numpy().astype(np.float64), res.mesh.faces.numpy()
    assert m["method"] == "gaussians" and m["watertight"] and remesh.is_watertight(f)
    # libigl's edge collapse stops a little above the target on so small a mesh
    assert remesh.signed_volume(v, f) > 0 and len(f) <= 1250
    assert len(f) < m["info"]["mesh"]["poisson"]["marching_cubes_faces"] / 5
    assert np.linalg.norm(v, axis=1).max() < 0.8  # inside the bounding sphere, about
    g = m["info"]["gaussians"]
    assert g["steps"] == 80 and g["gaussians"] <= g["gaussians_trained"] <= 600
    assert [d["step"] for d in g["densify"]] == [10, 20, 30]  # in the first half only
    assert set(g["final_losses"]) == {"rgb", "mask", "prior", "entropy", "density"}
    assert g["ref_mask_iou"] > 0.8
    c = res.mesh.vert_colors.numpy()
    assert c[:, 0].mean() > 0.5 and c[:, 2].mean() < 0.4  # the warm texture, not the blue bg
    steps = [p.step for p in sink.reports if p.stage == "coarse" and p.total == 80]
    assert steps[-1] == 80 and steps == sorted(steps)


def test_novel_view_hook_is_called_with_rendered_views(done_job, tmp_path):
    job, _ = done_job
    cfg = preset().with_overrides([*FEW, "coarse.gs_steps=3", "coarse.gs_prune_opacity=0.05"])
    pre = preprocess.load(job / "preprocess")
    calls = []

    class Hook:
        def cameras(self, rng):
            return sample_orbit_cameras(2, rng, resolution=(pre.camera.width, pre.camera.height))

        def __call__(self, views, cameras, step, total, *, generator):
            calls.append((len(views), len(cameras), step, total))
            assert views[0].rgb.requires_grad and isinstance(generator, torch.Generator)
            return 1e-3 * views[0].alpha.mean()

    ctx = StageContext("coarse", tmp_path / "coarse")
    cam, rgb, mask = pre.camera, pre.frames.rgb[0], pre.frames.masks[0]
    kw = {"radius": 0.5, "seed": 0, "checkpoint_every": 100}
    out = coarse_gaussians.train_gaussians(cfg.coarse, ctx, cam, rgb, mask, **kw)
    assert calls == [] and not out.metrics["novel_view_loss"]  # not given: never called
    ctx = StageContext("coarse", tmp_path / "coarse2")
    out = coarse_gaussians.train_gaussians(
        cfg.coarse, ctx, cam, rgb, mask, novel_view_loss=Hook(), **kw
    )
    assert calls == [(2, 2, 0, 3), (2, 2, 1, 3), (2, 2, 2, 3)]
    assert out.metrics["novel_view_loss"] and "novel" in out.metrics["final_losses"]
    # guidance=zero123 without a model folder: one clear error naming the setting
    bad = preset().with_overrides([*FEW, "coarse.guidance=zero123"])
    with pytest.raises(GuidanceUnavailable, match="guidance.model_path is not set"):
        coarse.run(bad, ctx, coarse.Inputs(pre))


def test_gaussians_route_resumes_from_its_checkpoint(done_job, tmp_path):
    job, _ = done_job
    cfg = preset().with_overrides(FEW)
    pre = preprocess.load(job / "preprocess")
    calls = itertools.count(1)  # stop at step 50: densified thrice, regularisers running
    ctx = StageContext("coarse", tmp_path, should_stop=lambda: next(calls) > 50)
    with pytest.raises(StageInterrupted) as e:
        coarse.run(cfg, ctx, coarse.Inputs(pre))
    assert e.value.step == 50 and (tmp_path / "checkpoint.pt").exists()
    a = coarse.run(cfg, StageContext("coarse", tmp_path), coarse.Inputs(pre))
    b = coarse.load(job / "coarse")
    ga, gb = a.metrics["info"]["gaussians"], b.metrics["info"]["gaussians"]
    assert ga["resumed_from_step"] == 50 and ga["gaussians"] == gb["gaussians"]
    torch.testing.assert_close(a.mesh.verts, b.mesh.verts, atol=1e-4, rtol=0)


@pytest.mark.slow
def test_gaussians_route_matches_inflate_on_the_visible_surface(tmp_path):
    """Issue 19's acceptance without guidance, on the bend scene at 256² (preview preset):
    the Gaussians cover the reference mask (IoU >= 0.95) and the mesh's reference-visible
    surface is within 1.5x of inflate's Chamfer to the truth (bench/static.py, 16 frames:
    IoU 0.9996, 0.0157 vs 0.0134, ratio 1.17; docs/pipeline.md §2.2)."""
    from pipeline.stages.static_eval import score_coarse
    from pipeline.synthetic import get_scene, write_dataset

    data = tmp_path / "bend"
    write_dataset(get_scene("bend"), data, n_frames=4, resolution=256)
    scores = {}
    for method in ("inflate", "gaussians"):
        job = tmp_path / method
        cfg = preset().with_overrides(["preprocess.resolution=256", f"coarse.method={method}"])
        run_pipeline(data / "ref.mp4", job, cfg, until="coarse")
        scores[method] = score_coarse(job, data)
        if method == "gaussians":
            m = coarse.load(job / "coarse").metrics
            assert m["watertight"] and m["info"]["gaussians"]["ref_mask_iou"] >= 0.95
            assert m["silhouette_iou"] >= 0.93  # the mesh's own (bench: 0.956)
    ratio = scores["gaussians"]["visible_chamfer"] / scores["inflate"]["visible_chamfer"]
    assert ratio <= 1.5, scores
