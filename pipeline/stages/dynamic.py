"""Stage 4, dynamic: learn the motion of the refined Gaussian-mesh model (paper §3.3).

Appearance is frozen (opacity, colour and the binding of the refine stage); only the
deformation network Ψ(p, τ) learns. Per step: ``frames_per_step`` frames are drawn (seeded),
Ψ gives every control node (R, S, t, η) at their times, the vertices follow by the chosen
skinning (``pipeline.deform.skin``), the surface Gaussians follow their faces
(``pipeline.deform.deform_surface_gaussians``), the reference view is rendered, and Adam
minimises

    w_ref · L2(rgb) + w_mask · L2(alpha, mask) + w_arap · ARAP + w_normal · NC'

(means over the sampled frames; ARAP with rest cotangent weights and the skinning
rotations R_v; NC' the normal consistency of the deformed mesh scaled by
(normal_edge_ref / mean rest edge)², see ``DynamicConfig``). With ``guidance = "zero123"``
it adds ``w_sds · SDS`` (paper 0.1) on ``sds_views`` random views (paper 2) of each sampled
frame, conditioned on that frame's image (``pipeline.stages.sds``, docs/guidance.md); with
``"none"`` (the default) there is no such term.

The deformation graph is built once on the refined mesh and cached in ``graph.npz`` (keyed
by the mesh digest and the graph config, so variants that change only the skinning or the
losses reuse it). Checkpoints (every ``checkpoint_every`` steps, and when asked to stop)
hold Ψ, the Adam state, the RNG states and the step; a resumed run continues from them.

Artifacts (``<job>/dynamic/``): ``result.npz`` (all T frames, see :class:`DynamicResult`),
``graph.npz``, ``net.pt``, ``metrics.json``, ``ref_render/frame_%04d.png``.
"""

from __future__ import annotations

import dataclasses
import logging
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from pipeline.config import DynamicConfig, PipelineConfig
from pipeline.conventions.cameras import project_points
from pipeline.deform import DeformationNetwork, DeformNetConfig
from pipeline.losses.image import mask_iou, psnr
from pipeline.render import render
from pipeline.stages.artifacts import (
    DYNAMIC_RESULT_NAME as RESULT_NAME,
)
from pipeline.stages.artifacts import (
    DynamicResult,
    PreprocessResult,
    RefineResult,
    write_png,
)
from pipeline.stages.artifacts import load_dynamic as load
from pipeline.stages.artifacts import save_dynamic as save_result
from pipeline.stages.context import (
    StageContext,
    StageInterrupted,
    atomic_torch_save,
    lr_factor,
    restore_rng_state,
    rng_state,
)
from pipeline.stages.dynamic_model import (
    GRAPH_NAME,
    RestModel,
    build_or_load_graph,
    graph_config,
    network_config,
)
from pipeline.stages.dynamic_objective import (
    Objective,
    TrackTargets,
    frame_window,
    relift_steps,
    sample_frames,
)
from pipeline.stages.errors import DynamicStageError
from pipeline.stages.refine import resolve_device
from pipeline.stages.sds import load_sds
from pipeline.stages.tracks import TracksResult
from pipeline.structures import Gaussians, TriMesh

__all__ = [  # the stage's API, and the parts its tests and benchmarks reach for
    "GRAPH_NAME",
    "RESULT_NAME",
    "DynamicResult",
    "DynamicStageError",
    "Inputs",
    "Objective",
    "RestModel",
    "TrackTargets",
    "build_or_load_graph",
    "frame_window",
    "graph_config",
    "load",
    "load_network",
    "network_config",
    "relift_steps",
    "run",
    "sample_frames",
    "save_result",
]

log = logging.getLogger(__name__)

NET_NAME = "net.pt"
RENDER_DIR = "ref_render"
WHITE = (1.0, 1.0, 1.0)
EVAL_CHUNK = 8  # frames deformed at once when writing the result (bounds memory)


@dataclass(frozen=True)
class Inputs:
    preprocess: PreprocessResult
    refine: RefineResult
    tracks: TracksResult


# -- the stage ----------------------------------------------------------------------------
def run(config: PipelineConfig, ctx: StageContext, inputs: Inputs) -> DynamicResult:
    threads = config.dynamic.torch_threads
    before = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        return _run(config, ctx, inputs)
    finally:
        torch.set_num_threads(before)


