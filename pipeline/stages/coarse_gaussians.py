"""The paper's coarse route (§3.2 and its implementation details): free 3D Gaussians ->
SuGaR regularisation -> opacity prune -> screened Poisson mesh (``coarse.method=gaussians``).

**Training.** ``gs_init`` Gaussians start uniformly in the object's bounding sphere (radius
``object_radius``, the conventions' normalised world), isotropic at half their mean spacing,
opacity 0.1, grey. Each of ``gs_steps`` Adam steps renders the reference view (white
background, ``pipeline.render``) against the reference frame and mask:
``gs_w_rgb * L2(rgb) + gs_w_mask * L2(alpha, mask)`` (the paper's 1000 / 500, the refine
stage's losses), plus the novel-view term when one is given (below). During the first
``gs_densify_until`` of the steps, every ``gs_densify_every`` steps: the Gaussians whose mean
position gradient (averaged over the steps they were seen) is in the top
``gs_densify_fraction`` are cloned (small) or split in two (larger than 1% of the sphere's
diameter, as in 3DGS), up to ``gs_max`` Gaussians, and the ones below opacity 0.01 or wider
than a fifth of the radius are pruned. After that the count is fixed and SuGaR's two
regularisers join: the opacity entropy ``-o log o - (1 - o) log(1 - o)`` (weight
``gs_w_entropy``), which drives every opacity to 0 or 1, and the density term
``|d(p) - d*(p)|`` (weight ``gs_w_density``) at points p sampled from the Gaussians:
d is the opacity-weighted sum of the 16 nearest Gaussians (neighbours refreshed every 50
steps) and d* the density of a flat, opaque version of the one closest to p
(``exp(-<p - mu, n>^2 / 2 s_min^2)``), which makes the Gaussians flat, opaque and
non-overlapping, i.e. a surface. Finally Gaussians below ``gs_prune_opacity`` (the paper's
0.5) are removed.

**Without guidance** one view fixes nothing along its rays, and the Gaussians would stay
wherever the random init had them. ``gs_w_prior`` (not in the paper; 0 = off) adds the
assumption ``inflate`` is built on (:class:`SilhouettePrior`): the front's depth is the
inflation height field's and the opposite view sees a mirrored back.

**Mesh.** The pruned Gaussians are rendered from 26 views around the object (8 azimuths at
elevations -30, 0, 30 and two polar ones); each opaque pixel becomes an oriented point
(its depth unprojected, its normal from the point map's differences, facing the camera;
pixels at depth jumps are dropped; points outside the reference silhouette's cone too), and
``pipeline.geometry.poisson`` turns the points into
a closed mesh on a grid of ``poisson_grid`` cells, which is smoothed (``smooth_iters``),
decimated to ``target_faces`` (its vertices then moved to their closest points on the
undecimated surface) and oriented outwards. Vertex colours are the
opacity-weighted colours of each vertex's 8 nearest Gaussians.

**Novel-view hook.** ``train_gaussians(..., novel_view_loss=fn)`` renders the views
``fn.cameras(rng)`` picks each step and adds ``fn(views, cameras, step, total, generator=)``:
the SDS term of a guidance model, already weighted. With ``guidance=zero123`` the stage
builds it from the loaded model (``pipeline.stages.sds.ViewsSds``: ``sds_views`` random
orbit views like the reference camera, conditioned on the reference frame, weight
``w_sds``, timesteps annealed from ``sds_t_range`` to ``sds_t_range_end``). It is called
only when given; with ``guidance=none`` only the reference view constrains the shape, so
the unseen back is whatever the pruned Gaussians leave (a thin closed shell behind the
visible surface).

Checkpoints (every ``checkpoint_every`` steps and when asked to stop) hold the Gaussians
(their count changes), the Adam state, the densification statistics and the RNG states.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any, Protocol

import numpy as np
import torch
from jaxtyping import Float
from scipy import ndimage
from scipy.spatial import cKDTree
from torch import Tensor

from pipeline.config import CoarseConfig, PipelineConfig
from pipeline.conventions.cameras import OrbitCamera, orbit_camera
from pipeline.conventions.rotations import quat_to_matrix
from pipeline.geometry import remesh
from pipeline.geometry.closest import closest_surface_point
from pipeline.geometry.inflate import height_field
from pipeline.geometry.poisson import PoissonError, poisson_surface
from pipeline.geometry.projection import project_np
from pipeline.losses.image import mask_iou, mask_l2, psnr, rgb_l2
from pipeline.render import RenderOutput, render
from pipeline.stages.artifacts import PreprocessResult, save_npz
from pipeline.stages.context import StageContext, StageInterrupted, restore_rng_state, rng_state
from pipeline.stages.errors import CoarseMeshFailed
from pipeline.structures import Gaussians

log = logging.getLogger(__name__)

PARAM_NAMES = ("means", "log_scales", "quats", "opacity_logit", "color_logit")
# Adam learning rates (DreamGaussian's for an object in the unit sphere); the means' rate
# decays to 1/10 over the run.
LR = {"means": 1e-3, "log_scales": 5e-3, "quats": 5e-3, "opacity_logit": 0.05, "color_logit": 0.05}
MEANS_LR_FINAL = 0.1
INIT_OPACITY = 0.1
PRUNE_MIN_OPACITY = 0.01
SPLIT_SCALE = 0.01  # of the sphere's diameter: larger Gaussians split, smaller ones clone
PRUNE_MAX_SCALE = 0.1  # of the radius
DENSITY_NEIGHBOURS = 16
DENSITY_SAMPLES = 2048
KNN_EVERY = 50
MESH_AZIMUTHS = tuple(range(0, 360, 45))
MESH_ELEVATIONS = (-30.0, 0.0, 30.0)
MESH_POLAR = (-75.0, 75.0)
MESH_MAX_POINTS = 80_000
COLOR_NEIGHBOURS = 8
POISSON_SCREEN = 20.0  # the points' own positions weigh more than Kazhdan's default 4


class NovelViewLoss(Protocol):
    """A loss on rendered novel views (an SDS term): ``cameras(rng)`` picks the step's
    views (from the stage's numpy generator), and ``(views, cameras, step, total,
    generator=...) ->`` a scalar tensor to add to the step's loss, already weighted; its
    random draws (timesteps, noise) come from the stage's torch ``generator``, so a resumed
    run draws what a straight one does."""

    def cameras(self, rng: np.random.Generator) -> list[OrbitCamera]: ...

    def __call__(
        self,
        views: Sequence[RenderOutput],
        cameras: Sequence[OrbitCamera],
        step: int,
        total: int,
        *,
        generator: torch.Generator,
    ) -> Tensor: ...


@dataclass(frozen=True)
class TrainedGaussians:
    """The pruned Gaussians and what training measured."""

    gaussians: Gaussians
    metrics: dict[str, Any]


def _activate(p: dict[str, Tensor]) -> Gaussians:
    return Gaussians(
        means=p["means"],
        quats_wxyz=p["quats"],
        scales=p["log_scales"].exp(),
        opacities=torch.sigmoid(p["opacity_logit"]),
        colors=torch.sigmoid(p["color_logit"]),
    )


def init_params(n: int, radius: float, gen: torch.Generator) -> dict[str, Tensor]:
    """``n`` Gaussians uniform in the radius-``radius`` ball at the origin."""
    d = torch.randn(n, 3, generator=gen, dtype=torch.float64)
    d = d / d.norm(dim=1, keepdim=True).clamp_min(1e-12)
    r = radius * torch.rand(n, 1, generator=gen, dtype=torch.float64) ** (1.0 / 3.0)
    spacing = radius * (4.0 * math.pi / 3.0 / n) ** (1.0 / 3.0)
    quats = torch.zeros(n, 4, dtype=torch.float64)
    quats[:, 0] = 1.0
    return {
        "means": (d * r).float(),
        "log_scales": torch.full((n, 3), math.log(0.5 * spacing)),
        "quats": quats.float(),
        "opacity_logit": torch.full((n,), math.log(INIT_OPACITY / (1 - INIT_OPACITY))),
        "color_logit": 0.1 * torch.randn(n, 3, generator=gen),
    }


def _make_optimizer(params: dict[str, Tensor]) -> torch.optim.Adam:
    return torch.optim.Adam(
        [{"params": [params[k]], "lr": LR[k], "name": k} for k in PARAM_NAMES],
        betas=(0.9, 0.99),
        eps=1e-15,
    )


def _rebuild(
    params: dict[str, Tensor],
    opt: torch.optim.Adam,
    keep: Tensor,
    new: dict[str, Tensor] | None = None,
) -> tuple[dict[str, Tensor], torch.optim.Adam]:
    """Parameters (and their Adam moments) restricted to ``keep`` with ``new`` Gaussians
    appended (zero moments), in a fresh optimiser that carries the old step counts."""
    out: dict[str, Tensor] = {}
    moments: dict[str, dict[str, Tensor]] = {}
    for k in PARAM_NAMES:
        old = params[k]
        parts = [old.detach()[keep]]
        if new is not None:
            parts.append(new[k].to(old))
        out[k] = torch.cat(parts).requires_grad_(True)
        st = opt.state.get(old, {})
        moments[k] = {}
        for name in ("exp_avg", "exp_avg_sq"):
            if name in st:
                m = [st[name][keep]]
                if new is not None:
                    m.append(torch.zeros_like(new[k]).to(st[name]))
                moments[k][name] = torch.cat(m)
        if "step" in st:
            moments[k]["step"] = st["step"]
    new_opt = _make_optimizer(out)
    for group in new_opt.param_groups:
        group["lr"] = next(g["lr"] for g in opt.param_groups if g["name"] == group["name"])
        p = group["params"][0]
        if moments[group["name"]]:
            new_opt.state[p] = dict(moments[group["name"]])
    return out, new_opt


def densify_and_prune(
    params: dict[str, Tensor],
    opt: torch.optim.Adam,
    grad_mean: Tensor,
    *,
    fraction: float,
    max_count: int,
    radius: float,
    gen: torch.Generator,
) -> tuple[dict[str, Tensor], torch.optim.Adam, dict[str, int]]:
    """One 3DGS densify-and-prune round (see the module docstring)."""
    with torch.no_grad():
        n = params["means"].shape[0]
        scales = params["log_scales"].exp()
        budget = max(0, min(max_count - n, int(math.ceil(fraction * n))))
        seen = grad_mean > 0
        chosen = torch.zeros(n, dtype=torch.bool)
        if budget and bool(seen.any()):
            top = min(budget, int(seen.sum()))
            chosen[torch.topk(torch.where(seen, grad_mean, -1.0), top).indices] = True
        big = scales.max(dim=1).values > SPLIT_SCALE * 2 * radius
        split, clone = chosen & big, chosen & ~big
        new: dict[str, list[Tensor]] = {k: [] for k in PARAM_NAMES}
        for k in PARAM_NAMES:
            new[k].append(params[k].detach()[clone])
        if bool(split.any()):
            R = quat_to_matrix(params["quats"].detach()[split])
            s = scales[split]
            for _ in range(2):
                z = torch.randn(s.shape, generator=gen) * s
                new["means"].append(params["means"].detach()[split] + (R @ z[..., None])[..., 0])
                new["log_scales"].append(params["log_scales"].detach()[split] - math.log(1.6))
                for name in ("quats", "opacity_logit", "color_logit"):
                    new[name].append(params[name].detach()[split])
        opac = torch.sigmoid(params["opacity_logit"].detach())
        keep = ~split & (opac >= PRUNE_MIN_OPACITY)
        keep &= scales.max(dim=1).values <= PRUNE_MAX_SCALE * radius
        added = {k: torch.cat(v) for k, v in new.items()}
    out, new_opt = _rebuild(params, opt, keep, added)
    stats = {
        "cloned": int(clone.sum()),
        "split": int(split.sum()),
        "pruned": int((~keep).sum() - split.sum()),
        "count": int(out["means"].shape[0]),
    }
    return out, new_opt, stats


def _neighbours(means: Tensor, k: int) -> Tensor:
    pts = means.detach().cpu().numpy().astype(np.float64)
    k = min(k, len(pts))
    _, idx = cKDTree(pts).query(pts, k=k)
    return torch.from_numpy(np.asarray(idx, np.int64).reshape(len(pts), k))


def opacity_entropy(opacities: Float[Tensor, " N"]) -> Float[Tensor, ""]:
    """SuGaR's binary-opacity regulariser: mean binary entropy of the opacities."""
    o = opacities.clamp(1e-6, 1 - 1e-6)
    return (-(o * o.log()) - (1 - o) * (1 - o).log()).mean()


