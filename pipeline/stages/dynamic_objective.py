"""One step's loss of the dynamic stage (``pipeline.stages.dynamic``): the reference
targets, the frame sampling and time curriculum, the lifted 2D tracks and
:class:`Objective`, the sum of the image, track and rigidity terms."""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import Tensor

from pipeline.config import DynamicConfig
from pipeline.conventions.cameras import project_points
from pipeline.deform import DeformationNetwork
from pipeline.deform.skinning import SkinnedVertices
from pipeline.losses.arap import arap_energy
from pipeline.losses.image import mask_blur_l2, mask_l2, rgb_l2
from pipeline.losses.mesh_reg import normal_consistency
from pipeline.losses.tracks import (
    ball_average,
    ball_strain,
    depth_visible,
    edge_strain,
    surface_points,
    track_loss,
)
from pipeline.losses.volume import rest_volumes, segment_volumes, volume_change, volume_segments
from pipeline.render import render
from pipeline.stages.artifacts import PreprocessResult
from pipeline.stages.dynamic_model import RestModel
from pipeline.stages.errors import DynamicStageError
from pipeline.stages.tracks import TracksResult

WHITE = (1.0, 1.0, 1.0)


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


class TrackTargets:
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


class Objective:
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
        self.blur_px = res / 256.0  # the coarse mask term's blur scales with the render
        self.viewmat = torch.as_tensor(self.camera.viewmat, dtype=torch.float32, device=device)
        self.K = torch.as_tensor(self.camera.K, dtype=torch.float32, device=device)
        self.tracks: TrackTargets | None = None
        self.strain_ball: Tensor | None = None
        if cfg.w_strain > 0 and cfg.strain_radius > 0:
            self.strain_ball = ball_average(rest.verts, cfg.strain_radius * self.radius)
        if cfg.w_volume > 0:
            n = cfg.volume_segments
            self.volume_labels = volume_segments(rest.verts, rest.faces, n)
            self.rest_volumes = rest_volumes(rest.verts, rest.faces, self.volume_labels, n)
        if cfg.tracks and cfg.w_track > 0 and tracks is not None and tracks.lifted.any():
            if tracks.xy.shape[0] != pre.frames.n_frames:
                raise DynamicStageError(
                    f"the tracks cover {tracks.xy.shape[0]} frames, the video "
                    f"{pre.frames.n_frames}; re-run the tracks stage"
                )
            self.tracks = TrackTargets(tracks, rest, res, device)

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

    def __call__(self, net: DeformationNetwork, idx: np.ndarray, novel=None):
        """The step's loss at frames ``idx``; ``novel(scenes, idx)``, when given, is the SDS
        term of the deformed Gaussians of those frames (one scene per frame)."""
        cfg, rest = self.cfg, self.rest
        sel = torch.as_tensor(idx, dtype=torch.long, device=self.times.device)
        shape = rest.rest_shape()
        rest_v = shape[0]
        sk, dg = rest.deform(net, self.times[sel], shape)
        refs: list[Tensor] = []
        masks: list[Tensor] = []
        coarse: list[Tensor] = []
        rgbs: list[Tensor] = []
        outs = []
        for j, i in enumerate(idx.tolist()):
            out = render(rest.frame_gaussians(dg, j), self.camera, WHITE, backend=cfg.backend)
            refs.append(rgb_l2(out.rgb, self.target_rgb[i]))
            masks.append(mask_l2(out.alpha, self.target_mask[i]))
            if cfg.w_mask_coarse > 0:
                coarse.append(
                    mask_blur_l2(out.alpha, self.target_mask[i], cfg.mask_levels, self.blur_px)
                )
            rgbs.append(out.rgb)
            outs.append(out)
        terms: dict[str, Tensor] = {
            "ref": torch.stack(refs).mean(),
            "mask": torch.stack(masks).mean(),
        }
        total = cfg.w_ref * terms["ref"] + cfg.w_mask * terms["mask"]
        if coarse:
            terms["mask_coarse"] = torch.stack(coarse).mean()
            total = total + cfg.w_mask_coarse * terms["mask_coarse"]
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
            if self.strain_ball is not None:
                terms["strain"] = ball_strain(
                    sk.verts, rest.edges, rest_len, self.strain_ball, cfg.rigidity_robust
                )
            else:
                terms["strain"] = edge_strain(sk.verts, rest.edges, rest_len, cfg.rigidity_robust)
            total = total + cfg.w_strain * terms["strain"]
        if cfg.w_volume > 0:
            v0 = self.rest_volumes
            if rest.learns_shape:  # the learned rest shape's own volumes (checked once above)
                v0 = segment_volumes(rest_v[None], rest.faces, self.volume_labels, v0.shape[0])[0]
            terms["volume"] = volume_change(sk.verts, rest.faces, self.volume_labels, v0)
            total = total + cfg.w_volume * terms["volume"]
        if cfg.w_depth > 0 or cfg.w_depth_mean > 0:
            dz = (sk.verts - rest_v) @ self.view_axis  # [F, V]
            if cfg.w_depth > 0:
                terms["depth"] = (dz * dz).mean() / self.radius**2
                total = total + cfg.w_depth * terms["depth"]
            if cfg.w_depth_mean > 0:
                mean_dz = dz.mean(-1)  # [F]: the whole object's drift along the view axis
                terms["depth_mean"] = (mean_dz * mean_dz).mean() / self.radius**2
                total = total + cfg.w_depth_mean * terms["depth_mean"]
        if novel is not None:
            scenes = [rest.frame_gaussians(dg, j) for j in range(len(idx))]
            terms["sds"] = novel(scenes, idx)
            total = total + cfg.w_sds * terms["sds"]
        if rest.rest_depth is not None:
            dv = rest_v - rest.verts
            terms["rest_depth"] = (dv * dv).sum(-1).mean() / self.radius**2
            total = total + cfg.w_rest_depth * terms["rest_depth"]
        if cfg.skinning == "hybrid":
            terms["eta"] = sk.eta.detach().mean()  # reported, not a loss
        return total, terms, rgbs[0]
