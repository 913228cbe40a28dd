"""SDS in the refine and dynamic stages with a tiny random-weight model: the stages run
with guidance on (loss finite), the term's gradients reach the surface Gaussians and the
deformation network, each sampled frame conditions its own views, and guidance=none leaves
the loss as it was."""

from __future__ import annotations

import dataclasses
import math
import shutil

import numpy as np
import pytest
import torch

pytest.importorskip("diffusers")
pytest.importorskip("transformers")

from pipeline.config import preset  # noqa: E402
from pipeline.deform import DeformationNetwork  # noqa: E402
from pipeline.geometry import remesh  # noqa: E402
from pipeline.geometry.binding import surface_gaussians_to_gaussians  # noqa: E402
from pipeline.guidance.tiny import write_tiny_model  # noqa: E402
from pipeline.runner import StageInterrupted, run_pipeline, run_stage  # noqa: E402
from pipeline.stages.artifacts import load_preprocess, load_refine  # noqa: E402
from pipeline.stages.dynamic import (  # noqa: E402
    Objective,
    RestModel,
    build_or_load_graph,
    graph_config,
    network_config,
)
from pipeline.stages.errors import GuidanceUnavailable  # noqa: E402
from pipeline.stages.sds import load_sds  # noqa: E402

T = 3
SMALL = [
    f"preprocess.n_frames={T}",
    "preprocess.resolution=64",
    "coarse.grid=32",
    "coarse.target_faces=200",
    "refine.steps=2",
    "dynamic.n_nodes=16",
    "dynamic.graph=dijkstra",
    "dynamic.width=16",
    "dynamic.depth=2",
    "dynamic.skips=[1]",
    "dynamic.pos_freqs=2",
    "dynamic.time_freqs=2",
    "dynamic.frames_per_step=2",
    "dynamic.steps=2",
    "dynamic.tracks=false",
    "refine.sds_views=2",
    "dynamic.sds_views=2",
]


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    return write_tiny_model(tmp_path_factory.mktemp("m") / "stable-zero123-tiny",
                            "clip_camera_projection")  # fmt: skip


@pytest.fixture(scope="module")
def job(tmp_path_factory):
    from pipeline.synthetic import get_scene, write_dataset

    d = tmp_path_factory.mktemp("bend")
    write_dataset(get_scene("bend"), d, n_frames=T, resolution=64, supersample=1)
    j = tmp_path_factory.mktemp("job")
    run_pipeline(d / "ref_rgba", j, preset().with_overrides(SMALL), until="tracks")
    return j


def _cfg(model, *extra):
    return preset().with_overrides([*SMALL, f"guidance.model_path={model}", *extra])


def _copy(job, dest, names=("input", "input.json", "config.json", "preprocess", "coarse")):
    dest.mkdir()
    for n in names:
        (shutil.copytree if (job / n).is_dir() else shutil.copy2)(job / n, dest / n)
    return dest


def test_refine_runs_with_zero123(job, model, tmp_path):
    j = _copy(job, tmp_path / "j")
    run_stage(j, "refine", _cfg(model, "refine.guidance=zero123"))
    m = load_refine(j / "refine").metrics
    assert m["steps"] == 2 and m["finite"]
    assert math.isfinite(m["final_losses"]["sds"]) and m["final_losses"]["sds"] > 0


def test_refine_with_zero123_resumes_to_the_same_result(job, model, tmp_path):
    """The SDS draws (views, timesteps, noise) come from the checkpointed generators."""
    cfg = _cfg(model, "refine.guidance=zero123", "refine.steps=3", "checkpoint_every=1")
    straight = _copy(job, tmp_path / "a")
    run_stage(straight, "refine", cfg)
    resumed = _copy(job, tmp_path / "b")
    calls = {"n": 0}

    def stop():
        calls["n"] += 1
        return calls["n"] > 2

    with pytest.raises(StageInterrupted):
        run_stage(resumed, "refine", cfg, should_stop=stop)
    run_stage(resumed, "refine", cfg)
    a, b = load_refine(straight / "refine"), load_refine(resumed / "refine")
    assert b.metrics["resumed_from_step"] == 2
    torch.testing.assert_close(a.mesh.verts, b.mesh.verts, atol=1e-6, rtol=0)
    torch.testing.assert_close(a.gaussians.colors, b.gaussians.colors, atol=1e-6, rtol=0)