def density_regulariser(
    g: Gaussians, neighbours: Tensor, n_samples: int, gen: torch.Generator
) -> Float[Tensor, ""]:
    """SuGaR's density regulariser ``mean |d(p) - d*(p)|`` (see the module docstring) at
    ``n_samples`` points drawn from the Gaussians (chosen in proportion to opacity)."""
    w = g.opacities.detach().clamp_min(1e-6)
    src = torch.multinomial(w, n_samples, replacement=True, generator=gen)
    R_all = quat_to_matrix(g.quats_wxyz)  # [N, 3, 3], columns = local axes
    with torch.no_grad():
        z = torch.randn(n_samples, 3, generator=gen) * g.scales[src]
        p = g.means[src] + (R_all[src] @ z[..., None])[..., 0]
    nb = neighbours[src]  # [M, K]
    diff = p[:, None, :] - g.means[nb]  # [M, K, 3]
    local = (diff[..., None, :] @ R_all[nb])[..., 0, :]  # [M, K, 3]
    s = g.scales[nb].clamp_min(1e-8)
    maha = ((local / s) ** 2).sum(-1)  # [M, K]
    d = (g.opacities[nb] * torch.exp(-0.5 * maha)).sum(-1)
    closest = maha.detach().argmin(dim=1)
    rows = torch.arange(len(p))
    s_c = s[rows, closest]  # [M, 3]
    axis = s_c.argmin(dim=1)
    normal_off = local[rows, closest, axis]
    s_min = s_c[torch.arange(len(p)), axis]
    d_flat = torch.exp(-0.5 * (normal_off / s_min) ** 2)
    return (d - d_flat).abs().mean()


