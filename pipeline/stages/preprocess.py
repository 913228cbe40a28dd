"""Stage 1, preprocess: input video -> T square frames + masks at the working resolution.

Decode (``video_io``), mask each sampled frame (``masks``: alpha, uniform background or a
local matting model), crop to the union of the masks over all sampled frames, pad to a
square whose size puts the object's half-extent where a sphere of radius
``object_radius`` (0.5) appears in the reference camera (distance 3.8, fov 20°), resize to
``resolution`` and composite on white. The crop is recorded so results map back.

A radius-r sphere at distance D projects to a disc of radius ``f r / sqrt(D² - r²)`` px
(f = focal length in px); the crop's half-size S (source px) maps to half the image, so an
object of half-extent e source px gets ``S = e * tan(fov/2) * sqrt(D² - r²) / r``.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.config import PipelineConfig, PreprocessConfig
from pipeline.conventions.cameras import DEFAULT_DISTANCE, DEFAULT_FOV_Y_DEG
from pipeline.stages import bgmodel
from pipeline.stages import masks as masks_mod
from pipeline.stages import prompt as prompt_mod
from pipeline.stages.artifacts import CropRecord, PreprocessResult, load_preprocess, save_preprocess
from pipeline.stages.context import StageContext, StageInterrupted
from pipeline.stages.errors import MattingUnavailable, NeedsPrompt, NoForeground
from pipeline.stages.mask_preview import mask_preview
from pipeline.stages.video_io import DecodedFrames, DecodeLimits, read_frames
from pipeline.structures import VideoFrames

log = logging.getLogger(__name__)

MIN_FOREGROUND_FRAC = 1e-4  # of the frame area, over the union of all masks
MAX_FOREGROUND_FRAC = 0.97  # a "foreground" covering the whole frame means no separation


@dataclass(frozen=True)
class Inputs:
    input_path: Path  # <job_dir>/input/<original name>


def crop_ratio(
    object_radius: float = 0.5,
    distance: float = DEFAULT_DISTANCE,
    fov_y_deg: float = DEFAULT_FOV_Y_DEG,
) -> float:
    """Crop half-size / object half-extent so the object matches the reference camera."""
    if not 0 < object_radius < distance:
        raise ValueError(f"object_radius must be in (0, distance), got {object_radius}")
    t = math.tan(0.5 * math.radians(fov_y_deg))
    return t * math.sqrt(distance**2 - object_radius**2) / object_radius


def square_crop(bbox: tuple[int, int, int, int], ratio: float) -> tuple[int, int, int]:
    """(x0, y0, x1, y1) exclusive pixel box -> integer square (x0, y0, side) centred on it."""
    x0, y0, x1, y1 = bbox
    if not (x1 > x0 and y1 > y0):
        raise ValueError(f"bbox must have positive size, got {bbox}")
    cx, cy = 0.5 * (x0 + x1), 0.5 * (y0 + y1)
    half = 0.5 * max(x1 - x0, y1 - y0) * ratio
    side = max(2, int(round(2 * half)))
    return int(round(cx - side / 2)), int(round(cy - side / 2)), side


def crop_resize(
    premult: np.ndarray, alpha: np.ndarray, box: tuple[int, int, int], resolution: int
) -> tuple[np.ndarray, np.ndarray]:
    """Crop the square ``box`` (padding outside the frame as transparent), resize to
    ``resolution`` with area averaging of premultiplied colour, composite on white.

    premult float32 [H, W, 3] (colour times alpha), alpha float32 [H, W]
    -> (rgb on white [R, R, 3], alpha [R, R]).
    """
    import cv2

    x0, y0, side = box
    h, w = alpha.shape
    prem = np.zeros((side, side, 4), np.float32)
    sx0, sy0 = max(0, x0), max(0, y0)
    sx1, sy1 = min(w, x0 + side), min(h, y0 + side)
    if sx1 > sx0 and sy1 > sy0:
        prem[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0, :3] = premult[sy0:sy1, sx0:sx1]
        prem[sy0 - y0 : sy1 - y0, sx0 - x0 : sx1 - x0, 3] = alpha[sy0:sy1, sx0:sx1]
    interp = cv2.INTER_AREA if side >= resolution else cv2.INTER_LINEAR
    small = cv2.resize(prem, (resolution, resolution), interpolation=interp)
    a = np.clip(small[..., 3], 0.0, 1.0)
    out = np.clip(small[..., :3] + (1.0 - a[..., None]), 0.0, 1.0)
    return out.astype(np.float32), a.astype(np.float32)


def _to_float(img: np.ndarray) -> np.ndarray:
    return img[..., :3].astype(np.float32) / 255.0


def premultiply(rgb: np.ndarray, alpha: np.ndarray, background: list[float] | None) -> np.ndarray:
    """Premultiplied foreground colour. With a known uniform background the pixel is
    unmixed (``p - (1 - a) bg``), which removes the background from soft edges; otherwise
    the colour is taken as straight (``p * a``)."""
    a = alpha[..., None]
    if background is None:
        return rgb * a
    bg = np.asarray(background, np.float32)
    return np.clip(rgb - (1.0 - a) * bg, 0.0, a)


UNIFORM_NOISE_MAX = 0.05  # robust spread of the border band around its median colour
UNIFORM_FRAC_MIN = 0.6  # share of border pixels within bg_threshold of it (an object may cut it)


@dataclass
class MaskChoice:
    """The per-frame alphas and how they were made (recorded in the crop record)."""

    alphas: list[np.ndarray]
    method: str  # alpha | prompt | matting | background | temporal
    reason: str
    background_rgb: list[float] | None = None
    details: dict = field(default_factory=dict)


def border_uniformity(frames: list[np.ndarray], threshold: float) -> tuple[float, float]:
    """(median border noise, median share of border pixels near the border colour) over
    the frames: a uniform backdrop has little noise and nearly every border pixel on it."""
    noises, fracs = [], []
    for f in frames:
        rgb = _to_float(f)
        h, w = rgb.shape[:2]
        band = masks_mod.border_band(h, w, max(2, int(round(0.02 * min(h, w)))))
        bg, noise = masks_mod.estimate_background(f)
        d = np.linalg.norm(rgb[band] - bg, axis=1)
        noises.append(noise)
        fracs.append(float((d <= threshold).mean()))
    return float(np.median(noises)), float(np.median(fracs))


def _prompt(cfg: PreprocessConfig) -> prompt_mod.Prompt | None:
    if cfg.box is None and not cfg.fg_points:
        return None
    return prompt_mod.Prompt(
        box=cfg.box, fg_points=cfg.fg_points, bg_points=cfg.bg_points, frame=cfg.prompt_frame
    )


def _uniform(decoded: DecodedFrames, cfg: PreprocessConfig, reason: str) -> MaskChoice:
    out, bgs = [], []
    for f in decoded.frames:
        bg, noise = masks_mod.estimate_background(f)
        m = masks_mod.background_mask(
            f, threshold=cfg.bg_threshold, background=bg, noise=noise, grabcut=cfg.grabcut
        )
        out.append(masks_mod.background_alpha(f, m, bg))
        bgs.append(bg)
    bg_mean = np.mean(bgs, axis=0).astype(float).round(4).tolist()
    method = "grabcut" if cfg.grabcut else "background"
    return MaskChoice(out, method, reason, bg_mean)


def compute_masks(decoded: DecodedFrames, cfg: PreprocessConfig, progress=None) -> MaskChoice:
    """Per-frame alpha float32 [H, W] and the method used, chosen as ``preprocess.mask``
    says; ``auto`` tries alpha -> prompt -> matting model -> uniform border -> temporal
    background model (still camera only) and otherwise fails with ``needs_prompt``."""
    frames = decoded.frames
    h, w = frames[0].shape[:2]
    prompt = _prompt(cfg)
    if prompt is not None:
        prompt_mod.check_prompt(prompt, w, h, len(frames))
    method, reason = cfg.mask, f"preprocess.mask={cfg.mask}"
    details: dict = {}
    if method == "auto":
        if decoded.has_alpha:
            method, reason = "alpha", "the input carries an alpha channel"
        elif prompt is not None:
            method, reason = "prompt", "a box/point prompt was given"
        elif cfg.matting_model_path:
            method, reason = "matting", "a matting model is configured"
        else:
            noise, frac = border_uniformity(frames, cfg.bg_threshold)
            details.update(border_noise=round(noise, 4), border_uniform_frac=round(frac, 4))
            if noise <= UNIFORM_NOISE_MAX and frac >= UNIFORM_FRAC_MIN:
                method = "background"
                reason = (
                    f"the frame border is one colour ({frac:.0%} of border pixels within "
                    f"bg_threshold, noise {noise:.3f})"
                )
            else:
                motion = bgmodel.camera_motion(frames)
                details["camera_motion_px"] = round(float(motion.median_px), 3)
                details["moving_frac"] = round(float(motion.moving_frac), 3)
                if len(frames) >= 3 and bgmodel.clearly_still(motion, cfg.still_px):
                    method = "temporal"
                    reason = (
                        f"the border is not uniform ({frac:.0%} near one colour) and the camera "
                        f"is still (median flow {motion.median_px:.2f} px < {cfg.still_px}, "
                        f"{motion.moving_frac:.0%} of the pixels move)"
                    )
                else:
                    if len(frames) < 3:
                        why = "too few frames for a background model"
                    elif motion.median_px >= cfg.still_px:
                        why = (
                            f"the camera moves (median flow {motion.median_px:.2f} px between "
                            f"sampled frames, still below {cfg.still_px})"
                        )
                    else:
                        why = (
                            f"{motion.moving_frac:.0%} of the pixels move between sampled frames "
                            f"(a background model needs most of the frame still, < "
                            f"{bgmodel.MAX_MOVING_FRAC:.0%})"
                        )
                    raise NeedsPrompt(
                        f"cannot find the object on its own: the background is not uniform "
                        f"and {why}. Give a box around the object on the first sampled frame: "
                        "--set preprocess.box=x0,y0,x1,y1 (source pixels), the job option "
                        "'box', or draw it in the dashboard"
                    )
    match method:
        case "alpha":
            if not decoded.has_alpha:
                raise NoForeground("preprocess.mask is 'alpha' but the input has no alpha channel")
            alphas = [masks_mod.alpha_mask(f) for f in frames]
            return MaskChoice(alphas, "alpha", reason, None, details)
        case "prompt":
            if prompt is None:
                raise NeedsPrompt(
                    "preprocess.mask is 'prompt' but no prompt was given: "
                    "--set preprocess.box=x0,y0,x1,y1"
                )
            res = prompt_mod.propagate_prompt(
                frames,
                prompt,
                motion=True if cfg.prompt_motion else None,  # off = where it holds
                background=cfg.prompt_background,
                still_px=cfg.still_px,
                progress=progress,
            )
            details.update(
                prompt_held=res.held,
                prompt_frame=prompt.frame,
                prompt_evidence=res.evidence,
                prompt_motion_seeds=res.motion_seeds,
            )
            return MaskChoice(res.alphas, "prompt", reason, None, details)
        case "matting":
            if not cfg.matting_model_path:
                raise MattingUnavailable(
                    "preprocess.mask is 'matting' but preprocess.matting_model_path is not set"
                )
            model = masks_mod.MattingModel(cfg.matting_model_path)
            details["matting_model"] = Path(cfg.matting_model_path).name
            return MaskChoice(model.predict(frames), "matting", reason, None, details)
        case "temporal":
            if len(frames) < 3:
                raise NoForeground("the temporal background model needs at least 3 frames")
            alphas = bgmodel.background_model_masks(frames, grabcut=True)
            return MaskChoice(alphas, "temporal", reason, None, details)
        case _:
            choice = _uniform(decoded, cfg, reason)
            choice.details.update(details)
            return choice


def _bbox(m: np.ndarray) -> tuple[int, int, int, int]:
    ys, xs = np.nonzero(m)
    return int(xs.min()), int(ys.min()), int(xs.max()) + 1, int(ys.max()) + 1


def preprocess_frames(
    decoded: DecodedFrames,
    cfg: PreprocessConfig,
    source_name: str,
    ctx: StageContext | None,
    progress=None,
) -> PreprocessResult:
    """Masks, union crop, square pad, resize, composite. Pure apart from logging."""
    choice = compute_masks(decoded, cfg, progress)
    alphas, method, bg = choice.alphas, choice.method, choice.background_rgb
    h, w = alphas[0].shape
    union = np.zeros((h, w), bool)
    for a in alphas:
        union |= a > 0.5
    frac = union.mean()
    if frac < MIN_FOREGROUND_FRAC:
        raise NoForeground(
            f"no foreground found in {source_name!r} (mask method {method!r}: "
            f"{choice.reason}); give a box around the object (--set preprocess.box=x0,y0,x1,y1) "
            "or an input with alpha"
        )
    if method != "alpha" and frac > MAX_FOREGROUND_FRAC:
        raise NoForeground(
            f"could not separate the object from the background in {source_name!r}: the mask "
            f"covers {frac:.0%} of the frame (mask method {method!r}: {choice.reason}); give a "
            "box around the object: --set preprocess.box=x0,y0,x1,y1"
        )
    warnings = []
    if not (alphas[0] > 0.5).any():
        raise NoForeground(f"the reference (first sampled) frame of {source_name!r} is empty")
    empty = [i for i, a in enumerate(alphas) if not (a > 0.5).any()]
    if empty:
        warnings.append(f"no foreground in sampled frames {empty}")
    touches = bool(union[0].any() or union[-1].any() or union[:, 0].any() or union[:, -1].any())
    if touches:
        warnings.append(
            "the object touches the frame border; parts of it may be cut off in the result"
        )
    for msg in warnings:
        log.warning("%s: %s", source_name, msg)
        if ctx is not None:
            ctx.sink.log(ctx.stage, f"warning: {msg}")

    box = square_crop(_bbox(union), crop_ratio(cfg.object_radius))
    R = cfg.resolution
    rgbs, ms = [], []
    unmix = bg if method in ("background", "grabcut") else None
    for img, a in zip(decoded.frames, alphas):
        rgb, m = crop_resize(premultiply(_to_float(img), a, unmix), a, box, R)
        rgbs.append(rgb)
        ms.append(m)
    idx = [int(i) for i in decoded.indices]
    if len(idx) > 1 and idx[-1] > idx[0]:
        fps = decoded.fps * (len(idx) - 1) / (idx[-1] - idx[0])
    else:
        fps = decoded.fps
    frames = VideoFrames(np.stack(rgbs), np.stack(ms), float(fps))
    record = CropRecord(
        source_name=source_name,
        kind=decoded.kind,
        decoder=decoded.decoder,
        source_width=int(w),
        source_height=int(h),
        n_source_frames=int(decoded.n_source_frames),
        source_fps=float(decoded.fps),
        fps=float(fps),
        frame_indices=idx,
        crop_x0=box[0],
        crop_y0=box[1],
        crop_side=box[2],
        scale=R / box[2],
        resolution=R,
        mask_method=method,
        mask_reason=choice.reason,
        mask_details=choice.details,
        background_rgb=bg,
        touches_border=touches,
        object_radius=cfg.object_radius,
        warnings=warnings,
    )
    prompted = method == "prompt"
    preview = mask_preview(
        decoded.frames,
        alphas,
        box=cfg.box if prompted else None,
        box_frame=cfg.prompt_frame,
        fg_points=cfg.fg_points if prompted else (),
        bg_points=cfg.bg_points if prompted else (),
    )
    return PreprocessResult(frames, record, preview)


def run(config: PipelineConfig, ctx: StageContext, inputs: Inputs) -> PreprocessResult:
    cfg = config.preprocess
    limits = DecodeLimits(
        max_input_frames=cfg.max_input_frames,
        max_seconds=cfg.max_seconds,
        max_side=cfg.max_side,
        max_file_mb=cfg.max_file_mb,
        folder_fps=cfg.folder_fps,
    )
    ctx.report(0, 3, {})
    decoded = read_frames(inputs.input_path, cfg.n_frames, limits)
    ctx.log(
        f"decoded {len(decoded.frames)} of {decoded.n_source_frames} frames "
        f"({decoded.kind}, {decoded.decoder}, {decoded.frames[0].shape[1]}x"
        f"{decoded.frames[0].shape[0]}, {decoded.fps:.3g} fps)"
    )
    if ctx.should_stop():
        raise StageInterrupted(ctx.stage, 0)
    ctx.report(1, 3, {})
    result = preprocess_frames(
        decoded,
        cfg,
        Path(inputs.input_path).name,
        ctx,
        progress=lambda done, n: ctx.log(f"prompt masks: {done}/{n} frames"),
    )
    rec = result.record
    ctx.log(f"masks: {rec.mask_method} ({rec.mask_reason})", logging.INFO)
    if ctx.should_stop():
        raise StageInterrupted(ctx.stage, 0)
    ctx.report(2, 3, {})
    save_preprocess(result, ctx.stage_dir)
    ctx.report(3, 3, {}, force=True)
    return result


def load(stage_dir: Path) -> PreprocessResult:
    return load_preprocess(stage_dir)