def _run(config: PipelineConfig, ctx: StageContext, inputs: Inputs) -> DynamicResult:
    cfg = config.dynamic
    pre, ref = inputs.preprocess, inputs.refine
    device = resolve_device(config.device)
    sds = load_sds(config, "dynamic", device)
    if ref.mesh.n_verts < cfg.k + 1:
        raise DynamicStageError(
            f"the refined mesh has {ref.mesh.n_verts} vertices; dynamic.k = {cfg.k} needs "
            f"at least {cfg.k + 1}"
        )
    np_rng = np.random.default_rng(config.seed)
    torch_gen = torch.Generator().manual_seed(config.seed)
    t_start = time.perf_counter()

    gcfg = graph_config(cfg, config.seed)
    t0 = time.perf_counter()
    graph, cached = build_or_load_graph(ref.mesh, gcfg, ctx.stage_dir / GRAPH_NAME)
    graph_s = time.perf_counter() - t0
    how = "cached" if cached else f"{graph_s:.1f} s"
    ctx.log(f"graph: {len(graph.node_vertex)} nodes, k={cfg.k}, {graph.metric} ({how})")
    rest = RestModel(ref, graph, cfg, device)
    objective = Objective(rest, pre, cfg, device, inputs.tracks)
    cond = None if sds is None else sds.condition(pre.frames.rgb, objective.camera)  # per frame
    if sds is not None:
        ctx.log(sds.describe())
    if objective.tracks is not None:
        ctx.log(f"track loss on {objective.tracks.n} lifted tracks")
    T = pre.frames.n_frames

    torch.manual_seed(config.seed)  # Ψ's trunk initialisation
    net = DeformationNetwork(network_config(cfg, rest.verts)).to(device)
    groups: list[dict] = [{"params": list(net.parameters()), "lr": cfg.lr, "base": cfg.lr}]
    if rest.rest_depth is not None:
        groups.append({"params": [rest.rest_depth], "lr": cfg.lr_rest_depth,
                       "base": cfg.lr_rest_depth})  # fmt: skip
    if rest.depth_log_scale is not None:
        groups.append({"params": [rest.depth_log_scale], "lr": cfg.lr_depth_scale,
                       "base": cfg.lr_depth_scale})  # fmt: skip
    opt = torch.optim.Adam(groups)
    start = 0
    state = ctx.load_checkpoint()
    if state is not None:
        net.load_state_dict(state["net"])
        if rest.rest_depth is not None and state.get("rest_depth") is not None:
            with torch.no_grad():
                rest.rest_depth.copy_(state["rest_depth"])
        if rest.depth_log_scale is not None and state.get("depth_log_scale") is not None:
            with torch.no_grad():
                rest.depth_log_scale.copy_(state["depth_log_scale"])
        opt.load_state_dict(state["optim"])
        restore_rng_state(state["rng"], np_rng, torch_gen)
        if objective.tracks is not None and state.get("tracks") is not None:
            objective.tracks.load_state(state["tracks"])
        start = int(state["step"])

    def save(step: int) -> None:
        ctx.save_checkpoint(
            {
                "step": step,
                "net": {k: v.detach().cpu() for k, v in net.state_dict().items()},
                "rest_depth": None
                if rest.rest_depth is None
                else rest.rest_depth.detach().cpu().clone(),
                "depth_log_scale": None
                if rest.depth_log_scale is None
                else rest.depth_log_scale.detach().cpu().clone(),
                "optim": opt.state_dict(),
                "rng": rng_state(np_rng, torch_gen),
                "tracks": None if objective.tracks is None else objective.tracks.state(),
            }
        )

    total = cfg.steps
    relifts = set(relift_steps(cfg)) if objective.tracks is not None else set()
    terms: dict[str, Tensor] = {}
    t_loop, c_loop = time.perf_counter(), time.process_time()
    for step in range(start, total):
        if ctx.should_stop():
            save(step)
            raise StageInterrupted(ctx.stage, step)
        for group in opt.param_groups:
            group["lr"] = group["base"] * lr_factor(step, total, cfg.lr_final_factor)
        if step in relifts:
            objective.relift(net)
            assert objective.tracks is not None
            ctx.log(
                f"step {step}: {objective.tracks.n_relifted} re-seeded tracks lifted through "
                "the current motion"
            )
        idx = sample_frames(np_rng, frame_window(step, total, T, cfg), cfg.frames_per_step)
        opt.zero_grad(set_to_none=True)
        novel = None
        if sds is not None:
            kw = {"step": step, "total": total, "rng": np_rng, "generator": torch_gen}
            novel = lambda scenes, i, kw=kw: sds(  # frame i's own condition row
                scenes, cond.rows(i.tolist()), backend=cfg.backend, **kw
            )
        loss, terms, rgb = objective(net, idx, novel)
        loss.backward()
        opt.step()
        ctx.step_done(
            step + 1,
            total,
            loss,
            terms,
            checkpoint_every=config.checkpoint_every,
            save=save,
            preview_rgb=rgb,
        )
    loop_s, loop_cpu = time.perf_counter() - t_loop, time.process_time() - c_loop
    steps_run = total - start

    net.eval()
    result = _final_result(net, rest, ref, pre, device)
    metrics = _evaluate(result, rest, pre, cfg, ctx.stage_dir)
    metrics["track_error_px"] = _track_errors(result, inputs.tracks, pre)
    # A ReLU trunk that died in training outputs the same transform for every time: the
    # result then does not move at all (seen once, bench htwist tracks_off at lr 2e-3).
    spread = float(metrics["max_vertex_motion"])
    metrics["motion_collapsed"] = bool(T > 1 and spread <= 1e-6 * float(pre.record.object_radius))
    if metrics["motion_collapsed"]:
        ctx.log(
            "warning: the learned motion does not change over time (the deformation "
            "network's hidden units died in training); try a lower dynamic.lr or another seed"
        )
    metrics.update(
        {
            "steps": total,
            "resumed_from_step": start,
            "frames": T,
            "verts": int(rest.verts.shape[0]),
            "faces": int(rest.faces.shape[0]),
            "gaussians": rest.n_gaussians,
            "graph": {
                "nodes": int(graph.node_vertex.shape[0]),
                "k": cfg.k,
                "metric": graph.metric,
                "cached": cached,
                "seconds": round(graph_s, 3),
            },
            "skinning": cfg.skinning,
            "seconds_per_step": loop_s / steps_run if steps_run else None,
            "cpu_seconds_per_step": loop_cpu / steps_run if steps_run else None,
            "seconds_this_run": time.perf_counter() - t_start,
            "final_losses": {k: float(v.detach()) for k, v in terms.items()},
            "rest_depth_scale": None
            if rest.depth_log_scale is None
            else float(torch.exp(rest.depth_log_scale.detach())),
            "nc_scale": rest.nc_scale,
            "mean_edge": rest.mean_edge,
        }
    )
    result = dataclasses.replace(result, metrics=metrics)
    save_result(result, ctx.stage_dir)
    atomic_torch_save(
        {"config": net.config.to_dict(), "state_dict": net.state_dict()},
        ctx.stage_dir / NET_NAME,
    )
    ctx.log(
        f"reference PSNR {metrics['ref_psnr_mean']:.2f} dB over {T} frames "
        f"(rest pose {metrics['rest_psnr_mean']:.2f} dB), mask IoU "
        f"{metrics['ref_mask_iou_mean']:.4f}"
    )
    return result