@dataclass(frozen=True)
class SilhouettePrior:
    """What one view cannot see, guessed from its silhouette as ``inflate`` does: the
    front's camera depth is the inflation height field's, and the back (seen from the
    opposite camera) mirrors the front: its mask and depth are the front's, flipped."""

    front_depth: Float[Tensor, "H W 1"]
    back_camera: OrbitCamera
    back_mask: Float[Tensor, "H W"]
    back_depth: Float[Tensor, "H W 1"]
    inside: Float[Tensor, "H W 1"]

    def loss(self, front: RenderOutput, back: RenderOutput, radius: float) -> Tensor:
        """Mean squared depth error in radii over the mask on both sides, plus the back
        view's mask L2."""
        m = self.inside
        n = m.sum().clamp_min(1.0)
        err_f = ((front.depth - front.alpha * self.front_depth) / radius) ** 2
        err_b = ((back.depth - back.alpha * self.back_depth) / radius) ** 2
        depth = ((err_f * m).sum() + (err_b * m.flip(1)).sum()) / (2 * n)
        return depth + mask_l2(back.alpha, self.back_mask)


def silhouette_prior(camera: OrbitCamera, mask: np.ndarray, inflation: float) -> SilhouettePrior:
    """The prior's targets for the reference ``camera`` and ``mask``."""
    m = np.asarray(mask) > 0.5
    h_px = np.clip(height_field(m, inflation), 0.0, None)
    depth = camera.distance - h_px * camera.distance / camera.focal
    front = torch.from_numpy(np.where(m, depth, 0.0).astype(np.float32))[..., None]
    back_cam = orbit_camera(
        camera.azimuth_deg + 180.0,
        -camera.elevation_deg,
        resolution=(camera.width, camera.height),
        distance=camera.distance,
        fov_y_deg=camera.fov_y_deg,
    )
    inside = torch.from_numpy(m.astype(np.float32))[..., None]
    return SilhouettePrior(
        front, back_cam, inside[..., 0].flip(1).contiguous(), front.flip(1).contiguous(), inside
    )


