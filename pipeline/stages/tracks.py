"""Stage 4, tracks: 2D point tracks from the video, lifted to the refined surface.

Not in the paper (docs/tracks.md). The reference-view RGB and mask losses are local: where
one view is ambiguous they let a part shrink instead of turn. The video's texture moves with
the surface, so long 2D tracks pin where each visible surface point goes.

1. ``pipeline.tracking.track_points`` on the preprocessed frames (working resolution, on
   white, inside the masks): seeds on a grid of the reference frame's eroded mask, chained
   dense flow with forward-backward checks, drift correction against the seed frame,
   occlusion flags, re-seeding, a confidence per track and frame.
2. **Lifting**: the refined mesh is rasterised from the reference camera at the working
   resolution (``pipeline.synthetic.raster``, a plain z-buffer triangle rasteriser); each
   reference-frame seed (a pixel centre) takes the face it sees and the perspective-correct
   barycentrics there, so the point moves with the skinned mesh in the dynamic stage. Seeds
   whose pixel the mesh does not cover, and re-seeded tracks (which start on a later frame,
   where the rest mesh does not apply), are kept but marked not lifted.

Artifacts (``<job>/tracks/``): ``tracks.npz`` (see :class:`TracksResult`), ``metrics.json``,
``overlay.png`` (the reference frame with the tracks' paths, for people).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from pipeline.config import PipelineConfig, TracksConfig, layer_config
from pipeline.stages.artifacts import (
    PreprocessResult,
    RefineResult,
    save_npz,
    write_json,
    write_png,
)
from pipeline.stages.context import StageContext
from pipeline.stages.errors import PipelineError
from pipeline.tracking import TrackingError, TrackParams, track_points

if TYPE_CHECKING:
    import torch

TRACKS_NAME = "tracks.npz"
OVERLAY_NAME = "overlay.png"


class TracksStageError(PipelineError):
    """The tracks stage cannot run on its inputs."""

    code = "tracks_failed"


@dataclass(frozen=True)
class Inputs:
    preprocess: PreprocessResult
    refine: RefineResult


@dataclass(frozen=True)
class TracksResult:
    """M tracks over T frames at the working resolution (numpy)."""

    xy: np.ndarray  # float32 [T, M, 2] pixel positions (pixel centres at +0.5), NaN if none
    visible: np.ndarray  # bool [T, M] the tracker's visibility flag
    confidence: np.ndarray  # float32 [T, M], 0 where not visible
    start: np.ndarray  # int32 [M] seed frame
    face: np.ndarray  # int64 [M] refined-mesh face the seed sees (-1: not lifted)
    bary: np.ndarray  # float32 [M, 3] barycentrics in that face
    resolution: int
    metrics: dict

    @property
    def lifted(self) -> np.ndarray:
        return self.face >= 0

    @property
    def n_tracks(self) -> int:
        return int(self.start.shape[0])


def track_params(cfg: TracksConfig) -> TrackParams:
    return layer_config(TrackParams, cfg)


def lift_seeds(
    verts: np.ndarray, faces: np.ndarray, camera, seeds_xy: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """The face and perspective-correct barycentrics of the mesh surface seen at each seed
    pixel (pixel centres, x then y) from ``camera``; face -1 where no face covers it."""
    from pipeline.synthetic.raster import rasterize

    frag = rasterize(verts, faces, camera, supersample=1)
    h, w = frag.face_id.shape
    j = np.floor(seeds_xy[:, 0]).astype(np.int64)
    i = np.floor(seeds_xy[:, 1]).astype(np.int64)
    inside = (j >= 0) & (j < w) & (i >= 0) & (i < h)
    face = np.full(len(seeds_xy), -1, np.int64)
    bary = np.zeros((len(seeds_xy), 3), np.float32)
    face[inside] = frag.face_id[i[inside], j[inside]]
    bary[inside] = frag.bary[i[inside], j[inside]]
    bary[face < 0] = 0.0
    return face, bary


def pick_surface(
    verts: torch.Tensor,
    faces: torch.Tensor,
    viewmat: np.ndarray,
    K: np.ndarray,
    seeds_xy: np.ndarray,
    chunk: int = 256,
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`lift_seeds` for a few seeds on a posed mesh, in torch and without a raster:
    each seed pixel centre is tested against every projected triangle (2D barycentrics,
    the nearest covering triangle by interpolated depth wins) and the barycentrics are made
    perspective-correct (λ_k / z_k, normalised). Face -1 where no front triangle covers the
    seed. ~100x faster than rasterising the whole image for the few hundred seeds the
    dynamic stage re-lifts per frame."""
    import torch

    from pipeline.conventions.cameras import project_points

    with torch.no_grad():
        uv, z = project_points(verts.detach().double(), viewmat, K)
        tri_uv, tri_z = uv[faces], z[faces]  # [F, 3, 2], [F, 3]
        a, b, c = tri_uv[:, 0], tri_uv[:, 1], tri_uv[:, 2]
        det = (b[:, 0] - a[:, 0]) * (c[:, 1] - a[:, 1]) - (c[:, 0] - a[:, 0]) * (b[:, 1] - a[:, 1])
        ok_face = (det.abs() > 1e-12) & (tri_z > 0).all(-1)
        safe = torch.where(det.abs() > 1e-12, det, torch.ones_like(det))
        pts = torch.as_tensor(np.asarray(seeds_xy, np.float64), dtype=torch.float64)
        face = np.full(len(pts), -1, np.int64)
        bary = np.zeros((len(pts), 3), np.float32)
        for s0 in range(0, len(pts), chunk):
            p = pts[s0 : s0 + chunk, None, :]  # [S, 1, 2]
            l1 = ((p[..., 0] - a[:, 0]) * (c[:, 1] - a[:, 1])
                  - (c[:, 0] - a[:, 0]) * (p[..., 1] - a[:, 1])) / safe  # fmt: skip
            l2 = ((b[:, 0] - a[:, 0]) * (p[..., 1] - a[:, 1])
                  - (p[..., 0] - a[:, 0]) * (b[:, 1] - a[:, 1])) / safe  # fmt: skip
            lam = torch.stack([1.0 - l1 - l2, l1, l2], -1)  # [S, F, 3] screen-space
            inside = (lam >= -1e-9).all(-1) & ok_face
            depth = 1.0 / (lam / tri_z).sum(-1)  # perspective-correct depth
            depth = torch.where(inside, depth, torch.full_like(depth, float("inf")))
            best = depth.argmin(-1)
            hit = torch.isfinite(depth.gather(1, best[:, None])[:, 0])
            lb = lam[torch.arange(len(best)), best] / tri_z[best]
            lb = lb / lb.sum(-1, keepdim=True)
            rows = np.arange(s0, s0 + len(best))[hit.numpy()]
            face[rows] = best[hit].numpy()
            bary[rows] = lb[hit].float().numpy()
    return face, bary


