"""Stage 3, refine: SuGaR refinement of the coarse mesh with surface-bound Gaussians.

6 flat Gaussians per face (``pipeline.geometry.binding``); the vertices and every Gaussian
attribute (in-plane angle, two log-scales, opacity logit, RGB colour) are optimised jointly
with Adam against the reference frame: ``w_rgb * L2(rgb) + w_mask * L2(alpha, mask)`` (the
paper's 1000 / 500), plus ``w_normal * normal consistency`` and
``w_laplacian * Laplacian / mean edge length`` so the unseen back stays smooth. With
``guidance = "zero123"`` it adds ``w_sds * SDS`` (paper 0.1) on ``sds_views`` random views
conditioned on the reference frame (``pipeline.stages.sds``, docs/guidance.md); with
``"none"`` (the default) there is no such term.

Checkpoints (every ``checkpoint_every`` steps, and when asked to stop) hold the parameters,
the Adam state, the RNG states and the step; a resumed run continues from them.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.config import PipelineConfig, RefineConfig
from pipeline.geometry.binding import (
    bake_vertex_colors,
    bind_surface_gaussians,
    surface_gaussians_to_gaussians,
)
from pipeline.geometry.mesh_ops import unique_edges
from pipeline.losses.image import mask_iou, mask_l2, psnr, rgb_l2
from pipeline.losses.mesh_reg import (
    cot_laplacian,
    face_pairs,
    laplacian_smoothing,
    normal_consistency,
    uniform_laplacian,
)
from pipeline.render import render
from pipeline.stages.artifacts import (
    CoarseResult,
    PreprocessResult,
    RefineResult,
    load_refine,
    save_refine,
    write_json,
    write_png,
)
from pipeline.stages.context import (
    StageContext,
    StageInterrupted,
    lr_factor,
    restore_rng_state,
    rng_state,
)
from pipeline.stages.errors import DeviceUnavailable
from pipeline.stages.sds import load_sds
from pipeline.structures import SurfaceGaussians, TriMesh

log = logging.getLogger(__name__)

PARAM_NAMES = ("verts", "inplane_angle", "log_scales", "opacity_logit", "colors")


@dataclass(frozen=True)
class Inputs:
    preprocess: PreprocessResult
    coarse: CoarseResult


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name == "cuda" and not torch.cuda.is_available():
        raise DeviceUnavailable("device 'cuda' was requested but CUDA is not available")
    return torch.device(name)


class _Problem:
    """The fixed part of the optimisation: targets, topology, regulariser matrices."""

    def __init__(self, cfg: RefineConfig, pre: PreprocessResult, coarse: TriMesh, device):
        self.cfg = cfg
        self.camera = pre.camera
        self.target_rgb = torch.from_numpy(pre.frames.rgb[0]).to(device)
        self.target_mask = torch.from_numpy(pre.frames.masks[0]).to(device)
        self.faces = coarse.faces.long().to(device)
        self.v0 = coarse.verts.float().to(device)
        self.pairs = face_pairs(self.faces)
        e = unique_edges(self.faces)
        self.ref_len = float((self.v0[e[:, 0]] - self.v0[e[:, 1]]).norm(dim=-1).mean())
        match cfg.laplacian:
            case "uniform":
                self.L = uniform_laplacian(self.faces, self.v0.shape[0]).to(device)
            case "cot":
                self.L = cot_laplacian(self.v0, self.faces)
        self.backend = cfg.backend

    def gaussians(self, p: dict[str, torch.Tensor], sg0: SurfaceGaussians):
        sg = SurfaceGaussians(
            face_index=sg0.face_index,
            barycentrics=sg0.barycentrics,
            inplane_angle=p["inplane_angle"],
            log_scales=p["log_scales"],
            opacity_logit=p["opacity_logit"],
            colors=p["colors"],
            thickness=sg0.thickness,
        )
        return sg, surface_gaussians_to_gaussians(p["verts"], self.faces, sg)

    def losses(self, p: dict[str, torch.Tensor], sg0: SurfaceGaussians, novel=None):
        """The step's loss; ``novel(gaussians)``, when given, is the SDS term."""
        cfg = self.cfg
        _, g = self.gaussians(p, sg0)
        out = render(g, self.camera, background=(1.0, 1.0, 1.0), backend=self.backend)
        terms = {
            "rgb": rgb_l2(out.rgb, self.target_rgb),
            "mask": mask_l2(out.alpha, self.target_mask),
            "normal": normal_consistency(p["verts"], self.faces, self.pairs),
        }
        x = p["verts"] - self.v0 if cfg.laplacian_of == "displacement" else p["verts"]
        terms["laplacian"] = laplacian_smoothing(x, self.L) / self.ref_len
        total = (
            cfg.w_rgb * terms["rgb"]
            + cfg.w_mask * terms["mask"]
            + cfg.w_normal * terms["normal"]
            + cfg.w_laplacian * terms["laplacian"]
        )
        if novel is not None:
            terms["sds"] = novel(g)
            total = total + cfg.w_sds * terms["sds"]
        return total, terms, out


def _map_tensors(sg: SurfaceGaussians, fn: Callable[[torch.Tensor], torch.Tensor]):
    return SurfaceGaussians(
        face_index=fn(sg.face_index),
        barycentrics=fn(sg.barycentrics),
        inplane_angle=fn(sg.inplane_angle),
        log_scales=fn(sg.log_scales),
        opacity_logit=fn(sg.opacity_logit),
        colors=fn(sg.colors),
        thickness=sg.thickness,
    )