def _render_views(g: Gaussians, cameras: Sequence[OrbitCamera], backend: Any) -> list[RenderOutput]:
    return [render(g, cam, background=(1.0, 1.0, 1.0), backend=backend) for cam in cameras]


def train_gaussians(
    cfg: CoarseConfig,
    ctx: StageContext,
    camera: OrbitCamera,
    rgb: np.ndarray,
    mask: np.ndarray,
    *,
    radius: float,
    seed: int,
    checkpoint_every: int,
    novel_view_loss: NovelViewLoss | None = None,
    backend: Any = "auto",
) -> TrainedGaussians:
    """Free Gaussians fitted to the reference view (and ``novel_view_loss`` when given)."""
    target_rgb = torch.from_numpy(np.ascontiguousarray(rgb, np.float32))
    target_mask = torch.from_numpy(np.ascontiguousarray(mask, np.float32))
    np_rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    total = cfg.gs_steps
    densify_until = int(round(cfg.gs_densify_until * total))
    params = {k: v.requires_grad_(True) for k, v in init_params(cfg.gs_init, radius, gen).items()}
    opt = _make_optimizer(params)
    grad_sum = torch.zeros(cfg.gs_init)
    grad_count = torch.zeros(cfg.gs_init)
    history: list[dict[str, int]] = []
    start = 0
    state = ctx.load_checkpoint()
    if state is not None:
        params = {k: state["params"][k].clone().requires_grad_(True) for k in PARAM_NAMES}
        opt = _make_optimizer(params)
        opt.load_state_dict(state["optim"])
        grad_sum, grad_count = state["grad_sum"], state["grad_count"]
        history = list(state["history"])
        restore_rng_state(state["rng"], np_rng, gen)
        start = int(state["step"])
    neighbours: Tensor | None = None if state is None else state.get("neighbours")

    def save(step: int, preview: bytes | None = None) -> None:
        ctx.save_checkpoint(
            {
                "step": step,
                "params": {k: v.detach().clone() for k, v in params.items()},
                "optim": opt.state_dict(),
                "grad_sum": grad_sum,
                "grad_count": grad_count,
                "history": history,
                "neighbours": neighbours,
                "rng": rng_state(np_rng, gen),
            }
        )

    prior = silhouette_prior(camera, mask, cfg.inflation) if cfg.gs_w_prior > 0 else None
    t_loop = time.perf_counter()
    terms: dict[str, Tensor] = {}
    out: RenderOutput | None = None
    for step in range(start, total):
        if ctx.should_stop():
            save(step)
            raise StageInterrupted(ctx.stage, step)
        for group in opt.param_groups:
            f = MEANS_LR_FINAL ** (step / max(total - 1, 1)) if group["name"] == "means" else 1.0
            group["lr"] = LR[group["name"]] * f
        opt.zero_grad(set_to_none=True)
        g = _activate(params)
        out = render(g, camera, background=(1.0, 1.0, 1.0), backend=backend)
        terms = {"rgb": rgb_l2(out.rgb, target_rgb), "mask": mask_l2(out.alpha, target_mask)}
        loss = cfg.gs_w_rgb * terms["rgb"] + cfg.gs_w_mask * terms["mask"]
        if prior is not None:
            back = render(g, prior.back_camera, background=(1.0, 1.0, 1.0), backend=backend)
            terms["prior"] = prior.loss(out, back, radius)
            loss = loss + cfg.gs_w_prior * terms["prior"]
        if novel_view_loss is not None:
            cams = novel_view_loss.cameras(np_rng)
            views = _render_views(g, cams, backend)
            terms["novel"] = novel_view_loss(views, cams, step, total, generator=gen)
            loss = loss + terms["novel"]
        if step >= densify_until:
            if neighbours is None or (step - densify_until) % KNN_EVERY == 0:
                neighbours = _neighbours(params["means"], DENSITY_NEIGHBOURS)
            terms["entropy"] = opacity_entropy(g.opacities)
            terms["density"] = density_regulariser(g, neighbours, DENSITY_SAMPLES, gen)
            loss = loss + cfg.gs_w_entropy * terms["entropy"] + cfg.gs_w_density * terms["density"]
        loss.backward()
        if step < densify_until:
            with torch.no_grad():
                gn = params["means"].grad.norm(dim=1)  # type: ignore[union-attr]
                grad_sum += gn
                grad_count += (gn > 0).float()
        opt.step()
        done = step + 1
        if done < densify_until and done % cfg.gs_densify_every == 0:
            params, opt, stats = densify_and_prune(
                params,
                opt,
                grad_sum / grad_count.clamp_min(1),
                fraction=cfg.gs_densify_fraction,
                max_count=cfg.gs_max,
                radius=radius,
                gen=gen,
            )
            history.append({"step": done, **stats})
            n = params["means"].shape[0]
            grad_sum, grad_count = torch.zeros(n), torch.zeros(n)
        ctx.step_done(
            done,
            total,
            loss,
            terms,
            checkpoint_every=checkpoint_every,
            save=save,
            preview_rgb=out.rgb,
        )
    loop_s = time.perf_counter() - t_loop

    with torch.no_grad():
        g = _activate(params)
        before = g.n
        keep = g.opacities >= cfg.gs_prune_opacity
        if int(keep.sum()) < 16:
            raise CoarseMeshFailed(
                f"only {int(keep.sum())} of {g.n} Gaussians reach opacity "
                f"{cfg.gs_prune_opacity}; cannot build a mesh"
            )
        g = Gaussians(
            g.means[keep], g.quats_wxyz[keep], g.scales[keep], g.opacities[keep], g.colors[keep]
        )
        ref = render(g, camera, background=(1.0, 1.0, 1.0), backend=backend)
    steps_run = total - start
    metrics: dict[str, Any] = {
        "steps": total,
        "resumed_from_step": start,
        "gaussians_trained": before,
        "gaussians": g.n,
        "ref_psnr": psnr(ref.rgb, target_rgb),
        "ref_mask_iou": mask_iou(ref.alpha, target_mask),
        "densify": history,
        "final_losses": {k: float(v.detach()) for k, v in terms.items()},
        "seconds_per_step": loop_s / steps_run if steps_run else None,
        "novel_view_loss": novel_view_loss is not None,
    }
    return TrainedGaussians(g, metrics)