def run(config: PipelineConfig, ctx: StageContext, inputs: Inputs) -> TracksResult:
    cfg = config.tracks
    pre, ref = inputs.preprocess, inputs.refine
    t0 = time.perf_counter()
    rgb = pre.frames.rgb
    masks = pre.frames.masks
    ctx.report(0, 2, {})
    try:
        tr = track_points(rgb, masks, track_params(cfg))
    except TrackingError as exc:
        raise TracksStageError(f"cannot track the video: {exc}") from exc
    track_s = time.perf_counter() - t0
    ctx.report(1, 2, {})
    res = pre.record.resolution
    face = np.full(tr.n_tracks, -1, np.int64)
    bary = np.zeros((tr.n_tracks, 3), np.float32)
    ref_seeds = tr.start == 0
    if ref_seeds.any():
        f, b = lift_seeds(
            ref.mesh.verts.detach().cpu().double().numpy(),
            ref.mesh.faces.detach().cpu().numpy(),
            pre.camera,
            tr.xy[0, ref_seeds].astype(np.float64),
        )
        face[ref_seeds], bary[ref_seeds] = f, b
    vis = tr.visible
    metrics = {
        "tracks": tr.n_tracks,
        "reference_seeds": int(ref_seeds.sum()),
        "lifted": int((face >= 0).sum()),
        "frames": tr.n_frames,
        "visible_fraction_per_frame": [float(vis[t, ref_seeds].mean()) for t in range(len(vis))]
        if ref_seeds.any()
        else [],
        "mean_track_length": float(vis.sum(0).mean()) if tr.n_tracks else 0.0,
        "mean_confidence_visible": float(tr.confidence[vis].mean()) if vis.any() else 0.0,
        "seconds_tracking": round(track_s, 3),
        "seconds": round(time.perf_counter() - t0, 3),
        "params": cfg.model_dump(mode="json"),
    }
    result = TracksResult(tr.xy, tr.visible, tr.confidence, tr.start, face, bary, res, metrics)
    save(result, ctx.stage_dir)
    write_png(ctx.stage_dir / OVERLAY_NAME, overlay(rgb[0], result))
    ctx.report(2, 2, {})
    ctx.log(
        f"{tr.n_tracks} tracks ({metrics['lifted']} lifted to the surface) over "
        f"{tr.n_frames} frames in {track_s:.1f} s"
    )
    return result


def overlay(rgb0: np.ndarray, tracks: TracksResult, max_paths: int = 400) -> np.ndarray:
    """The reference frame with the paths of (a subset of) the lifted tracks."""
    import cv2

    img = np.ascontiguousarray((np.clip(rgb0, 0, 1) * 255).astype(np.uint8))
    ids = np.nonzero(tracks.lifted)[0]
    if len(ids) > max_paths:
        ids = ids[np.linspace(0, len(ids) - 1, max_paths).astype(np.int64)]
    T = tracks.xy.shape[0]
    for m in ids:
        pts = [tracks.xy[t, m] for t in range(T) if tracks.visible[t, m]]
        for a, b in zip(pts[:-1], pts[1:], strict=False):
            pa = (int(a[0] * 4), int(a[1] * 4))
            pb = (int(b[0] * 4), int(b[1] * 4))
            cv2.line(img, pa, pb, (220, 40, 40), 1, cv2.LINE_AA, shift=2)
    return img.astype(np.float32) / 255.0


def save(result: TracksResult, stage_dir: Path) -> None:
    save_npz(
        Path(stage_dir) / TRACKS_NAME,
        compressed=False,
        xy=result.xy.astype(np.float32),
        visible=result.visible,
        confidence=result.confidence.astype(np.float32),
        start=result.start.astype(np.int32),
        face=result.face.astype(np.int64),
        bary=result.bary.astype(np.float32),
        resolution=np.asarray(result.resolution, np.int64),
    )
    write_json(Path(stage_dir) / "metrics.json", result.metrics)


def load(stage_dir: Path) -> TracksResult:
    stage_dir = Path(stage_dir)
    path = stage_dir / TRACKS_NAME
    if not path.is_file():
        raise TracksStageError(f"no tracks at {path}")
    with np.load(path, allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    mp = stage_dir / "metrics.json"
    metrics = json.loads(mp.read_text()) if mp.is_file() else {}
    return TracksResult(
        a["xy"],
        a["visible"].astype(bool),
        a["confidence"],
        a["start"],
        a["face"],
        a["bary"],
        int(a["resolution"]),
        metrics,
    )