def run(config: PipelineConfig, ctx: StageContext, inputs: Inputs) -> RefineResult:
    cfg = config.refine
    device = resolve_device(config.device)
    sds = load_sds(config, "refine", device)
    np_rng = np.random.default_rng(config.seed)
    torch_gen = torch.Generator().manual_seed(config.seed)
    coarse = inputs.coarse.mesh
    prob = _Problem(cfg, inputs.preprocess, coarse, device)
    cond = None if sds is None else sds.condition(inputs.preprocess.frames.rgb[:1], prob.camera)
    if sds is not None:
        ctx.log(sds.describe())
    sg0 = bind_surface_gaussians(
        TriMesh(coarse.verts.float(), coarse.faces, coarse.vert_colors),
        opacity=cfg.opacity_init,
        thickness=cfg.thickness,
    )
    sg0 = _map_tensors(sg0, lambda t: t.to(device))
    init = {
        "verts": prob.v0,
        "inplane_angle": sg0.inplane_angle,
        "log_scales": sg0.log_scales,
        "opacity_logit": sg0.opacity_logit,
        "colors": sg0.colors,
    }
    params = {k: v.detach().clone().float().requires_grad_(True) for k, v in init.items()}
    base_lr = {
        "verts": cfg.lr_verts,
        "inplane_angle": cfg.lr_rotation,
        "log_scales": cfg.lr_scales,
        "opacity_logit": cfg.lr_opacity,
        "colors": cfg.lr_colors,
    }
    opt = torch.optim.Adam(
        [{"params": [params[k]], "lr": base_lr[k], "name": k} for k in PARAM_NAMES],
        betas=(0.9, 0.99),
        eps=1e-15,
    )
    start = 0
    state = ctx.load_checkpoint()
    if state is not None:
        with torch.no_grad():
            for k in PARAM_NAMES:
                params[k].copy_(state["params"][k].to(device))
        opt.load_state_dict(state["optim"])
        restore_rng_state(state["rng"], np_rng, torch_gen)
        start = int(state["step"])
    initial_metrics = state["initial_metrics"] if state is not None else None
    if initial_metrics is None:
        with torch.no_grad():
            _, _, out0 = prob.losses(params, sg0)
        initial_metrics = {
            "ref_psnr": psnr(out0.rgb, prob.target_rgb),
            "ref_mask_iou": mask_iou(out0.alpha, prob.target_mask),
        }
        ctx.log(
            f"initial reference PSNR {initial_metrics['ref_psnr']:.2f} dB, "
            f"mask IoU {initial_metrics['ref_mask_iou']:.4f}"
        )

    def save(step: int, preview: bytes | None = None) -> None:
        ctx.save_checkpoint(
            {
                "step": step,
                "params": {k: v.detach().cpu() for k, v in params.items()},
                "optim": opt.state_dict(),
                "rng": rng_state(np_rng, torch_gen),
                "initial_metrics": initial_metrics,
            }
        )

    total = cfg.steps
    t_loop = time.perf_counter()
    terms: dict[str, torch.Tensor] = {}
    for step in range(start, total):
        if ctx.should_stop():
            save(step)
            raise StageInterrupted(ctx.stage, step)
        for group in opt.param_groups:
            group["lr"] = base_lr[group["name"]] * lr_factor(step, total, cfg.lr_final_factor)
        opt.zero_grad(set_to_none=True)
        novel = None
        if sds is not None:
            kw = {"step": step, "total": total, "rng": np_rng, "generator": torch_gen}
            novel = lambda g, kw=kw: sds([g], cond, backend=prob.backend, **kw)
        loss, terms, out = prob.losses(params, sg0, novel)
        loss.backward()
        opt.step()
        ctx.step_done(
            step + 1,
            total,
            loss,
            terms,
            checkpoint_every=config.checkpoint_every,
            save=save,
            preview_rgb=out.rgb,
        )
    loop_s = time.perf_counter() - t_loop

    with torch.no_grad():
        sg, g = prob.gaussians(params, sg0)
        out = render(g, prob.camera, background=(1.0, 1.0, 1.0), backend=prob.backend)
    verts = params["verts"].detach()
    sg_final = _map_tensors(sg, lambda t: t.detach().cpu())
    colors = bake_vertex_colors(verts.shape[0], prob.faces.cpu(), sg_final).clamp(0, 1)
    mesh = TriMesh(verts.cpu(), prob.faces.cpu(), colors.float())
    steps_run = total - start
    metrics: dict[str, Any] = {
        "ref_psnr": psnr(out.rgb, prob.target_rgb),
        "ref_mask_iou": mask_iou(out.alpha, prob.target_mask),
        "initial": initial_metrics,
        "steps": total,
        "resumed_from_step": start,
        "faces": int(prob.faces.shape[0]),
        "gaussians": int(sg_final.n),
        "seconds_per_step": loop_s / steps_run if steps_run else None,
        "final_losses": {k: float(v.detach()) for k, v in terms.items()},
        "vertex_offset_mean": float((verts - prob.v0).norm(dim=-1).mean()),
        "finite": bool(math.isfinite(float(verts.sum()))),
    }
    result = RefineResult(mesh, sg_final, metrics)
    save_refine(result, ctx.stage_dir)
    write_png(ctx.stage_dir / "reference.png", out.rgb.detach().cpu().numpy())
    write_json(ctx.stage_dir / "metrics.json", metrics)
    ctx.log(
        f"reference PSNR {metrics['ref_psnr']:.2f} dB, mask IoU {metrics['ref_mask_iou']:.4f} "
        f"({sg_final.n} Gaussians on {metrics['faces']} faces)"
    )
    return result


def load(stage_dir: Path) -> RefineResult:
    return load_refine(stage_dir)
