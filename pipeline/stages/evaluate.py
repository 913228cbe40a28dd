"""Stage 7 (optional), evaluate: score a finished result (docs/evaluation.md, "Metrics").

Run only when asked (``until="evaluate"``, the batch items' stage list); a plain run stops
after export. Reads the preprocess and dynamic artifacts, the other stages' manifests (time
and peak memory) and, when the job has one, the ground truth ``<job>/truth/``
(:func:`pipeline.stages.truth.load_truth`: test views with cameras, optional meshes).

- **Reference view** (always): the result's Gaussians of every frame rendered on white in
  the reference camera at the working resolution against the preprocessed frames (on
  white): PSNR, SSIM, mask IoU (alpha > 0.5 against the mask > 0.5), per frame and mean.
- **Test views** (truth views): the Gaussians mapped into the source world through the crop
  record (:class:`~pipeline.stages.dynamic_eval.WorldMap`, the source camera being the
  reference pose at the video's resolution), rendered on white through each view's camera
  at its resolution, against the truth frame of the same source frame composited on white:
  PSNR, SSIM, mask IoU per view and frame; the means over views and frames.
- **Meshes** (truth meshes): Chamfer distance and normal consistency of the result's mesh
  (mapped into the source world) against the truth mesh of each frame, surface-motion
  fidelity (:func:`~pipeline.stages.dynamic_eval.motion_fidelity`, its ``motion_fidelity``
  value is the headline).
- **Temporal smoothness** of the result's vertices (always, from 3 frames).
- **Learned** (local weights in ``evaluate.*_path``, and test views): LPIPS and CLIP image
  similarity over the test-view pairs, FVD between the truth's and the renders' test-view
  clips (one clip per view).

Every metric key of ``metrics.json`` is present: a number, or null with its reason under
``absent``. PSNR of identical images is capped at :data:`PSNR_CAP` dB (JSON has no inf).

Artifacts (``<job>/evaluate/``): ``metrics.json``, ``thumb_ref.png`` and
``thumb_<view>.png`` (first and middle frame, render | target).
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline import fileio
from pipeline.config import STAGES, EvaluateConfig, PipelineConfig
from pipeline.conventions.cameras import (
    DEFAULT_DISTANCE,
    DEFAULT_FOV_Y_DEG,
    OrbitCamera,
    reference_camera,
)
from pipeline.losses import learned
from pipeline.losses.image import mask_iou, psnr
from pipeline.losses.metrics import normal_consistency, ssim, temporal_smoothness
from pipeline.render import render
from pipeline.stages.artifacts import DynamicResult, PreprocessResult, write_png
from pipeline.stages.context import StageContext
from pipeline.stages.dynamic_eval import (
    EvaluationError,
    WorldMap,
    chamfer,
    motion_fidelity,
    to_source_gaussians,
)
from pipeline.stages.refine import resolve_device
from pipeline.structures import Gaussians

log = logging.getLogger(__name__)

METRICS_NAME = "metrics.json"
VERSION = 1
PSNR_CAP = 100.0  # dB: the PSNR of an MSE of 1e-10 (identical images)
WHITE = (1.0, 1.0, 1.0)
THUMB_SIDE = 128
METRIC_KEYS = (
    "ref_psnr", "ref_ssim", "ref_mask_iou",
    "test_psnr", "test_ssim", "test_mask_iou",
    "chamfer", "normal_consistency", "motion_fidelity",
    "temporal_smoothness", "lpips", "clip", "fvd",
)  # fmt: skip
NO_TRUTH = "no ground truth (the job has no truth/ folder)"


@dataclass(frozen=True)
class Inputs:
    preprocess: PreprocessResult
    dynamic: DynamicResult
    truth_path: Path | None  # <job>/truth, None when the job has none


@dataclass(frozen=True)
class EvaluateResult:
    """``metrics.json`` as read back (the contract's dictionary)."""

    metrics: dict[str, Any]

    @property
    def values(self) -> dict[str, float | None]:
        return self.metrics["metrics"]


def load(stage_dir: Path) -> EvaluateResult:
    return EvaluateResult(json.loads((Path(stage_dir) / METRICS_NAME).read_text()))


def _load_truth(folder: Path) -> Any:
    """:func:`pipeline.stages.truth.load_truth` (imported here: the evaluate stage runs
    without truth too)."""
    from pipeline.stages.truth import load_truth

    return load_truth(folder)


def _psnr(pred: np.ndarray, target: np.ndarray) -> float:
    return min(psnr(pred, target), PSNR_CAP)


def _mean(values: list[float]) -> float:
    return float(np.mean(values))


def source_camera(pre: PreprocessResult) -> OrbitCamera:
    """The camera the video was seen by, as the pipeline assumes it: the reference pose
    (azimuth 0, elevation 0, the default distance and field of view) at the video's size."""
    r = pre.record
    return OrbitCamera(
        0.0, 0.0, DEFAULT_DISTANCE, DEFAULT_FOV_Y_DEG, int(r.source_width), int(r.source_height)
    )


def frame_gaussians(dyn: DynamicResult, i: int, device: torch.device) -> Gaussians:
    g = dyn.frame_gaussians(i)
    return Gaussians(*(x.to(device) for x in (g.means, g.quats_wxyz, g.scales,
                                              g.opacities, g.colors)))  # fmt: skip


def _render(g: Gaussians, cam: OrbitCamera, backend) -> tuple[np.ndarray, np.ndarray]:
    out = render(g, cam, WHITE, backend=backend)
    return out.rgb.detach().cpu().numpy(), out.alpha.detach().cpu().numpy()


def _thumb(path: Path, pairs: list[tuple[np.ndarray, np.ndarray]]) -> None:
    """Rows of (render | target) tiles, each scaled to at most THUMB_SIDE px."""
    import cv2

    rows = []
    for a, b in pairs:
        h, w = a.shape[:2]
        k = min(1.0, THUMB_SIDE / max(h, w))
        size = (max(1, round(w * k)), max(1, round(h * k)))
        tiles = [cv2.resize(np.asarray(x, np.float32), size, interpolation=cv2.INTER_AREA)
                 for x in (a, b)]  # fmt: skip
        rows.append(np.concatenate(tiles, axis=1))
    write_png(path, np.concatenate(rows, axis=0))


def _finite(x: float | None) -> float | None:
    return None if x is None or not math.isfinite(x) else float(x)


def stage_costs(job_dir: Path) -> dict[str, dict[str, float | None]]:
    """Seconds and peak memory of each finished stage before evaluate, from its manifest."""
    out: dict[str, dict[str, float | None]] = {}
    for stage in STAGES:
        if stage == "evaluate":
            continue
        path = Path(job_dir) / stage / "manifest.json"
        try:
            m = json.loads(path.read_text())
        except (OSError, json.JSONDecodeError):
            continue
        out[stage] = {
            "seconds": _finite(m.get("seconds")),
            "peak_rss_mb": _finite(m.get("peak_rss_mb")),
            "peak_cuda_mb": _finite(m.get("peak_cuda_mb")),
        }
    return out


class _Learned:
    """The learned metrics the config gives weights for; each absent one has a reason."""

    def __init__(self, cfg: EvaluateConfig, device: torch.device) -> None:
        self.models: dict[str, Any] = {}
        self.absent: dict[str, str] = {}
        loaders: dict[str, tuple[str | None, Callable[..., Any]]] = {
            "lpips": (cfg.lpips_path, learned.Lpips.load),
            "clip": (cfg.clip_path, learned.ClipImageSimilarity.load),
            "fvd": (cfg.fvd_path, learned.VideoFeatures.load),
        }
        for name, (path, loader) in loaders.items():
            if path is None:
                self.absent[name] = f"no {name.upper()} weights registered (evaluate.{name}_path)"
                continue
            try:
                self.models[name] = loader(path, device)
            except learned.LearnedMetricUnavailable as exc:
                self.absent[name] = str(exc)


def run(config: PipelineConfig, ctx: StageContext, inputs: Inputs) -> EvaluateResult:
    cfg = config.evaluate
    pre, dyn = inputs.preprocess, inputs.dynamic
    device = resolve_device(config.device)
    T = dyn.n_frames
    if len(pre.record.frame_indices) != T or pre.frames.n_frames != T:
        raise EvaluationError(
            f"{T} result frames but {pre.frames.n_frames} preprocessed frames "
            f"({len(pre.record.frame_indices)} in the record)"
        )
    values: dict[str, float | None] = dict.fromkeys(METRIC_KEYS)
    absent: dict[str, str] = {}
    per_frame: dict[str, list[float | None]] = {}
    per_view: dict[str, dict[str, float | None]] = {}
    thumbs: dict[str, str] = {}
    mid = T // 2
    with torch.no_grad():
        gs = [frame_gaussians(dyn, i, device) for i in range(T)]

        # reference view
        cam = reference_camera(pre.record.resolution)
        p, s, iou, keep = [], [], [], {}
        for i in range(T):
            rgb, alpha = _render(gs[i], cam, cfg.backend)
            target = pre.frames.rgb[i]
            p.append(_psnr(rgb, target))
            s.append(ssim(rgb, target))
            iou.append(mask_iou(alpha, pre.frames.masks[i]))
            if i in (0, mid):
                keep[i] = (rgb, target)
        values |= {"ref_psnr": _mean(p), "ref_ssim": _mean(s), "ref_mask_iou": _mean(iou)}
        per_frame |= {"ref_psnr": p, "ref_ssim": s, "ref_mask_iou": iou}
        _thumb(ctx.stage_dir / "thumb_ref.png", [keep[i] for i in sorted(keep)])
        thumbs["ref"] = "evaluate/thumb_ref.png"
        ctx.log(f"reference view: PSNR {values['ref_psnr']:.2f} dB, SSIM {values['ref_ssim']:.4f}")

        # temporal smoothness of the result's mesh
        if T >= 3:
            values["temporal_smoothness"] = temporal_smoothness(dyn.verts)
        else:
            absent["temporal_smoothness"] = f"needs at least 3 frames, the result has {T}"

        truth = _load_truth(inputs.truth_path) if inputs.truth_path is not None else None
        views: dict[str, Any] = dict(truth.views) if truth is not None else {}
        meshes = truth.meshes if truth is not None else None
        src = [int(x) for x in pre.record.frame_indices]
        wm = WorldMap.from_crop(pre.record, source_camera(pre)) if truth is not None else None
        renders: dict[str, list[np.ndarray]] = {}
        targets: dict[str, list[np.ndarray]] = {}
        if views:
            assert wm is not None
            src_gs = [to_source_gaussians(g, wm) for g in gs]
            tp, ts, ti = [], [], []  # [view][frame]
            for name, view in views.items():
                vp, vs, vi = [], [], []
                renders[name], targets[name] = [], []
                for i in range(T):
                    rgb, alpha = _render(src_gs[i], view.camera, cfg.backend)
                    target = np.asarray(view.rgb_on_white(src[i]), np.float32)
                    if target.shape != rgb.shape:
                        raise EvaluationError(
                            f"truth view {name!r} frame {src[i]} is {target.shape[:2]} but its "
                            f"camera is {view.camera.height}x{view.camera.width}"
                        )
                    vp.append(_psnr(rgb, target))
                    vs.append(ssim(rgb, target))
                    vi.append(mask_iou(alpha, view.alpha(src[i])))
                    renders[name].append(rgb)
                    targets[name].append(target)
                per_view[name] = {"psnr": _mean(vp), "ssim": _mean(vs), "mask_iou": _mean(vi)}
                tp.append(vp)
                ts.append(vs)
                ti.append(vi)
                thumb = f"thumb_{name}.png"
                pairs = [(renders[name][i], targets[name][i]) for i in sorted({0, mid})]
                _thumb(ctx.stage_dir / thumb, pairs)
                thumbs[name] = f"evaluate/{thumb}"
            values |= {"test_psnr": float(np.mean(tp)), "test_ssim": float(np.mean(ts)),
                       "test_mask_iou": float(np.mean(ti))}  # fmt: skip
            per_frame |= {
                "test_psnr": np.mean(tp, 0).tolist(),
                "test_ssim": np.mean(ts, 0).tolist(),
                "test_mask_iou": np.mean(ti, 0).tolist(),
            }
            ctx.log(f"{len(views)} test views: PSNR {values['test_psnr']:.2f} dB")
        else:
            why = NO_TRUTH if truth is None else "the ground truth has no test views"
            absent |= dict.fromkeys(("test_psnr", "test_ssim", "test_mask_iou"), why)

        if meshes is not None:
            assert wm is not None
            _mesh_metrics(dyn, meshes, src, wm, cfg, values, absent, per_frame)
        else:
            why = NO_TRUTH if truth is None else "no ground-truth meshes"
            absent |= dict.fromkeys(("chamfer", "normal_consistency", "motion_fidelity"), why)

        _learned_metrics(cfg, device, renders, targets, values, absent, per_frame)

    stages = stage_costs(ctx.stage_dir.parent)
    for key, value in values.items():
        if value is not None and not math.isfinite(value):
            values[key] = None
            absent.setdefault(key, "not a finite number")
        if values[key] is None:
            absent.setdefault(key, "not computed")
    metrics = {
        "version": VERSION,
        "metrics": values,
        "absent": {k: absent[k] for k in METRIC_KEYS if values[k] is None},
        "per_frame": {k: [_finite(x) for x in v] for k, v in per_frame.items()},
        "per_view": {v: {k: _finite(x) for k, x in d.items()} for v, d in per_view.items()},
        "stages": stages,
        "thumbnails": thumbs,
    }
    fileio.atomic_write_text(
        ctx.stage_dir / METRICS_NAME, json.dumps(metrics, indent=2, allow_nan=False) + "\n"
    )
    return EvaluateResult(metrics)


def _mesh_metrics(
    dyn: DynamicResult,
    meshes: Any,
    src: list[int],
    wm: WorldMap,
    cfg: EvaluateConfig,
    values: dict[str, float | None],
    absent: dict[str, str],
    per_frame: dict[str, list[float | None]],
) -> None:
    """Chamfer, normal consistency (per frame, mean) and motion fidelity in the source world."""
    gt_v = np.asarray(meshes.verts, np.float64)
    gt_f = np.asarray(meshes.faces, np.int64)
    if max(src) >= len(gt_v):
        raise EvaluationError(f"frame {max(src)} is beyond the {len(gt_v)} truth mesh frames")
    faces = dyn.rest_mesh.faces.numpy()
    mapped = np.stack([wm.to_source(v) for v in dyn.verts])
    n = cfg.chamfer_samples
    ch = [chamfer(mapped[i], faces, gt_v[s], gt_f, n, seed=i) for i, s in enumerate(src)]
    nc = [normal_consistency(mapped[i], faces, gt_v[s], gt_f, n, seed=i) for i, s in enumerate(src)]
    values |= {"chamfer": _mean(ch), "normal_consistency": _mean(nc)}
    per_frame |= {"chamfer": ch, "normal_consistency": nc}
    if len(src) < 2:
        absent["motion_fidelity"] = "motion fidelity needs at least two frames"
        return
    try:
        score = motion_fidelity(mapped, gt_v[src], gt_f)
    except EvaluationError as exc:  # e.g. a truth that does not move
        absent["motion_fidelity"] = str(exc)
        return
    values["motion_fidelity"] = score.fidelity
    curve: list[float | None] = [None] * len(src)
    for t, v in zip(score.frames, score.per_frame):
        curve[t] = v
    per_frame["motion_fidelity"] = curve


def _learned_metrics(
    cfg: EvaluateConfig,
    device: torch.device,
    renders: dict[str, list[np.ndarray]],
    targets: dict[str, list[np.ndarray]],
    values: dict[str, float | None],
    absent: dict[str, str],
    per_frame: dict[str, list[float | None]],
) -> None:
    """LPIPS and CLIP over every test-view pair, FVD over the test-view clips."""
    keys = ("lpips", "clip", "fvd")
    if not renders:
        absent |= dict.fromkeys(keys, "no ground-truth test views to compare with")
        return
    models = _Learned(cfg, device)
    absent |= models.absent
    names = list(renders)
    if "lpips" in models.models:
        net = models.models["lpips"]
        d = [net.distance(np.stack(renders[v]), np.stack(targets[v])) for v in names]
        values["lpips"] = float(np.mean(d))
        per_frame["lpips"] = np.mean(d, 0).tolist()
    if "clip" in models.models:
        clip = models.models["clip"]
        c = [clip.similarity(renders[v], targets[v]) for v in names]
        values["clip"] = float(np.mean(c))
        per_frame["clip"] = np.mean(c, 0).tolist()
    if "fvd" in models.models:
        if len(names) < 2:
            absent["fvd"] = "FVD needs at least two test-view clips"
            return
        from pipeline.losses.metrics import frechet_distance, gaussian_stats

        feats = models.models["fvd"]
        real = gaussian_stats(feats.features([np.stack(targets[v]) for v in names]))
        fake = gaussian_stats(feats.features([np.stack(renders[v]) for v in names]))
        values["fvd"] = frechet_distance(*real, *fake)