def gaussian_mesh(
    config: PipelineConfig,
    ctx: StageContext,
    pre: PreprocessResult,
    novel_view_loss: NovelViewLoss | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """The coarse stage's ``gaussians`` route: (verts, faces, vertex colours, info) of the
    reference frame; the pruned Gaussians are kept in ``<stage>/gaussians.npz``."""
    cfg, cam = config.coarse, pre.camera
    mask = pre.frames.masks[0]
    trained = train_gaussians(
        cfg,
        ctx,
        cam,
        pre.frames.rgb[0],
        mask,
        radius=pre.record.object_radius,
        seed=config.seed,
        checkpoint_every=config.checkpoint_every,
        novel_view_loss=novel_view_loss,
        backend=cfg.backend,
    )
    save_gaussians(trained.gaussians, ctx.stage_dir / "gaussians.npz")
    v, f, colors, mesh_info = gaussians_to_mesh(
        trained.gaussians, cfg, cam, mask, resolution=cam.width, seed=config.seed,
        backend=cfg.backend,
    )  # fmt: skip
    return v, f, colors, {"gaussians": trained.metrics, "mesh": mesh_info}


def save_gaussians(g: Gaussians, path: Path) -> None:
    """The pruned Gaussians the mesh was built from (activated values, float32)."""
    save_npz(path, **{f.name: getattr(g, f.name).detach().cpu().numpy() for f in fields(g)})


def load_gaussians(path: Path) -> Gaussians:
    with np.load(path) as z:
        return Gaussians(**{f.name: torch.from_numpy(z[f.name]) for f in fields(Gaussians)})


def mesh_cameras(resolution: int) -> list[OrbitCamera]:
    """The views the surface points are taken from (see the module docstring)."""
    cams = [
        orbit_camera(az, el, resolution=resolution)
        for el in MESH_ELEVATIONS
        for az in MESH_AZIMUTHS
    ]
    return cams + [orbit_camera(0.0, el, resolution=resolution) for el in MESH_POLAR]


def _tangent(P: np.ndarray, z: np.ndarray, ok: np.ndarray, axis: int, jump: np.ndarray):
    """Differences of the point map ``P`` along image ``axis`` (1 = columns, 0 = rows):
    central where both neighbours are usable, else one-sided (so the silhouette's last
    pixel keeps its point); a neighbour is usable when opaque and its depth differs by less
    than ``jump``. Returns (tangents [H, W, 3], whether one exists [H, W])."""

    def shifted(a: np.ndarray, d: int, fill) -> np.ndarray:
        out = np.full_like(a, fill)
        src = [slice(None)] * a.ndim
        dst = [slice(None)] * a.ndim
        src[axis] = slice(max(d, 0), a.shape[axis] + min(d, 0))
        dst[axis] = slice(max(-d, 0), a.shape[axis] + min(-d, 0))
        out[tuple(dst)] = a[tuple(src)]
        return out

    fwd_ok = shifted(ok, 1, False) & (np.abs(shifted(z, 1, np.inf) - z) < jump)
    bwd_ok = shifted(ok, -1, False) & (np.abs(z - shifted(z, -1, np.inf)) < jump)
    fwd = np.where(fwd_ok[..., None], shifted(P, 1, 0.0), P)
    bwd = np.where(bwd_ok[..., None], shifted(P, -1, 0.0), P)
    return fwd - bwd, ok & (fwd_ok | bwd_ok)


def view_points(
    out: RenderOutput, camera: OrbitCamera, alpha_min: float = 0.5, max_slope_px: float = 10.0
) -> tuple[np.ndarray, np.ndarray]:
    """Oriented surface points [M, 3] (points, unit normals facing the camera) of one
    rendered view: its opaque pixels, the normal from the point map's differences to the
    opaque neighbours whose depth differs by less than ``max_slope_px`` pixel footprints
    (a larger step is a depth jump, not the surface)."""
    alpha = out.alpha[..., 0].detach().cpu().numpy().astype(np.float64)
    z = out.expected_depth[..., 0].detach().cpu().numpy().astype(np.float64)
    H, W = z.shape
    K = camera.K
    f = K[0, 0]
    u = np.arange(W) + 0.5
    v = np.arange(H)[:, None] + 0.5
    cam = np.stack([(u - K[0, 2]) / f * z, (v - K[1, 2]) / f * z, z], -1)
    c2w = camera.c2w
    P = cam @ c2w[:3, :3].T + c2w[:3, 3]
    ok = alpha > alpha_min
    jump = max_slope_px * np.where(z > 0, z / f, 0.0)
    tx, has_x = _tangent(P, z, ok, 1, jump)
    ty, has_y = _tangent(P, z, ok, 0, jump)
    n = np.cross(ty, tx)
    norm = np.linalg.norm(n, axis=-1)
    valid = has_x & has_y & (norm > 1e-12)
    pts, nrm = P[valid], n[valid] / norm[valid][:, None]
    to_cam = camera.position[None, :] - pts
    flip = (nrm * to_cam).sum(-1) < 0
    nrm[flip] *= -1
    return pts, nrm


def carve(
    points: np.ndarray, normals: np.ndarray, camera: OrbitCamera, mask: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The oriented points whose projection through the reference ``camera`` falls in its
    ``mask`` grown by one pixel: a point outside the silhouette's cone is not the object
    (large Gaussians' tails seen edge-on from other views put points there)."""
    grown = ndimage.binary_dilation(np.asarray(mask) > 0.5, iterations=1)
    uv, _ = project_np(points, camera)
    col = np.floor(uv[:, 0]).astype(np.int64)
    row = np.floor(uv[:, 1]).astype(np.int64)
    ok = (col >= 0) & (col < camera.width) & (row >= 0) & (row < camera.height)
    ok[ok] = grown[row[ok], col[ok]]
    return points[ok], normals[ok]


def gaussians_to_mesh(
    g: Gaussians,
    cfg: CoarseConfig,
    reference: OrbitCamera,
    ref_mask: np.ndarray,
    *,
    resolution: int,
    seed: int,
    backend: Any = "auto",
) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
    """(verts, faces, vertex colours, info) of the Gaussians' surface (module docstring)."""
    t0 = time.perf_counter()
    pts, nrm = [], []
    with torch.no_grad():
        for cam in mesh_cameras(resolution):
            out = render(g, cam, background=(1.0, 1.0, 1.0), backend=backend)
            p, n = view_points(out, cam)
            pts.append(p)
            nrm.append(n)
    P, N = np.concatenate(pts), np.concatenate(nrm)
    P, N = carve(P, N, reference, ref_mask)
    if len(P) > MESH_MAX_POINTS:
        sel = np.random.default_rng(seed).choice(len(P), MESH_MAX_POINTS, replace=False)
        P, N = P[sel], N[sel]
    t1 = time.perf_counter()
    try:
        res = poisson_surface(P, N, grid=cfg.poisson_grid, screen=POISSON_SCREEN)
    except PoissonError as exc:
        raise CoarseMeshFailed(f"Poisson reconstruction failed: {exc}") from exc
    v, f = res.verts, res.faces
    v = remesh.taubin_smooth(v, f, iterations=cfg.smooth_iters)
    t2 = time.perf_counter()
    dense_v, dense_f = v, f
    v, f = remesh.decimate(v, f, cfg.target_faces, cfg.decimation)
    if len(f) < len(dense_f):
        # edge collapses to midpoints cut convex rims; put the vertices back on the surface
        v = closest_surface_point(v, dense_v, dense_f).at(dense_v[None])[0]
    f = remesh.orient_outward(v, f)
    colors = gaussian_vertex_colors(v, g)
    info = {
        "surface_points": int(len(P)),
        "poisson": res.info,
        "seconds": {
            "points": t1 - t0,
            "poisson": t2 - t1,
            "decimate": time.perf_counter() - t2,
        },
    }
    return v, f, colors, info


def gaussian_vertex_colors(verts: np.ndarray, g: Gaussians) -> np.ndarray:
    """Opacity-and-distance-weighted colour of each vertex's nearest Gaussians."""
    means = g.means.detach().cpu().numpy().astype(np.float64)
    k = min(COLOR_NEIGHBOURS, len(means))
    d, idx = cKDTree(means).query(verts, k=k)
    d, idx = d.reshape(len(verts), k), idx.reshape(len(verts), k)
    w = g.opacities.detach().cpu().numpy()[idx] / np.maximum(d, 1e-6)
    c = g.colors.detach().cpu().numpy().astype(np.float64)[idx]
    return np.clip((w[..., None] * c).sum(1) / w.sum(1, keepdims=True), 0.0, 1.0)
