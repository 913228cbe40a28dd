"""The dynamic stage on a tiny synthetic scene, through the runner: contract shapes, the rest
pose at step 0, learning, graph cache, stop/resume and SIGKILL/resume."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch

from pipeline.config import preset
from pipeline.deform import load_graph, skin
from pipeline.geometry.binding import surface_gaussians_to_gaussians
from pipeline.runner import CollectingSink, StageInterrupted, read_manifest, run_pipeline, run_stage
from pipeline.stages import dynamic
from pipeline.stages.artifacts import load_preprocess, load_refine

T = 4
SMALL = [
    f"preprocess.n_frames={T}",
    "preprocess.resolution=64",
    "coarse.grid=40",
    "coarse.target_faces=400",
    "refine.steps=10",
    "dynamic.n_nodes=24",
    "dynamic.graph=dijkstra",
    "dynamic.width=32",
    "dynamic.depth=2",
    "dynamic.skips=[1]",
    "dynamic.pos_freqs=2",
    "dynamic.time_freqs=2",
    "dynamic.frames_per_step=2",
    "dynamic.lr=0.005",
    # the paper's loss weights: the preview's stiffer ones (ARAP 50, strain 1000, RGB 1000)
    # need more than these 80 steps of a tiny net to show the learning this file checks
    "dynamic.w_ref=5000",
    "dynamic.w_arap=5",
    "dynamic.w_strain=0",
    "checkpoint_every=5",
]
STEPS = 80
STATIC = ("input", "input.json", "config.json", "preprocess", "coarse", "refine", "tracks")


def _cfg(*extra: str):
    return preset().with_overrides([*SMALL, f"dynamic.steps={STEPS}", *extra])


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from pipeline.synthetic import get_scene, write_dataset

    d = tmp_path_factory.mktemp("bend")
    write_dataset(get_scene("bend"), d, n_frames=T, resolution=64, supersample=1)
    return d


@pytest.fixture(scope="module")
def done_job(tmp_path_factory, scene):
    job = tmp_path_factory.mktemp("job")
    sink = CollectingSink()
    run_pipeline(scene / "ref_rgba", job, _cfg(), until="dynamic", sink=sink)
    return job, sink


def _static_copy(job: Path, dest: Path, with_graph: bool = False) -> Path:
    dest.mkdir(parents=True, exist_ok=True)
    for name in STATIC:
        src = job / name
        if src.is_dir():
            shutil.copytree(src, dest / name)
        else:
            shutil.copy2(src, dest / name)
    if with_graph:
        (dest / "dynamic").mkdir()
        shutil.copy2(job / "dynamic" / "graph.npz", dest / "dynamic" / "graph.npz")
    return dest


def test_output_follows_the_contract(done_job):
    job, sink = done_job
    res = dynamic.load(job / "dynamic")
    ref = load_refine(job / "refine")
    V, N = ref.mesh.n_verts, ref.gaussians.n
    assert res.n_frames == T
    assert res.verts.shape == (T, V, 3) and res.vert_rot_log.shape == (T, V, 3)
    assert res.gs_means.shape == (T, N, 3) and res.gs_scales.shape == (T, N, 3)
    assert res.gs_quats_wxyz.shape == (T, N, 4)
    assert res.gs_opacities.shape == (N,) and res.gs_colors.shape == (N, 3)
    for a in (res.verts, res.vert_rot_log, res.gs_means, res.gs_quats_wxyz, res.gs_scales):
        assert a.dtype == np.float32 and np.isfinite(a).all()
    np.testing.assert_allclose(np.linalg.norm(res.gs_quats_wxyz, axis=-1), 1.0, atol=1e-5)
    assert (res.gs_scales > 0).all()
    assert 0 <= res.gs_opacities.min() and res.gs_opacities.max() <= 1
    assert 0 <= res.gs_colors.min() and res.gs_colors.max() <= 1
    np.testing.assert_allclose(res.times, np.arange(T) / (T - 1), atol=1e-7)
    assert res.fps > 0
    # the frozen appearance and the rest mesh are the refine stage's
    torch.testing.assert_close(res.rest_mesh.verts, ref.mesh.verts.float())
    assert torch.equal(res.rest_mesh.faces, ref.mesh.faces.long())
    torch.testing.assert_close(res.gaussians.colors, ref.gaussians.colors.float())
    torch.testing.assert_close(
        torch.from_numpy(res.gs_opacities), torch.sigmoid(ref.gaussians.opacity_logit.float())
    )
    d = job / "dynamic"
    for name in ("result.npz", "graph.npz", "net.pt", "metrics.json", "manifest.json"):
        assert (d / name).is_file(), name
    assert not (d / "checkpoint.pt").exists()
    assert sorted(p.name for p in (d / "ref_render").glob("*.png")) == [
        f"frame_{i:04d}.png" for i in range(T)
    ]
    m = json.loads((d / "metrics.json").read_text())
    assert len(m["ref_psnr"]) == T and m["ref_psnr_mean"] == pytest.approx(np.mean(m["ref_psnr"]))
    assert m["graph"]["nodes"] == 24 and m["graph"]["metric"] == "geodesic:dijkstra"
    reports = [p for p in sink.reports if p.stage == "dynamic"]
    assert reports[-1].step == STEPS and {"ref", "mask", "arap", "normal"} <= set(
        reports[-1].losses
    )
    # the network file reproduces the stored frames
    net = dynamic.load_network(d)
    g = load_graph(d / "graph.npz")
    with torch.no_grad():
        tf = net(g.node_positions.float(), torch.from_numpy(res.times))
        sk = skin(res.rest_mesh.verts.float(), g, tf, "hybrid")
    np.testing.assert_allclose(sk.verts.numpy(), res.verts, atol=1e-5)


def test_a_short_run_learns_the_motion(done_job):
    job, _ = done_job
    m = dynamic.load(job / "dynamic").metrics
    # bend: the rest pose fits frame 0 only; 80 steps of a tiny net must gain on the others
    gain = np.array(m["ref_psnr"]) - np.array(m["rest_psnr"])
    assert gain[1:].mean() > 3.0, (m["ref_psnr"], m["rest_psnr"])
    assert m["ref_mask_iou_mean"] > m["rest_mask_iou_mean"] + 0.02
    assert m["max_vertex_motion"] > 0.02
    assert m["motion_collapsed"] is False


def test_step_zero_is_the_rest_pose(done_job, tmp_path):
    job, _ = done_job
    j = _static_copy(job, tmp_path / "j", with_graph=True)
    run_stage(j, "dynamic", _cfg("dynamic.steps=0"))
    res = dynamic.load(j / "dynamic")
    ref = load_refine(j / "refine")
    rest = ref.mesh.verts.float().numpy()
    # identity node transforms: float32 rounding of Σ w = 1 is all that may differ
    assert np.abs(res.verts - rest[None]).max() < 1e-6
    assert np.count_nonzero(res.vert_rot_log) == 0
    g = surface_gaussians_to_gaussians(ref.mesh.verts.float(), ref.mesh.faces, ref.gaussians)
    for i in range(T):
        assert np.abs(res.gs_means[i] - g.means.numpy()).max() < 1e-6
        assert np.abs(res.gs_scales[i] - g.scales.numpy()).max() < 1e-7
        dots = np.abs((res.gs_quats_wxyz[i] * g.quats_wxyz.numpy()).sum(-1))
        assert dots.min() > 1 - 1e-6
    m = res.metrics
    np.testing.assert_allclose(m["ref_psnr"], m["rest_psnr"], atol=1e-3)
    assert m["motion_collapsed"] is True  # no step: nothing moves, and the stage says so
    assert m["graph"]["cached"] is True  # the graph came from graph.npz


def test_graph_cache_is_keyed_by_config(done_job, tmp_path):
    job, _ = done_job
    j = _static_copy(job, tmp_path / "j", with_graph=True)
    run_stage(j, "dynamic", _cfg("dynamic.steps=0", "dynamic.graph=euclidean"))
    g = json.loads((j / "dynamic" / "metrics.json").read_text())["graph"]
    assert g["cached"] is False and g["metric"] == "euclidean"
    assert load_graph(j / "dynamic" / "graph.npz").metric == "euclidean"


@pytest.mark.parametrize("extra", [(), ("dynamic.relift=true",)], ids=["plain", "relift"])
def test_stop_and_resume_equals_a_straight_run(done_job, tmp_path, extra):
    """With ``relift`` the re-lifted tracks (at steps 7, 12 and 17 of 20) are part of the
    checkpoint: stopping at 12 and resuming matches the straight run."""
    job, _ = done_job
    j = _static_copy(job, tmp_path / "j", with_graph=True)
    calls = {"n": 0}

    def stop_after_12():
        calls["n"] += 1
        return calls["n"] > 12

    cfg = _cfg("dynamic.steps=20", *extra)
    with pytest.raises(StageInterrupted) as exc:
        run_stage(j, "dynamic", cfg, should_stop=stop_after_12)
    assert exc.value.step == 12
    assert (j / "dynamic" / "checkpoint.pt").exists()
    sink = CollectingSink()
    run_stage(j, "dynamic", cfg, sink=sink)
    assert sink.started == [("dynamic", 12)]
    resumed = dynamic.load(j / "dynamic")
    assert resumed.metrics["resumed_from_step"] == 12
    k = _static_copy(job, tmp_path / "k", with_graph=True)
    run_stage(k, "dynamic", cfg)
    straight = dynamic.load(k / "dynamic")
    np.testing.assert_allclose(resumed.verts, straight.verts, atol=1e-6)
    np.testing.assert_allclose(resumed.gs_means, straight.gs_means, atol=1e-6)


def test_sigkill_during_dynamic_resumes_from_the_last_checkpoint(done_job, scene, tmp_path):
    job, _ = done_job
    j = _static_copy(job, tmp_path / "j")
    steps = 150
    sets = [*SMALL, f"dynamic.steps={steps}"]
    cli = "import sys; from pipeline.cli import main; sys.exit(main())"
    cmd = [sys.executable, "-c", cli, "run", str(scene / "ref_rgba"), "--out", str(j),
           "--until", "dynamic", "--quiet"]  # fmt: skip
    for s in sets:
        cmd += ["--set", s]
    proc = subprocess.Popen(cmd, env=dict(os.environ), stderr=subprocess.PIPE)
    ckpt = j / "dynamic" / "checkpoint.pt"
    deadline = time.monotonic() + 120
    try:
        while not ckpt.exists():
            assert proc.poll() is None, proc.stderr.read().decode()[-2000:]
            assert time.monotonic() < deadline, "no dynamic checkpoint within 120 s"
            time.sleep(0.05)
        time.sleep(0.3)  # let it get a bit further than the first checkpoint
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert read_manifest(j / "dynamic") is None  # it did not finish
    saved = torch.load(ckpt, map_location="cpu", weights_only=True)["step"]
    assert 0 < saved < steps and saved % 5 == 0
    sink = CollectingSink()
    run_pipeline(scene / "ref_rgba", j, preset().with_overrides(sets), until="dynamic", sink=sink)
    skipped = {s for s, was_skipped, _ in sink.finished if was_skipped}
    assert skipped == {"preprocess", "coarse", "refine", "tracks"}
    assert sink.started == [("dynamic", saved)]
    m = dynamic.load(j / "dynamic").metrics
    assert m["resumed_from_step"] == saved and m["steps"] == steps
    reports = [p.step for p in sink.reports if p.stage == "dynamic"]
    assert reports[0] > saved and reports[-1] == steps


def test_rejects_guidance_it_does_not_have(done_job, tmp_path):
    from pipeline.stages.errors import GuidanceUnavailable

    j = _static_copy(done_job[0], tmp_path / "j")
    with pytest.raises(GuidanceUnavailable):
        run_stage(j, "dynamic", _cfg("dynamic.guidance=zero123"))


def test_frame_sampling_curriculum():
    cfg = preset().with_overrides(["dynamic.frames_per_step=3", "dynamic.time_warmup=0.5"]).dynamic
    windows = [dynamic.frame_window(s, 100, 16, cfg) for s in range(100)]
    assert windows[0] == 3 and windows[-1] == 16 and windows[49] == 16
    assert all(a <= b for a, b in zip(windows, windows[1:]))
    assert dynamic.frame_window(0, 100, 16, cfg.model_copy(update={"time_warmup": 0.0})) == 16
    rng = np.random.default_rng(0)
    for w in (3, 5, 16):
        idx = dynamic.sample_frames(rng, w, 3)
        assert len(set(idx.tolist())) == 3 and idx.max() < w
    assert dynamic.sample_frames(rng, 2, 3).tolist() == [0, 1]
    a = dynamic.sample_frames(np.random.default_rng(7), 16, 4)
    b = dynamic.sample_frames(np.random.default_rng(7), 16, 4)
    assert a.tolist() == b.tolist()


def test_config_presets_and_ablation_switches():
    paper = preset("paper").dynamic
    assert (paper.n_nodes, paper.k, paper.steps, paper.frames_per_step) == (1024, 4, 2000, 8)
    assert paper.lr == pytest.approx(3.2e-4) and (paper.width, paper.depth) == (256, 8)
    assert (paper.w_ref, paper.w_mask, paper.w_normal) == (5000, 500, 10)
    assert 1 <= paper.w_arap <= 10 and paper.graph == "heat" and paper.skinning == "hybrid"
    pv = preset().with_overrides(["dynamic.arap=off", "dynamic.graph=euclidean"]).dynamic
    assert pv.arap is False and pv.graph == "euclidean"
    with pytest.raises(ValueError):
        preset().with_overrides(["dynamic.skips=[4]"])  # preview depth is 4
    with pytest.raises(ValueError):
        preset().with_overrides(["dynamic.skinning=linear"])
    cfg = preset().with_overrides(["dynamic.skinning=dqs"])
    assert cfg.stage_hash("dynamic") != preset().stage_hash("dynamic")
    assert cfg.stage_hash("refine") == preset().stage_hash("refine")


def test_load_reads_back_what_was_saved(done_job, tmp_path):
    job, _ = done_job
    res = dynamic.load(job / "dynamic")
    out = tmp_path / "copy"
    out.mkdir()
    dynamic.save_result(res, out)
    back = dynamic.load(out)
    for name in ("verts", "vert_rot_log", "gs_means", "gs_quats_wxyz", "gs_scales", "times"):
        assert np.array_equal(getattr(back, name), getattr(res, name)), name
    assert back.metrics == res.metrics and back.fps == res.fps
    assert back.gaussians.thickness == res.gaussians.thickness
    pre = load_preprocess(job / "preprocess")
    assert back.n_frames == pre.frames.n_frames
    with pytest.raises(dynamic.DynamicStageError):
        dynamic.load(tmp_path / "nothing")


@pytest.mark.slow
def test_preview_learns_the_bend_scene(tmp_path):
    """The preview preset end to end on a 128² bend (bench/dynamic.py runs the 256² suite)."""
    from pipeline.stages.dynamic_eval import GroundTruth, evaluate
    from pipeline.synthetic import get_scene, write_dataset

    data = tmp_path / "bend"
    write_dataset(get_scene("bend"), data, n_frames=8, resolution=128)
    job = tmp_path / "job"
    cfg = preset().with_overrides(["preprocess.n_frames=8", "preprocess.resolution=128"])
    run_pipeline(data / "ref.mp4", job, cfg, until="dynamic")
    res = dynamic.load(job / "dynamic")
    pre = load_preprocess(job / "preprocess")
    score = evaluate(
        res.verts,
        res.rest_mesh.verts.numpy(),
        res.rest_mesh.faces.numpy(),
        None,
        pre.record,
        GroundTruth.load(data),
        chamfer_samples=10_000,
    )
    assert res.metrics["ref_psnr_mean"] > 28
    assert score["chamfer_learned_hi"] < 0.5 * score["chamfer_static_hi"]


def test_rest_depth_scale_scales_the_relief_along_the_rays_and_keeps_frame_0(done_job):
    """``rest_depth_scale``: one learned log-scale of the rest shape's depth relief along the
    reference rays. At log(0.5) the ray-depth range halves about its middle, every vertex
    projects where it did (frame 0 looks the same), and the scale gets a gradient."""
    from pipeline.conventions.cameras import project_points

    job, _ = done_job
    ref = load_refine(job / "refine")
    cam = load_preprocess(job / "preprocess").camera
    cfg = _cfg("dynamic.rest_depth_scale=true").dynamic
    graph = load_graph(job / "dynamic" / "graph.npz")
    rest = dynamic.RestModel(ref, graph, cfg, torch.device("cpu"))
    assert rest.learns_shape and rest.rest_depth is None
    v0, g0 = rest.rest_shape()
    assert torch.allclose(v0, rest.verts, atol=1e-6)  # scale 1 at the start
    with torch.no_grad():
        rest.depth_log_scale.fill_(np.log(0.5))
    v, g = rest.rest_shape()
    centre = torch.as_tensor(cam.position, dtype=torch.float32)
    d0, d = (rest.verts - centre).norm(dim=-1), (v - centre).norm(dim=-1)
    assert float(d.max() - d.min()) == pytest.approx(0.5 * float(d0.max() - d0.min()), rel=1e-4)
    uv0, _ = project_points(rest.verts.double(), cam.viewmat, cam.K)
    uv, _ = project_points(v.double(), cam.viewmat, cam.K)
    assert float((uv - uv0).abs().max()) < 1e-3
    assert torch.equal(g.node_positions, v[graph.node_vertex])
    assert float(rest.rest_edge_lengths(v).mean()) < float(rest.rest_edge_len.mean())
    v.sum().backward()
    assert rest.depth_log_scale.grad is not None and torch.isfinite(rest.depth_log_scale.grad)


def _node_field(rest, scale: float, ang: float) -> torch.nn.Module:
    """A stand-in for Ψ: every node turned by ``ang`` about the vertical axis through the
    origin and scaled by ``scale`` about it (node k moves by (scale R - I) p_k), at every
    time."""
    from pipeline.deform.transforms import NodeTransforms

    nodes = rest.graph.node_positions
    n = nodes.shape[0]
    c, s_ = np.cos(ang), np.sin(ang)
    R = torch.tensor([[c, 0.0, s_], [0.0, 1.0, 0.0], [-s_, 0.0, c]], dtype=torch.float32)
    q = torch.tensor([np.cos(ang / 2), 0.0, np.sin(ang / 2), 0.0], dtype=torch.float32)

    class Field(torch.nn.Module):
        def forward(self, p, tau):
            t = tau.shape[0]
            return NodeTransforms(
                quat_wxyz=q.expand(t, n, 4),
                S=(scale * torch.eye(3)).expand(t, n, 3, 3),
                t=(scale * nodes @ R.T - nodes).expand(t, n, 3),
                eta=torch.full((t, n), 0.5),
            )

    return Field()


def test_volume_term_is_zero_for_a_turn_and_charges_a_squeeze(done_job):
    """``w_volume``: the objective's volume term is the mean squared relative volume change
    of the skinned mesh. Here Ψ's output is replaced by a rigid turn of every node (0 up to
    rounding) and by a sideways squeeze of the vertices ((1 - c)^2 on the one segment)."""
    from pipeline.stages.dynamic_objective import Objective

    job, _ = done_job
    cfg = _cfg("dynamic.w_volume=1000", "dynamic.tracks=false").dynamic
    ref = load_refine(job / "refine")
    pre = load_preprocess(job / "preprocess")
    graph = load_graph(job / "dynamic" / "graph.npz")
    rest = dynamic.RestModel(ref, graph, cfg, torch.device("cpu"))
    obj = Objective(rest, pre, cfg, torch.device("cpu"))
    assert obj.rest_volumes.shape == (1,) and float(obj.rest_volumes[0]) > 0
    _, terms, _ = obj(_node_field(rest, 1.0, 0.6), np.array([0, 1]))
    assert float(terms["volume"]) < 1e-8
    from pipeline.losses.volume import volume_change

    c = 0.8
    squeezed = rest.verts * torch.tensor([c, 1.0, 1.0])
    got = float(volume_change(squeezed[None], rest.faces, obj.volume_labels, obj.rest_volumes))
    assert got == pytest.approx((1 - c) ** 2, rel=1e-4)


def test_ball_strain_setting_reaches_the_objective(done_job):
    """``dynamic.strain_radius`` > 0: the objective's strain term is ``ball_strain`` over
    balls of that many object radii: 0 for a rigid turn of every node, ``ball_strain`` of
    the skinned vertices for a scale of the nodes."""
    from pipeline.losses.tracks import ball_average, ball_strain
    from pipeline.stages.dynamic_objective import Objective

    job, _ = done_job
    ref = load_refine(job / "refine")
    pre = load_preprocess(job / "preprocess")
    graph = load_graph(job / "dynamic" / "graph.npz")
    cfg = _cfg(
        "dynamic.w_strain=1000",
        "dynamic.strain_radius=0.3",
        "dynamic.tracks=false",
        "dynamic.rigidity_robust=0",  # the quadratic form, compared below
    )
    rest = dynamic.RestModel(ref, graph, cfg.dynamic, torch.device("cpu"))
    obj = Objective(rest, pre, cfg.dynamic, torch.device("cpu"))
    assert obj.strain_ball is not None
    want = ball_average(rest.verts, 0.3 * obj.radius).to_dense()
    assert torch.allclose(obj.strain_ball.to_dense(), want)
    _, terms, _ = obj(_node_field(rest, 1.0, 0.6), np.array([0, 1]))
    assert float(terms["strain"]) < 1e-8
    _, terms, _ = obj(_node_field(rest, 1.1, 0.0), np.array([0, 1]))
    sk, _ = rest.deform(_node_field(rest, 1.1, 0.0), obj.times[:2])
    direct = ball_strain(sk.verts, rest.edges, rest.rest_edge_len, obj.strain_ball)
    assert float(terms["strain"]) == pytest.approx(float(direct), rel=1e-5)
    # the nodes scale by 1.1; the skinned vertices by about that (DQS's half of the hybrid
    # blend carries no scale): a strain near, not at, 0.1^2
    assert 0.005 < float(terms["strain"]) < 0.0105


def test_coarse_mask_setting_reaches_the_objective(done_job):
    """``dynamic.w_mask_coarse`` > 0 adds ``mask_blur_l2`` of each sampled frame's rendered
    alpha against its mask (at ``mask_levels``), weighted into the total."""
    from pipeline.losses.image import mask_blur_l2
    from pipeline.render import render
    from pipeline.stages.dynamic_objective import WHITE, Objective

    job, _ = done_job
    ref = load_refine(job / "refine")
    pre = load_preprocess(job / "preprocess")
    graph = load_graph(job / "dynamic" / "graph.npz")
    idx = np.array([0, 2])
    net = _node_field(dynamic.RestModel(ref, graph, _cfg().dynamic, torch.device("cpu")), 1.0, 0.2)
    totals = {}
    for w in (0.0, 500.0):
        cfg = _cfg(f"dynamic.w_mask_coarse={w}", "dynamic.mask_levels=2", "dynamic.tracks=false")
        rest = dynamic.RestModel(ref, graph, cfg.dynamic, torch.device("cpu"))
        obj = Objective(rest, pre, cfg.dynamic, torch.device("cpu"))
        totals[w], terms, _ = obj(net, idx)
    _, dg = rest.deform(net, obj.times[idx])
    want = []
    for j, i in enumerate(idx):
        out = render(rest.frame_gaussians(dg, j), obj.camera, WHITE, backend=cfg.dynamic.backend)
        want.append(float(mask_blur_l2(out.alpha, obj.target_mask[i], 2, obj.blur_px)))
    assert float(terms["mask_coarse"]) == pytest.approx(np.mean(want), rel=1e-5)
    assert float(terms["mask_coarse"]) > 0
    assert float(totals[500.0] - totals[0.0]) == pytest.approx(
        500.0 * float(terms["mask_coarse"]), rel=1e-4
    )


def test_layer_configs_are_filled_from_the_dynamic_section_by_name():
    import dataclasses as dc

    from pipeline.deform import DeformNetConfig, GraphConfig
    from pipeline.stages.dynamic_model import graph_config, network_config

    cfg = preset().with_overrides(
        ["dynamic.n_nodes=77", "dynamic.graph=dijkstra", "dynamic.heat_t_coef=2.5",
         "dynamic.width=48", "dynamic.skips=[1, 2]", "dynamic.eta_bias_init=-1.5"]
    ).dynamic  # fmt: skip
    g, n = graph_config(cfg, seed=9), network_config(cfg, torch.zeros(3, 3))
    assert (g.n_nodes, g.metric, g.heat_t_coef, g.seed) == (77, "dijkstra", 2.5, 9)
    assert (n.width, n.skips, n.eta_bias_init) == (48, (1, 2), -1.5)
    # every field of the layers' configs is settable from the section (metric is its `graph`,
    # seed the job's) but the Dijkstra search radius (speed only)
    unset = {f.name for f in dc.fields(GraphConfig) if f.name not in type(cfg).model_fields}
    assert unset == {"metric", "seed", "dijkstra_radius_factor"}
    # and of Ψ's, but its pivot (from the rest mesh, by rotation_pivot)
    assert {f.name for f in dc.fields(DeformNetConfig) if f.name not in type(cfg).model_fields} == {
        "pivot"
    }


def test_rotation_pivot_centre_turns_the_mesh_rigidly_about_its_centre(done_job):
    """``dynamic.rotation_pivot=centre`` (the default): Ψ's pivot is the refined mesh's box
    centre, and one rotation at every node with a zero translation head is a rigid turn of
    the whole mesh about it (exact for every skinning mode); with the node pivot the same
    output turns each node in place, which is not a rigid motion of the mesh. net.pt keeps
    the pivot."""
    from pipeline.deform import DeformationNetwork
    from pipeline.stages.dynamic_model import network_config

    job, _ = done_job
    ref = load_refine(job / "refine")
    graph = load_graph(job / "dynamic" / "graph.npz")
    ang = 0.7
    c, s_ = np.cos(ang), np.sin(ang)
    R = torch.tensor([[c, 0.0, s_], [0.0, 1.0, 0.0], [-s_, 0.0, c]], dtype=torch.float32)

    def turning_net(cfg):
        net = DeformationNetwork(network_config(cfg, ref.mesh.verts))
        with torch.no_grad():  # heads' weights stay 0: the same output at every node
            net.head_rot.bias.copy_(torch.tensor([0.0, 0.0, np.tan(ang / 2), 0.0]))
        return net

    taus = torch.tensor([0.0, 1.0])
    v = ref.mesh.verts.float()
    centre = 0.5 * (v.min(0).values + v.max(0).values)
    want = (v - centre) @ R.T + centre
    for mode in ("lbs", "dqs", "hybrid"):
        cfg = _cfg(f"dynamic.skinning={mode}").dynamic
        rest = dynamic.RestModel(ref, graph, cfg, torch.device("cpu"))
        net = turning_net(cfg)
        assert net.config.pivot == pytest.approx(centre.tolist())
        with torch.no_grad():
            sk, dg = rest.deform(net, taus)
        assert (sk.verts - want).abs().max() < 1e-5
        g0 = rest.rest_gaussians.means
        assert (dg.means[1] - ((g0 - centre) @ R.T + centre)).abs().max() < 1e-5
    node_cfg = _cfg("dynamic.rotation_pivot=node").dynamic
    node = dynamic.RestModel(ref, graph, node_cfg, torch.device("cpu"))
    net = turning_net(node_cfg)
    assert net.config.pivot is None
    with torch.no_grad():
        sk, _ = node.deform(net, taus)
    assert (sk.verts[1] - want).norm(dim=-1).mean() > 0.05
    # the trained network's file carries its pivot
    assert dynamic.load_network(job / "dynamic").config.pivot == pytest.approx(centre.tolist())
