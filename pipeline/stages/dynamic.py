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
(normal_edge_ref / mean rest edge)², see ``DynamicConfig``). The SDS term needs a guidance
model and is off with ``guidance = "none"``.

The deformation graph is built once on the refined mesh and cached in ``graph.npz`` (keyed
by the mesh digest and the graph config, so variants that change only the skinning or the
losses reuse it). Checkpoints (every ``checkpoint_every`` steps, and when asked to stop)
hold Ψ, the Adam state, the RNG states and the step; a resumed run continues from them.

Artifacts (``<job>/dynamic/``): ``result.npz`` (all T frames, see :class:`DynamicResult`),
``graph.npz``, ``net.pt``, ``metrics.json``, ``ref_render/frame_%04d.png``.
"""

from __future__ import annotations

import dataclasses
import io
import json
import logging
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor

from pipeline.config import DynamicConfig, PipelineConfig
from pipeline.conventions.cameras import project_points
from pipeline.deform import (
    DeformationNetwork,
    DeformError,
    DeformNetConfig,
    GraphConfig,
    build_deformation_graph,
    deform_surface_gaussians,
    load_graph,
    save_graph,
    skin,
)
from pipeline.deform.gaussians import DeformedGaussians
from pipeline.deform.skinning import SkinnedVertices
from pipeline.geometry.binding import surface_gaussians_to_gaussians
from pipeline.geometry.mesh_ops import unique_edges
from pipeline.losses.arap import ArapWeights, arap_energy, arap_weights
from pipeline.losses.image import mask_iou, mask_l2, psnr, rgb_l2
from pipeline.losses.mesh_reg import face_pairs, normal_consistency
from pipeline.losses.tracks import depth_visible, edge_strain, surface_points, track_loss
from pipeline.render import render
from pipeline.stages.artifacts import (
    PreprocessResult,
    RefineResult,
    surface_gaussians_arrays,
    surface_gaussians_from_arrays,
    write_json,
    write_png,
)
from pipeline.stages.context import (
    StageContext,
    StageInterrupted,
    atomic_torch_save,
    atomic_write_bytes,
    lr_factor,
    restore_rng_state,
    rng_state,
)
from pipeline.stages.errors import GuidanceUnavailable, PipelineError
from pipeline.stages.refine import resolve_device
from pipeline.stages.tracks import TracksResult
from pipeline.structures import DeformationGraph, Gaussians, SurfaceGaussians, TriMesh

log = logging.getLogger(__name__)

RESULT_NAME = "result.npz"
GRAPH_NAME = "graph.npz"
NET_NAME = "net.pt"
RENDER_DIR = "ref_render"
WHITE = (1.0, 1.0, 1.0)
EVAL_CHUNK = 8  # frames deformed at once when writing the result (bounds memory)


class DynamicStageError(PipelineError):
    """The dynamic stage cannot run on its inputs (e.g. a mesh too small for a graph)."""

    code = "dynamic_failed"


@dataclass(frozen=True)
class Inputs:
    preprocess: PreprocessResult
    refine: RefineResult
    tracks: TracksResult


@dataclass(frozen=True)
class DynamicResult:
    """The learned motion for all T frames (arrays are numpy, float32)."""

    rest_mesh: TriMesh  # the refined mesh (rest pose = frame 0 geometry), with vert_colors
    gaussians: SurfaceGaussians  # the frozen refined binding (appearance)
    times: np.ndarray  # [T] tau per frame
    fps: float
    verts: np.ndarray  # [T, V, 3] deformed vertices per frame
    vert_rot_log: np.ndarray  # [T, V, 3] skinning rotation R_v (axis-angle)
    gs_means: np.ndarray  # [T, N, 3] deformed Gaussian centres
    gs_quats_wxyz: np.ndarray  # [T, N, 4] deformed Gaussian world orientations (unit)
    gs_scales: np.ndarray  # [T, N, 3] deformed Gaussian scales
    gs_opacities: np.ndarray  # [N] linear 0..1 (frozen)
    gs_colors: np.ndarray  # [N, 3] RGB in [0, 1] (frozen)
    metrics: dict  # ref_psnr per frame/mean, losses, seconds, ...

    @property
    def n_frames(self) -> int:
        return int(self.verts.shape[0])

    def frame_gaussians(self, i: int) -> Gaussians:
        """Renderer input of frame ``i`` (CPU float32 tensors)."""
        return Gaussians(
            torch.from_numpy(self.gs_means[i]),
            torch.from_numpy(self.gs_quats_wxyz[i]),
            torch.from_numpy(self.gs_scales[i]),
            torch.from_numpy(self.gs_opacities),
            torch.from_numpy(self.gs_colors),
        )


# -- configuration ------------------------------------------------------------------------
def graph_config(cfg: DynamicConfig, seed: int) -> GraphConfig:
    return GraphConfig(n_nodes=cfg.n_nodes, k=cfg.k, metric=cfg.graph, seed=seed)


def network_config(cfg: DynamicConfig) -> DeformNetConfig:
    return DeformNetConfig(
        width=cfg.width,
        depth=cfg.depth,
        skips=tuple(cfg.skips),
        pos_freqs=cfg.pos_freqs,
        time_freqs=cfg.time_freqs,
        eta_bias_init=cfg.eta_bias_init,
    )


def build_or_load_graph(
    mesh: TriMesh, config: GraphConfig, path: Path
) -> tuple[DeformationGraph, bool]:
    """The cached graph at ``path`` if it was built for this mesh and config, else a new one
    (written to ``path``). Returns (graph, loaded_from_cache)."""
    if path.is_file():
        try:
            return load_graph(path, mesh=mesh, config=config), True
        except DeformError as exc:
            log.info("rebuilding the deformation graph: %s", exc)
    try:
        graph = build_deformation_graph(mesh, config)
    except DeformError as exc:
        raise DynamicStageError(f"cannot build the deformation graph: {exc}") from exc
    save_graph(path, graph, config=config, mesh=mesh)
    return graph, False


# -- the fixed part of the problem --------------------------------------------------------
class RestModel:
    """Rest-pose quantities computed once: mesh, graph, Gaussian binding, loss weights."""

    def __init__(
        self,
        refine: RefineResult,
        graph: DeformationGraph,
        cfg: DynamicConfig,
        device: torch.device,
    ) -> None:
        mesh, sg = refine.mesh, refine.gaussians
        self.cfg = cfg
        self.mode = cfg.skinning
        self.verts: Float[Tensor, "V 3"] = mesh.verts.detach().float().to(device)
        self.faces: Int[Tensor, "F 3"] = mesh.faces.long().to(device)
        self.graph = DeformationGraph(
            node_positions=graph.node_positions.float().to(device),
            node_vertex=graph.node_vertex.to(device),
            neighbors=graph.neighbors.to(device),
            weights=graph.weights.float().to(device),
            metric=graph.metric,
        )
        self.face_index = sg.face_index.long().to(device)
        self.barycentrics = sg.barycentrics.float().to(device)
        sg_dev = SurfaceGaussians(
            self.face_index,
            self.barycentrics,
            sg.inplane_angle.float().to(device),
            sg.log_scales.float().to(device),
            sg.opacity_logit.float().to(device),
            sg.colors.float().to(device),
            thickness=sg.thickness,
        )
        rest = surface_gaussians_to_gaussians(self.verts, self.faces, sg_dev)
        self.rest_gaussians = Gaussians(
            rest.means.detach(),
            rest.quats_wxyz.detach(),
            rest.scales.detach(),
            rest.opacities.detach(),
            rest.colors.detach().clamp(0.0, 1.0),  # frozen appearance, as exported
        )
        self.arap: ArapWeights | None = None
        if cfg.arap and cfg.w_arap > 0:
            self.arap = arap_weights(self.verts, self.faces, mode=cfg.arap_cotangent).to(device)
        self.pairs = face_pairs(self.faces)
        e = unique_edges(self.faces)
        mean_edge = float((self.verts[e[:, 0]] - self.verts[e[:, 1]]).norm(dim=-1).mean())
        self.mean_edge = mean_edge
        self.nc_scale = (cfg.normal_edge_ref / mean_edge) ** 2 if mean_edge > 0 else 1.0
        self.edges = e.to(device)
        self.rest_edge_len = (self.verts[e[:, 0]] - self.verts[e[:, 1]]).norm(dim=-1)
        # Rest depth along the reference rays (``DynamicConfig.rest_depth``): one offset per
        # node, blended to the vertices with the graph weights, each vertex moving along
        # the ray from the reference camera through it, so frame 0 looks the same.
        # ``rest_depth_scale``: one log-scale of the depth relief instead, about the middle
        # of the mesh's depth range along the same rays (the static stage's inflation guesses
        # a round section; a flat bar is ~2x shallower, and only the motion can tell).
        self.rest_depth: torch.nn.Parameter | None = None
        self.depth_log_scale: torch.nn.Parameter | None = None
        if cfg.rest_depth or cfg.rest_depth_scale:
            from pipeline.conventions import reference_camera

            centre = torch.as_tensor(
                reference_camera(64).position, dtype=torch.float32, device=device
            )
            ray = self.verts - centre
            self.ray_depth = ray.norm(dim=-1)
            self.rays = ray / self.ray_depth[:, None]
            self.depth_mid = 0.5 * (self.ray_depth.min() + self.ray_depth.max())
        if cfg.rest_depth:
            self.rest_depth = torch.nn.Parameter(
                torch.zeros(self.graph.node_positions.shape[0], device=device)
            )
        if cfg.rest_depth_scale:
            self.depth_log_scale = torch.nn.Parameter(torch.zeros((), device=device))

    @property
    def learns_shape(self) -> bool:
        return self.rest_depth is not None or self.depth_log_scale is not None

    def rest_shape(self) -> tuple[Float[Tensor, "V 3"], DeformationGraph]:
        """The rest vertices and graph, with the learned depth offsets applied (computed once
        per step by the caller and passed on: it is differentiable in the offsets)."""
        if not self.learns_shape:
            return self.verts, self.graph
        g = self.graph
        v = self.verts
        if self.rest_depth is not None:
            dv = (g.weights * self.rest_depth[g.neighbors]).sum(-1)
            v = v + dv[:, None] * self.rays
        if self.depth_log_scale is not None:
            d = self.ray_depth
            scaled = self.depth_mid + torch.exp(self.depth_log_scale) * (d - self.depth_mid)
            v = v + (scaled - d)[:, None] * self.rays
        moved = DeformationGraph(
            node_positions=v[g.node_vertex],
            node_vertex=g.node_vertex,
            neighbors=g.neighbors,
            weights=g.weights,
            metric=g.metric,
        )
        return v, moved

    def rest_edge_lengths(self, rest_verts: Tensor) -> Tensor:
        """Edge lengths of ``rest_verts`` (the stored ones while the rest shape is fixed)."""
        if not self.learns_shape:
            return self.rest_edge_len
        e = self.edges
        return (rest_verts[e[:, 0]] - rest_verts[e[:, 1]]).norm(dim=-1)

    def arap_at(self, rest_verts: Tensor) -> ArapWeights | None:
        """The ARAP rest data for ``rest_verts`` (same cotangent weights)."""
        if self.arap is None or not self.learns_shape:
            return self.arap
        i, j = self.arap.edges[:, 0], self.arap.edges[:, 1]
        d = rest_verts[i] - rest_verts[j]
        norm = 2.0 * (self.arap.weights * (d * d).sum(-1)).sum()
        return dataclasses.replace(self.arap, rest_edges=d, normaliser=norm)

    @property
    def n_gaussians(self) -> int:
        return self.rest_gaussians.n

    def deform(
        self,
        net: DeformationNetwork,
        taus: Float[Tensor, " T"],
        shape: tuple[Tensor, DeformationGraph] | None = None,
    ) -> tuple[SkinnedVertices, DeformedGaussians]:
        """Skinned vertices and Gaussians at ``taus``; ``shape`` is ``rest_shape()`` when
        the caller already has it."""
        tf = net(self.graph.node_positions, taus)  # Ψ sees the refined node positions
        verts, graph = shape if shape is not None else self.rest_shape()
        sk = skin(verts, graph, tf, self.mode)
        g = self.rest_gaussians
        dg = deform_surface_gaussians(
            sk, self.faces, self.face_index, self.barycentrics, g.quats_wxyz, g.scales
        )
        return sk, dg

    def frame_gaussians(self, dg: DeformedGaussians, i: int) -> Gaussians:
        g = self.rest_gaussians
        return Gaussians(dg.means[i], dg.quats_wxyz[i], dg.scales[i], g.opacities, g.colors)


def _resize_targets(rgb: np.ndarray, masks: np.ndarray, res: int) -> tuple[np.ndarray, np.ndarray]:
    import cv2

    if rgb.shape[1] == res:
        return rgb, masks
    interp = cv2.INTER_AREA if rgb.shape[1] > res else cv2.INTER_LINEAR
    out_rgb = np.stack([cv2.resize(x, (res, res), interpolation=interp) for x in rgb])
    out_m = np.stack([cv2.resize(x, (res, res), interpolation=interp) for x in masks])
    return out_rgb.astype(np.float32), np.clip(out_m, 0, 1).astype(np.float32)


def frame_window(step: int, total: int, n_frames: int, cfg: DynamicConfig) -> int:
    """How many of the first frames the sampler may draw from at ``step`` (the curriculum:
    grows linearly over ``time_warmup · total`` steps from ``frames_per_step`` to all)."""
    lo = min(n_frames, max(cfg.frames_per_step, 2))
    if cfg.time_warmup <= 0 or total <= 0:
        return n_frames
    frac = min(1.0, (step + 1) / (cfg.time_warmup * total))
    return max(lo, min(n_frames, math.ceil(frac * n_frames)))


def sample_frames(rng: np.random.Generator, window: int, k: int) -> np.ndarray:
    """``k`` distinct frame indices among the first ``window`` (all of them if fewer)."""
    if window <= k:
        return np.arange(window)
    return np.sort(rng.choice(window, size=k, replace=False))


class _TrackTargets:
    """The lifted tracks as tensors at the training resolution.

    Reference tracks are lifted once, on the rest mesh (the tracks stage). Tracks re-seeded
    on a later frame s have no rest-mesh point; :meth:`relift` gives them one through the
    current motion estimate: the skinned mesh at frame s is picked at the track's pixel
    there, and since a face and barycentrics name the same surface point in every pose,
    the track then constrains the motion from s on like any other."""

    def __init__(self, tracks: TracksResult, rest: RestModel, res: int, device) -> None:
        self.src = tracks
        self.rest = rest
        self.device = device
        self.scale = res / float(tracks.resolution)
        self.face = tracks.face.copy()  # -1 = not lifted
        self.bary = tracks.bary.copy()
        self._build()

    def _build(self) -> None:
        tracks, device = self.src, self.device
        keep = np.nonzero(self.face >= 0)[0]
        self.n = len(keep)
        self.tri = self.rest.faces[torch.as_tensor(self.face[keep], device=device)]  # [M, 3]
        self.bary_t = torch.as_tensor(self.bary[keep], dtype=torch.float32, device=device)
        xy = tracks.xy[:, keep] * self.scale
        self.xy = torch.as_tensor(xy, dtype=torch.float32, device=device)
        w = tracks.confidence[:, keep] * tracks.visible[:, keep]
        self.weight = torch.as_tensor(w, dtype=torch.float32, device=device)  # [T, M]

    @property
    def n_relifted(self) -> int:
        return int(((self.src.start > 0) & (self.face >= 0)).sum())

    @torch.no_grad()
    def relift(self, verts_at: dict[int, Tensor]) -> None:
        """Lift every re-seeded track through ``verts_at[s]`` (skinned vertices [V, 3] at its
        start frame s), replacing earlier re-lifts."""
        from pipeline.conventions import reference_camera
        from pipeline.stages.tracks import pick_surface

        tracks = self.src
        cam = reference_camera(int(tracks.resolution))
        faces = self.rest.faces.cpu()
        for s, verts in verts_at.items():
            ids = np.nonzero(tracks.start == s)[0]
            if s == 0 or len(ids) == 0:
                continue
            f, b = pick_surface(verts.cpu(), faces, cam.viewmat, cam.K, tracks.xy[s, ids])
            self.face[ids], self.bary[ids] = f, b
        self._build()

    def state(self) -> dict:
        """Tensors only (checkpoints are read with ``weights_only``)."""
        return {
            "face": torch.from_numpy(self.face.copy()),
            "bary": torch.from_numpy(self.bary.copy()),
        }

    def load_state(self, state: dict) -> None:
        self.face = state["face"].numpy().astype(np.int64)
        self.bary = state["bary"].numpy().astype(np.float32)
        self._build()


def relift_steps(cfg: DynamicConfig) -> list[int]:
    """The steps at which re-seeded tracks are lifted through the current motion."""
    if not (cfg.tracks and cfg.relift):
        return []
    return sorted({max(1, round(f * cfg.steps)) for f in cfg.relift_at if 0 < f < 1})


class _Objective:
    """The loss of one step: sampled reference frames + geometric regularisers."""

    def __init__(
        self,
        rest: RestModel,
        pre: PreprocessResult,
        cfg: DynamicConfig,
        device,
        tracks: TracksResult | None = None,
    ):
        from pipeline.conventions import reference_camera

        self.rest = rest
        self.cfg = cfg
        res = cfg.resolution or pre.record.resolution
        self.camera = reference_camera(res)
        rgb, masks = _resize_targets(pre.frames.rgb, pre.frames.masks, res)
        self.target_rgb = torch.from_numpy(rgb).to(device)
        self.target_mask = torch.from_numpy(masks).to(device)
        self.times = torch.from_numpy(np.asarray(pre.frames.times, np.float32)).to(device)
        fwd = -self.camera.position / np.linalg.norm(self.camera.position)
        self.view_axis = torch.as_tensor(fwd, dtype=torch.float32, device=device)
        self.radius = float(pre.record.object_radius)
        self.res = res
        self.viewmat = torch.as_tensor(self.camera.viewmat, dtype=torch.float32, device=device)
        self.K = torch.as_tensor(self.camera.K, dtype=torch.float32, device=device)
        self.tracks: _TrackTargets | None = None
        if cfg.tracks and cfg.w_track > 0 and tracks is not None and tracks.lifted.any():
            if tracks.xy.shape[0] != pre.frames.n_frames:
                raise DynamicStageError(
                    f"the tracks cover {tracks.xy.shape[0]} frames, the video "
                    f"{pre.frames.n_frames}; re-run the tracks stage"
                )
            self.tracks = _TrackTargets(tracks, rest, res, device)

    def track_term(self, sk: SkinnedVertices, idx: np.ndarray, outs: list) -> Tensor:
        """The track loss of the sampled frames (``pipeline.losses.tracks``)."""
        tt = self.tracks
        assert tt is not None
        pts = surface_points(sk.verts, tt.tri, tt.bary_t)  # [F, M, 3]
        uv, z = project_points(pts, self.viewmat, self.K)
        sel = torch.as_tensor(idx, dtype=torch.long, device=uv.device)
        w = tt.weight[sel].clone()
        tol = self.cfg.track_depth_tol * self.radius
        for j, out in enumerate(outs):
            depth = out.expected_depth.detach()[..., 0]
            alpha = out.alpha.detach()[..., 0]
            w[j] = w[j] * depth_visible(uv[j].detach(), z[j].detach(), depth, alpha, tol)
        return track_loss(uv, tt.xy[sel], w, float(self.res), self.cfg.track_huber_px)

    @torch.no_grad()
    def relift(self, net: DeformationNetwork) -> None:
        """Re-lift the re-seeded tracks through the motion ``net`` gives now."""
        tt = self.tracks
        if tt is None:
            return
        starts = sorted(int(s) for s in np.unique(tt.src.start) if s > 0)
        if not starts:
            return
        sel = torch.as_tensor(starts, dtype=torch.long, device=self.times.device)
        sk, _ = self.rest.deform(net, self.times[sel])
        tt.relift({s: sk.verts[j] for j, s in enumerate(starts)})

    def __call__(self, net: DeformationNetwork, idx: np.ndarray):
        cfg, rest = self.cfg, self.rest
        sel = torch.as_tensor(idx, dtype=torch.long, device=self.times.device)
        shape = rest.rest_shape()
        rest_v = shape[0]
        sk, dg = rest.deform(net, self.times[sel], shape)
        refs: list[Tensor] = []
        masks: list[Tensor] = []
        rgbs: list[Tensor] = []
        outs = []
        for j, i in enumerate(idx.tolist()):
            out = render(rest.frame_gaussians(dg, j), self.camera, WHITE, backend=cfg.backend)
            refs.append(rgb_l2(out.rgb, self.target_rgb[i]))
            masks.append(mask_l2(out.alpha, self.target_mask[i]))
            rgbs.append(out.rgb)
            outs.append(out)
        terms: dict[str, Tensor] = {
            "ref": torch.stack(refs).mean(),
            "mask": torch.stack(masks).mean(),
        }
        total = cfg.w_ref * terms["ref"] + cfg.w_mask * terms["mask"]
        arap = rest.arap_at(rest_v)
        if arap is not None:
            terms["arap"] = arap_energy(
                arap, sk.verts, sk.rotation_matrices(), cfg.rigidity_robust
            ).mean()
            total = total + cfg.w_arap * terms["arap"]
        if cfg.normal_consistency and cfg.w_normal > 0:
            nc = [normal_consistency(sk.verts[j], rest.faces, rest.pairs) for j in range(len(idx))]
            terms["normal"] = torch.stack(nc).mean() * rest.nc_scale
            total = total + cfg.w_normal * terms["normal"]
        if self.tracks is not None:
            terms["track"] = self.track_term(sk, idx, outs)
            total = total + cfg.w_track * terms["track"]
        if cfg.w_strain > 0:
            rest_len = rest.rest_edge_lengths(rest_v)
            terms["strain"] = edge_strain(sk.verts, rest.edges, rest_len, cfg.rigidity_robust)
            total = total + cfg.w_strain * terms["strain"]
        if cfg.w_depth > 0 or cfg.w_depth_mean > 0:
            dz = (sk.verts - rest_v) @ self.view_axis  # [F, V]
            if cfg.w_depth > 0:
                terms["depth"] = (dz * dz).mean() / self.radius**2
                total = total + cfg.w_depth * terms["depth"]
            if cfg.w_depth_mean > 0:
                mean_dz = dz.mean(-1)  # [F]: the whole object's drift along the view axis
                terms["depth_mean"] = (mean_dz * mean_dz).mean() / self.radius**2
                total = total + cfg.w_depth_mean * terms["depth_mean"]
        if rest.rest_depth is not None:
            dv = rest_v - rest.verts
            terms["rest_depth"] = (dv * dv).sum(-1).mean() / self.radius**2
            total = total + cfg.w_rest_depth * terms["rest_depth"]
        if cfg.skinning == "hybrid":
            terms["eta"] = sk.eta.detach().mean()  # reported, not a loss
        return total, terms, rgbs[0]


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
    if cfg.guidance != "none":
        raise GuidanceUnavailable(
            f"dynamic.guidance {cfg.guidance!r} is not available in this build; use 'none'"
        )
    pre, ref = inputs.preprocess, inputs.refine
    if ref.mesh.n_verts < cfg.k + 1:
        raise DynamicStageError(
            f"the refined mesh has {ref.mesh.n_verts} vertices; dynamic.k = {cfg.k} needs "
            f"at least {cfg.k + 1}"
        )
    device = resolve_device(config.device)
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
    objective = _Objective(rest, pre, cfg, device, inputs.tracks)
    if objective.tracks is not None:
        ctx.log(f"track loss on {objective.tracks.n} lifted tracks")
    T = pre.frames.n_frames

    torch.manual_seed(config.seed)  # Ψ's trunk initialisation
    net = DeformationNetwork(network_config(cfg)).to(device)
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
        loss, terms, rgb = objective(net, idx)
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
        {"config": network_config(cfg).to_dict(), "state_dict": net.state_dict()},
        ctx.stage_dir / NET_NAME,
    )
    write_json(ctx.stage_dir / "metrics.json", metrics)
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


# -- artifacts ----------------------------------------------------------------------------
def save_result(result: DynamicResult, stage_dir: Path) -> None:
    """``result.npz`` (everything but the metrics, uncompressed) and ``metrics.json``."""
    m, sg = result.rest_mesh, result.gaussians
    arrays: dict[str, np.ndarray] = {
        "times": result.times.astype(np.float32),
        "fps": np.asarray(result.fps, np.float64),
        "verts": result.verts,
        "vert_rot_log": result.vert_rot_log,
        "gs_means": result.gs_means,
        "gs_quats_wxyz": result.gs_quats_wxyz,
        "gs_scales": result.gs_scales,
        "gs_opacities": result.gs_opacities,
        "gs_colors": result.gs_colors,
        "rest_verts": m.verts.detach().cpu().float().numpy(),
        "faces": m.faces.detach().cpu().numpy().astype(np.int64),
        **surface_gaussians_arrays(sg, prefix="sg_"),
    }
    if m.vert_colors is not None:
        arrays["vert_colors"] = m.vert_colors.detach().cpu().float().numpy()
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    atomic_write_bytes(buf.getvalue(), Path(stage_dir) / RESULT_NAME)
    write_json(Path(stage_dir) / "metrics.json", result.metrics)


def load(stage_dir: Path) -> DynamicResult:
    """Read ``result.npz`` (+ ``metrics.json``) of a finished dynamic stage."""
    stage_dir = Path(stage_dir)
    path = stage_dir / RESULT_NAME
    if not path.is_file():
        raise DynamicStageError(f"no dynamic result at {path}")
    with np.load(path, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    colors = torch.from_numpy(a["vert_colors"]) if "vert_colors" in a else None
    mesh = TriMesh(torch.from_numpy(a["rest_verts"]), torch.from_numpy(a["faces"]), colors)
    sg = surface_gaussians_from_arrays(a, prefix="sg_")
    metrics_path = stage_dir / "metrics.json"
    metrics = json.loads(metrics_path.read_text()) if metrics_path.is_file() else {}
    return DynamicResult(
        rest_mesh=mesh,
        gaussians=sg,
        times=a["times"],
        fps=float(a["fps"]),
        verts=a["verts"],
        vert_rot_log=a["vert_rot_log"],
        gs_means=a["gs_means"],
        gs_quats_wxyz=a["gs_quats_wxyz"],
        gs_scales=a["gs_scales"],
        gs_opacities=a["gs_opacities"],
        gs_colors=a["gs_colors"],
        metrics=metrics,
    )


def load_network(stage_dir: Path) -> DeformationNetwork:
    """The trained Ψ of a finished dynamic stage (``net.pt``)."""
    state = torch.load(Path(stage_dir) / NET_NAME, map_location="cpu", weights_only=True)
    net = DeformationNetwork(DeformNetConfig.from_dict(state["config"]))
    net.load_state_dict(state["state_dict"])
    return net