@torch.no_grad()
def _final_result(
    net: DeformationNetwork,
    rest: RestModel,
    ref: RefineResult,
    pre: PreprocessResult,
    device: torch.device,
) -> DynamicResult:
    times = np.asarray(pre.frames.times, np.float32)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("v", "r", "m", "q", "s")}
    for a in range(0, len(times), EVAL_CHUNK):
        tau = torch.from_numpy(times[a : a + EVAL_CHUNK]).to(device)
        sk, dg = rest.deform(net, tau)
        parts["v"].append(sk.verts.cpu().numpy())
        parts["r"].append(sk.rot_log.cpu().numpy())
        parts["m"].append(dg.means.cpu().numpy())
        parts["q"].append(dg.quats_wxyz.cpu().numpy())
        parts["s"].append(dg.scales.cpu().numpy())
    cat = {k: np.concatenate(v).astype(np.float32) for k, v in parts.items()}
    g = rest.rest_gaussians
    mesh = ref.mesh
    rest_v = rest.rest_shape()[0].detach().cpu().float()
    return DynamicResult(
        rest_mesh=TriMesh(rest_v, mesh.faces.long(), mesh.vert_colors),
        gaussians=ref.gaussians,
        times=times,
        fps=float(pre.frames.fps),
        verts=cat["v"],
        vert_rot_log=cat["r"],
        gs_means=cat["m"],
        gs_quats_wxyz=cat["q"],
        gs_scales=cat["s"],
        gs_opacities=g.opacities.cpu().numpy().astype(np.float32),
        gs_colors=g.colors.cpu().numpy().astype(np.float32),
        metrics={},
    )