def test_refine_sds_gradient_reaches_the_surface_gaussians(job, model):
    cfg = _cfg(model, "refine.guidance=zero123")
    pre, ref = load_preprocess(job / "preprocess"), load_refine(job / "refine")
    term = load_sds(cfg, "refine", torch.device("cpu"))
    cond = term.condition(pre.frames.rgb[:1], pre.camera)
    verts = ref.mesh.verts.float().clone().requires_grad_(True)
    colors = ref.gaussians.colors.float().clone().requires_grad_(True)
    scales = ref.gaussians.log_scales.float().clone().requires_grad_(True)
    sg = dataclasses.replace(ref.gaussians, colors=colors, log_scales=scales)
    g = surface_gaussians_to_gaussians(verts, ref.mesh.faces.long(), sg)
    loss = term([g], cond, step=0, total=2, rng=np.random.default_rng(0),
                generator=torch.Generator().manual_seed(0))  # fmt: skip
    loss.backward()
    assert torch.isfinite(loss)
    assert term.last is not None and term.last.latents.shape[0] == 2  # sds_views
    for p in (verts, colors, scales):
        assert torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0


def test_dynamic_runs_with_zero123(job, model, tmp_path):
    j = _copy(job, tmp_path / "j", ("input", "input.json", "config.json", "preprocess",
                                    "coarse", "refine", "tracks"))  # fmt: skip
    run_stage(j, "dynamic", _cfg(model, "dynamic.guidance=zero123"))
    from pipeline.stages import dynamic

    m = dynamic.load(j / "dynamic").metrics
    assert m["steps"] == 2 and m["finite"]
    assert math.isfinite(m["final_losses"]["sds"])


def test_dynamic_sds_reaches_the_network_and_each_frame_conditions_its_views(job, model):
    cfg = _cfg(model, "dynamic.guidance=zero123")
    dcfg = cfg.dynamic
    pre, ref = load_preprocess(job / "preprocess"), load_refine(job / "refine")
    graph, _ = build_or_load_graph(ref.mesh, graph_config(dcfg, 0), job / "graph.npz")
    rest = RestModel(ref, graph, dcfg, torch.device("cpu"))
    objective = Objective(rest, pre, dcfg, torch.device("cpu"))
    term = load_sds(cfg, "dynamic", torch.device("cpu"))
    cond = term.condition(pre.frames.rgb, objective.camera)
    assert cond.n == T  # one condition per frame
    torch.manual_seed(0)
    net = DeformationNetwork(network_config(dcfg, rest.verts))
    idx = np.array([0, 2])
    seen = {}

    def novel(scenes, i):
        rows = cond.rows(i.tolist())
        seen["rows"] = rows
        return term(scenes, rows, step=0, total=2, rng=np.random.default_rng(1),
                    generator=torch.Generator().manual_seed(1))  # fmt: skip

    total, terms, _ = objective(net, idx, novel)
    assert terms["sds"].requires_grad and torch.isfinite(terms["sds"])
    # 2 frames x 2 views: the views of frame 2 are conditioned on frame 2's image
    assert term.last.latents.shape[0] == 4
    assert torch.equal(seen["rows"].clip[1], cond.clip[2])
    assert torch.equal(seen["rows"].latents[0], cond.latents[0])
    assert not torch.equal(cond.latents[0], cond.latents[2])
    # guidance=none adds nothing: the rest of the loss is the same
    plain, plain_terms, _ = objective(net, idx)
    assert "sds" not in plain_terms
    torch.testing.assert_close(total - plain, dcfg.w_sds * terms["sds"], rtol=1e-4, atol=1e-6)
    terms["sds"].backward()
    grads = [p.grad for p in net.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(gr).all() for gr in grads)
    assert sum(float(gr.abs().sum()) for gr in grads) > 0