@torch.no_grad()
def _evaluate(
    result: DynamicResult, rest: RestModel, pre: PreprocessResult, cfg: DynamicConfig, out: Path
) -> dict:
    """Reference-view renders of all frames at the working resolution, PSNR and mask IoU per
    frame, and the same for the unmoved rest pose (what the motion gained)."""
    from pipeline.conventions import reference_camera

    cam = reference_camera(pre.record.resolution)
    render_dir = out / RENDER_DIR
    render_dir.mkdir(parents=True, exist_ok=True)
    for stale in render_dir.glob("frame_*.png"):
        if int(stale.stem.split("_")[1]) >= result.n_frames:
            stale.unlink()
    rest_out = render(rest.rest_gaussians, cam, WHITE, backend=cfg.backend)
    rest_out_rgb = rest_out.rgb.cpu().numpy()
    rest_alpha = rest_out.alpha.cpu().numpy()
    p, iou, p0, iou0 = [], [], [], []
    for i in range(result.n_frames):
        f = result.frame_gaussians(i)
        dev = rest.verts.device
        g = Gaussians(
            f.means.to(dev),
            f.quats_wxyz.to(dev),
            f.scales.to(dev),
            rest.rest_gaussians.opacities,
            rest.rest_gaussians.colors,
        )
        o = render(g, cam, WHITE, backend=cfg.backend)
        rgb = o.rgb.cpu().numpy()
        alpha = o.alpha.cpu().numpy()
        p.append(psnr(rgb, pre.frames.rgb[i]))
        iou.append(mask_iou(alpha, pre.frames.masks[i]))
        p0.append(psnr(rest_out_rgb, pre.frames.rgb[i]))
        iou0.append(mask_iou(rest_alpha, pre.frames.masks[i]))
        write_png(render_dir / f"frame_{i:04d}.png", np.dstack([rgb, alpha]))
    finite = bool(np.isfinite(result.verts).all() and np.isfinite(result.gs_means).all())
    return {
        "ref_psnr": p,
        "ref_psnr_mean": float(np.mean(p)),
        "ref_mask_iou": iou,
        "ref_mask_iou_mean": float(np.mean(iou)),
        "rest_psnr": p0,
        "rest_psnr_mean": float(np.mean(p0)),
        "rest_mask_iou_mean": float(np.mean(iou0)),
        "max_vertex_motion": float(np.linalg.norm(result.verts - result.verts[:1], axis=-1).max()),
        "finite": finite,
    }


def _track_errors(result: DynamicResult, tracks: TracksResult, pre: PreprocessResult) -> list:
    """Per frame, the median distance (working pixels) between the result's surface points
    and the lifted tracks the tracker flags visible (None where there are none)."""
    keep = np.nonzero(tracks.lifted)[0]
    if len(keep) == 0 or tracks.xy.shape[0] != result.n_frames:
        return []
    tri = result.rest_mesh.faces.numpy()[tracks.face[keep]]
    pts = (result.verts[:, tri] * tracks.bary[keep][None, :, :, None]).sum(-2)
    uv, _ = project_points(torch.from_numpy(pts), pre.camera.viewmat, pre.camera.K)
    scale = pre.record.resolution / float(tracks.resolution)
    err = np.linalg.norm(uv.numpy() - tracks.xy[:, keep] * scale, axis=-1)
    vis = tracks.visible[:, keep]
    return [float(np.median(err[t][vis[t]])) if vis[t].any() else None for t in range(len(err))]


def load_network(stage_dir: Path) -> DeformationNetwork:
    """The trained Ψ of a finished dynamic stage (``net.pt``)."""
    state = torch.load(Path(stage_dir) / NET_NAME, map_location="cpu", weights_only=True)
    net = DeformationNetwork(DeformNetConfig.from_dict(state["config"]))
    net.load_state_dict(state["state_dict"])
    return net