def test_a_stage_without_a_model_folder_fails_clearly(job, tmp_path):
    j = _copy(job, tmp_path / "j")
    cfg = preset().with_overrides([*SMALL, "refine.guidance=zero123"])
    with pytest.raises(GuidanceUnavailable, match="guidance.model_path is not set") as e:
        run_stage(j, "refine", cfg)
    assert e.value.code == "guidance_unavailable"
    cfg = cfg.with_overrides({"guidance.model_path": str(tmp_path / "absent")})
    with pytest.raises(GuidanceUnavailable, match="does not exist"):
        run_stage(j, "refine", cfg)


COARSE_GS = [
    "coarse.method=gaussians",
    "coarse.gs_steps=4",
    "coarse.gs_init=64",
    "coarse.gs_max=128",
    "coarse.gs_densify_every=2",
    "coarse.gs_prune_opacity=0.05",
    "coarse.poisson_grid=16",
    "coarse.sds_views=2",
    "coarse.guidance=zero123",
]


def test_coarse_gaussians_run_with_zero123(job, model, tmp_path):
    """The paper's static stage: SDS on the free Gaussians, conditioned on the reference
    frame; a run stopped midway resumes to the straight run's mesh (the SDS draws come
    from the checkpointed generators)."""
    cfg = _cfg(model, *COARSE_GS, "checkpoint_every=1")
    straight = _copy(job, tmp_path / "a", ("input", "input.json", "config.json", "preprocess"))
    run_stage(straight, "coarse", cfg)
    from pipeline.stages import coarse

    res = coarse.load(straight / "coarse")
    m = res.metrics["info"]["gaussians"]
    assert m["novel_view_loss"] and m["steps"] == 4
    # the route's mesh is watertight with the guidance term too
    faces = res.mesh.faces.numpy()
    assert remesh.is_watertight(faces)
    assert remesh.signed_volume(res.mesh.verts.numpy(), faces) > 0
    assert math.isfinite(m["final_losses"]["novel"]) and m["final_losses"]["novel"] > 0
    resumed = _copy(job, tmp_path / "b", ("input", "input.json", "config.json", "preprocess"))
    calls = {"n": 0}

    def stop():
        calls["n"] += 1
        return calls["n"] > 2

    with pytest.raises(StageInterrupted):
        run_stage(resumed, "coarse", cfg, should_stop=stop)
    run_stage(resumed, "coarse", cfg)
    a, b = coarse.load(straight / "coarse"), coarse.load(resumed / "coarse")
    assert b.metrics["info"]["gaussians"]["resumed_from_step"] == 2
    torch.testing.assert_close(a.mesh.verts, b.mesh.verts, atol=1e-5, rtol=0)


def test_coarse_sds_gradient_reaches_the_gaussians(job, model):
    from pipeline.stages import coarse_gaussians
    from pipeline.stages.sds import ViewsSds
    from pipeline.structures import Gaussians

    cfg = _cfg(model, *COARSE_GS)
    pre = load_preprocess(job / "preprocess")
    term = load_sds(cfg, "coarse", torch.device("cpu"))
    hook = ViewsSds(term, term.condition(pre.frames.rgb[:1], pre.camera))
    gen = torch.Generator().manual_seed(0)
    params = {
        k: v.requires_grad_(True) for k, v in coarse_gaussians.init_params(64, 0.5, gen).items()
    }
    g = coarse_gaussians._activate(params)
    assert isinstance(g, Gaussians)
    cams = hook.cameras(np.random.default_rng(0))
    assert len(cams) == 2 and cams[0].distance == pre.camera.distance
    views = coarse_gaussians._render_views(g, cams, "auto")
    loss = hook(views, cams, 0, 4, generator=gen)
    loss.backward()
    assert torch.isfinite(loss) and term.last is not None
    # the hook is w_sds x the term's SDS loss
    torch.testing.assert_close(loss, cfg.coarse.w_sds * term.last.loss, rtol=1e-6, atol=0)
    for k in ("means", "color_logit", "log_scales"):
        assert torch.isfinite(params[k].grad).all() and params[k].grad.abs().sum() > 0
