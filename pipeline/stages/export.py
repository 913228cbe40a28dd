"""Stage 5, export: the result files users open anywhere (docs/results.md).

From the dynamic stage's per-frame vertices and Gaussians (and the refined appearance) it
builds one :class:`~pipeline.export.AnimatedResult` and writes, into ``<job>/export/``:

- ``result.usdc``: the animated mesh + Gaussian splats + face binding + provenance, streamed
  frame by frame and validated (UsdValidation + our checks); a failed check fails the stage.
- ``result_thumbnail.png`` + ``result.usdz`` (``export.usdz``): the usdc packaged with its
  poster as thumbnail; beside it ``result_arkit.usdz``, the ARKit-safe package (mesh,
  material, animation, input camera; no splat prim) for Apple Quick Look.
- ``result_splats.ply`` / ``result_splats.spz``: frame 0's Gaussians as a 3DGS PLY and
  as SPZ, for splat viewers (every frame: ``dm4d export --format splat-ply|spz``).
- ``result.glb`` (``export.glb``): the mesh animation as morph targets with vertex colours.
- ``frames/frame_%04d.obj|ply`` (``export.mesh_sequence``).
- ``preview.mp4`` (``export.preview``): H.264; first the reference view rendered from the
  result beside the input frames (T frames), then a turntable of the animated result
  (``export.turntable_frames`` frames at ``export.turntable_elevation``).
- ``poster.png``: frame 0 from azimuth 30°, the turntable elevation.
- ``metrics.json``: counts, file sizes, timings, validation findings, the reference-view
  PSNR of the preview renders against the input, and the earlier stages' metrics.

The stored binding is the pipeline's own (``pipeline.geometry.binding``): local rotations
are relative to the rest-pose face frame (columns normal, e1, e2), local scales
``(thickness, s1, s2)``. Colours: mesh ``vert_colors`` are the refine stage's (baked from the
Gaussians), Gaussian SH0 = (rgb - 0.5) / 0.28209479.

Export has no useful mid-stage state (every file is written under a partial name and renamed
when complete), so an interrupted export starts again from the beginning.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from pipeline.config import STAGES, ExportConfig, PipelineConfig
from pipeline.conventions.cameras import (
    DEFAULT_DISTANCE,
    DEFAULT_FOV_Y_DEG,
    OrbitCamera,
    PinholeCamera,
)
from pipeline.export import (
    AnimatedResult,
    ExportError,
    FrameStream,
    ResultFrame,
    camera_summary,
    frame_gaussians,
    png_bytes,
    rgb_to_sh0,
    surface_binding,
    to_uint8,
    write_glb,
    write_mesh_sequence,
    write_mp4,
    write_png,
    write_splat_ply,
    write_splat_spz,
    write_usd,
    write_usdz,
    write_usdz_arkit,
)
from pipeline.geometry.binding import bake_vertex_colors
from pipeline.losses.image import psnr
from pipeline.render import render
from pipeline.stages.artifacts import PreprocessResult, RefineResult, write_json
from pipeline.stages.context import StageContext, StageInterrupted
from pipeline.stages.errors import PipelineError

if TYPE_CHECKING:
    from pipeline.stages.dynamic import DynamicResult

log = logging.getLogger(__name__)

USDC_NAME = "result.usdc"
USDZ_NAME = "result.usdz"
ARKIT_USDZ_NAME = "result_arkit.usdz"
SPLAT_PLY_NAME = "result_splats.ply"
SPLAT_SPZ_NAME = "result_splats.spz"
GLB_NAME = "result.glb"
PREVIEW_NAME = "preview.mp4"
POSTER_NAME = "poster.png"
METRICS_NAME = "metrics.json"
FRAMES_DIR = "frames"
POSTER_AZIMUTH = 30.0
PREVIEW_GAP = 4  # white pixels between the render and the input frame in preview.mp4
WHITE = (1.0, 1.0, 1.0)


class ExportFailed(PipelineError):
    """A result file could not be written or failed its checks (USD validation, ...)."""

    code = "export_failed"


@dataclass(frozen=True)
class Inputs:
    input_path: Path
    preprocess: PreprocessResult
    refine: RefineResult
    dynamic: DynamicResult


@dataclass(frozen=True)
class ExportResult:
    """The files of a finished export (paths inside the stage folder) and its metrics."""

    stage_dir: Path
    usdc: Path
    usdz: Path | None
    glb: Path | None
    preview: Path | None
    poster: Path
    mesh_sequence: tuple[Path, ...]
    metrics: dict[str, Any] = field(default_factory=dict)


# -- building the result ------------------------------------------------------------------
def _np(x: Any) -> np.ndarray:
    return x.detach().cpu().numpy() if isinstance(x, torch.Tensor) else np.asarray(x)


def provenance(config: PipelineConfig, ctx: StageContext, input_path: Path) -> dict[str, Any]:
    """Job id (the job folder's name), code version, the whole configuration, the input's
    name and sha256, and each stage's configuration hash."""
    hashes = ctx.fingerprint.get("input_hashes", {}) if ctx.fingerprint else {}
    digest = hashes.get("input")
    if digest is None and Path(input_path).is_file():
        h = hashlib.sha256()
        with open(input_path, "rb") as fh:
            while block := fh.read(1 << 20):
                h.update(block)
        digest = h.hexdigest()
    code = ctx.fingerprint.get("code_version") if ctx.fingerprint else None
    if code is None:
        try:
            code = version("dm4d")
        except PackageNotFoundError:
            code = "0+unknown"
    return {
        "generator": "dm4d",
        "job_id": ctx.stage_dir.parent.name,
        "code_version": code,
        "config": config.model_dump(mode="json"),
        "stage_config_hashes": {s: config.stage_hash(s) for s in STAGES},
        "input": {"name": Path(input_path).name, "sha256": digest},
    }


def build_result(
    dyn: DynamicResult, prov: dict[str, Any], input_camera: PinholeCamera | None = None
) -> AnimatedResult:
    """The in-memory result of the dynamic stage's output, Gaussians sorted by face;
    ``input_camera`` is the input video's camera (``CropRecord.input_camera()``)."""
    mesh, sg = dyn.rest_mesh, dyn.gaussians
    faces = _np(mesh.faces).astype(np.int64)
    V = int(mesh.verts.shape[0])
    if mesh.vert_colors is not None:
        colors = _np(mesh.vert_colors)[:, :3].astype(np.float32)
    else:
        colors = bake_vertex_colors(V, mesh.faces, sg).clamp(0, 1).numpy()
    local_q, local_s = surface_binding(sg)
    q = np.asarray(dyn.gs_quats_wxyz, dtype=np.float64)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    gs_colors = np.asarray(dyn.gs_colors, dtype=np.float32)[:, :3]
    try:
        return AnimatedResult.sorted(
            faces=faces,
            verts=np.asarray(dyn.verts, dtype=np.float32),
            vert_colors=np.clip(colors, 0.0, 1.0),
            gs_face_index=_np(sg.face_index).astype(np.int64),
            gs_barycentrics=_np(sg.barycentrics).astype(np.float32),
            gs_local_quat_wxyz=local_q,
            gs_local_scales=local_s,
            gs_positions=np.asarray(dyn.gs_means, dtype=np.float32),
            gs_quats_wxyz=q.astype(np.float32),
            gs_scales=np.asarray(dyn.gs_scales, dtype=np.float32),
            gs_opacities=np.clip(np.asarray(dyn.gs_opacities, dtype=np.float32), 0.0, 1.0),
            gs_sh0=rgb_to_sh0(gs_colors),
            fps=float(dyn.fps),
            provenance=prov,
            input_camera=input_camera,
        )
    except ExportError as exc:
        raise ExportFailed(f"the dynamic stage's output is not a valid result: {exc}") from exc


# -- previews ------------------------------------------------------------------------------
def _camera(azimuth: float, elevation: float, width: int, height: int) -> OrbitCamera:
    return OrbitCamera(
        float(azimuth), float(elevation), DEFAULT_DISTANCE, DEFAULT_FOV_Y_DEG, width, height
    )


def render_frame(
    result: AnimatedResult, t: int, camera: OrbitCamera, backend: str = "auto"
) -> np.ndarray:
    """Frame ``t`` of the result from ``camera`` on white: float32 [H, W, 3] in [0, 1]."""
    g = frame_gaussians(result.static, result.frame(t))
    with torch.no_grad():
        out = render(g, camera, background=WHITE, backend=backend)  # type: ignore[arg-type]
    return out.rgb.clamp(0, 1).cpu().numpy().astype(np.float32)


def _resize(img: np.ndarray, size: int) -> np.ndarray:
    import cv2

    if img.shape[0] == size and img.shape[1] == size:
        return img
    interp = cv2.INTER_AREA if img.shape[0] > size else cv2.INTER_LINEAR
    return cv2.resize(img, (size, size), interpolation=interp)


def turntable_schedule(n_turn: int, n_frames: int) -> list[tuple[float, int]]:
    """``(azimuth, animation frame)`` of each turntable frame: one full turn while the
    animation plays once (frame ``k * T // n``)."""
    return [(360.0 * k / n_turn, min(n_frames - 1, k * n_frames // n_turn)) for k in range(n_turn)]


# -- the stage -----------------------------------------------------------------------------
class _Progress:
    def __init__(self, ctx: StageContext, total: int) -> None:
        self.ctx, self.total, self.step = ctx, total, 0

    def tick(self, **losses: float) -> None:
        self.step += 1
        self.ctx.report(self.step, self.total, losses)
        if self.ctx.should_stop() and self.step < self.total:
            # nothing worth resuming: files are atomic, a new run starts over
            self.ctx.save_checkpoint({"step": 0})
            raise StageInterrupted(self.ctx.stage, self.step)


def run(config: PipelineConfig, ctx: StageContext, inputs: Inputs) -> ExportResult:
    cfg: ExportConfig = config.export
    t_start = time.perf_counter()
    out = ctx.stage_dir
    dyn = inputs.dynamic
    prov = provenance(config, ctx, inputs.input_path)
    result = build_result(dyn, prov, inputs.preprocess.record.input_camera())
    T = result.n_frames
    n_turn = cfg.turntable_frames if cfg.preview else 0
    n_ref = T if cfg.preview else 0
    n_files = 2 + int(cfg.glb) + 2 * int(cfg.usdz) + int(cfg.mesh_sequence != "off")
    total = T + n_ref + n_turn + 1 + n_files
    prog = _Progress(ctx, total)
    seconds: dict[str, float] = {}
    res = cfg.preview_resolution
    _remove_stale(out, cfg)

    # poster (also the usdz thumbnail)
    t0 = time.perf_counter()
    backend = config.dynamic.backend  # the renderer the dynamic stage's renders used
    poster_cam = _camera(POSTER_AZIMUTH, cfg.turntable_elevation, res, res)
    poster_img = render_frame(result, 0, poster_cam, backend)
    poster = write_png(poster_img, out / POSTER_NAME)
    seconds["poster"] = time.perf_counter() - t0
    prog.tick()

    # usdc, streamed
    t0 = time.perf_counter()

    def frames() -> Iterator[ResultFrame]:
        for t in range(T):
            yield result.frame(t)
            prog.tick(frame=float(t))

    try:
        written = write_usd(
            FrameStream(result.static, frames(), T),
            out / USDC_NAME,
            thumbnail=png_bytes(poster_img),
            guide_points=cfg.guide_points,
        )
    except ExportError as exc:
        raise ExportFailed(str(exc)) from exc
    seconds["usdc"] = time.perf_counter() - t0
    ctx.log(f"wrote {USDC_NAME}: {T} frames, {written.size_bytes / 1e6:.1f} MB")

    def timed(key: str, write: Any, *args: Any) -> Path:
        """Write one file: time it, report progress, fail the stage on an ExportError."""
        t0 = time.perf_counter()
        try:
            path = write(*args)
        except ExportError as exc:
            raise ExportFailed(str(exc)) from exc
        seconds[key] = seconds.get(key, 0.0) + time.perf_counter() - t0
        prog.tick()
        return path

    usdz = arkit = None
    if cfg.usdz:
        usdz = timed("usdz", write_usdz, written.path, out / USDZ_NAME)
        arkit = timed("usdz_arkit", write_usdz_arkit, written.path, out / ARKIT_USDZ_NAME)
    frame0 = (result.static, result.frame(0))
    splat_ply = timed("splats", write_splat_ply, *frame0, out / SPLAT_PLY_NAME)
    splat_spz = timed("splats", write_splat_spz, *frame0, out / SPLAT_SPZ_NAME)
    glb = None
    if cfg.glb:
        t0 = time.perf_counter()
        glb = write_glb(result, out / GLB_NAME).path
        seconds["glb"] = time.perf_counter() - t0
        prog.tick()
    seq: list[Path] = []
    if cfg.mesh_sequence != "off":
        t0 = time.perf_counter()
        if (out / FRAMES_DIR).exists():
            shutil.rmtree(out / FRAMES_DIR)
        seq = write_mesh_sequence(result, out / FRAMES_DIR, cfg.mesh_sequence)
        seconds["mesh_sequence"] = time.perf_counter() - t0
        prog.tick()

    preview = None
    ref_psnrs: list[float] = []
    if cfg.preview:
        t0 = time.perf_counter()
        rgb_in = inputs.preprocess.frames.rgb
        ref_cam = _camera(0.0, 0.0, res, res)
        wide = 2 * res + PREVIEW_GAP
        if len(rgb_in) != T:
            log.warning("preprocess has %d frames, the result %d; pairing by index", len(rgb_in), T)

        def preview_frames() -> Iterator[np.ndarray]:
            for t in range(T):
                img = render_frame(result, t, ref_cam, backend)
                src = _resize(np.asarray(rgb_in[min(t, len(rgb_in) - 1)], np.float32), res)
                ref_psnrs.append(psnr(img, src))
                gap = np.ones((res, PREVIEW_GAP, 3), np.float32)
                yield to_uint8(np.concatenate([img, gap, src], axis=1))
                prog.tick(psnr=ref_psnrs[-1])
            for az, t in turntable_schedule(n_turn, T):
                cam = _camera(az, cfg.turntable_elevation, wide, res)
                yield to_uint8(render_frame(result, t, cam, backend))
                prog.tick(azimuth=az)

        preview = write_mp4(preview_frames(), out / PREVIEW_NAME, fps=result.fps, crf=cfg.crf)
        seconds["preview"] = time.perf_counter() - t0

    problems = written.warnings
    files = {
        p.name: p.stat().st_size
        for p in (written.path, written.thumbnail, usdz, arkit, glb, preview, poster)
        if p is not None
    }
    if seq:
        files[FRAMES_DIR] = int(sum(p.stat().st_size for p in seq))
    files.update({p.name: p.stat().st_size for p in (splat_ply, splat_spz)})
    dev = _binding_deviation(result)
    seconds["total"] = time.perf_counter() - t_start
    metrics: dict[str, Any] = {
        "frames": T,
        "fps": result.fps,
        "vertices": result.n_verts,
        "faces": result.n_faces,
        "gaussians": result.n_gaussians,
        "files": files,
        "seconds": {k: round(v, 3) for k, v in seconds.items()},
        "validation": {
            "errors": 0,
            "warnings": [str(p) for p in problems],
        },
        "preview": {
            "frames": n_ref + n_turn if cfg.preview else 0,
            "reference_frames": n_ref,
            "turntable_frames": n_turn,
            "resolution": [res, 2 * res + PREVIEW_GAP] if cfg.preview else None,
            "ref_psnr": [round(x, 3) for x in ref_psnrs],
            "ref_psnr_mean": round(float(np.mean(ref_psnrs)), 3) if ref_psnrs else None,
        },
        "gs_means_binding_max_dev": dev,
        "input_camera": camera_summary(result.input_camera) if result.input_camera else None,
        "stages": {
            "preprocess": {
                "frames": int(inputs.preprocess.frames.n_frames),
                "fps": float(inputs.preprocess.frames.fps),
                "resolution": int(inputs.preprocess.record.resolution),
                "source": inputs.preprocess.record.source_name,
                "warnings": list(inputs.preprocess.record.warnings),
            },
            "refine": _jsonable(inputs.refine.metrics),
            "dynamic": _jsonable(getattr(dyn, "metrics", {})),
        },
    }
    metrics = _jsonable(metrics)
    write_json(out / METRICS_NAME, metrics)
    ctx.log(
        f"exported {T} frames, {result.n_verts} vertices, {result.n_gaussians} Gaussians in "
        f"{seconds['total']:.1f} s ({', '.join(f'{k} {v / 1e6:.2f} MB' for k, v in files.items())})"
    )
    return ExportResult(out, written.path, usdz, glb, preview, poster, tuple(seq), metrics)


def _remove_stale(out: Path, cfg: ExportConfig) -> None:
    """Files of an earlier run with other settings must not pass for this run's output."""
    for name, wanted in (
        (USDZ_NAME, cfg.usdz),
        (ARKIT_USDZ_NAME, cfg.usdz),
        (GLB_NAME, cfg.glb),
        (PREVIEW_NAME, cfg.preview),
    ):
        if not wanted:
            (out / name).unlink(missing_ok=True)
    if cfg.mesh_sequence == "off" and (out / FRAMES_DIR).exists():
        shutil.rmtree(out / FRAMES_DIR)


def _binding_deviation(result: AnimatedResult) -> float:
    """Largest distance between a stored Gaussian centre and its barycentric position on
    the stored mesh over all frames (the USD checks require < 1e-5 (1 + diagonal))."""
    from pipeline.export import binding_positions

    rec = binding_positions(
        result.verts, result.faces, result.gs_face_index, result.gs_barycentrics
    )
    return float(np.abs(rec - result.gs_positions).max()) if rec.size else 0.0


def _jsonable(obj: Any) -> Any:
    """Metrics as plain JSON (non-finite floats become None)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.generic):
        return _jsonable(obj.item())
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, bool | int | float | str) or obj is None:
        return obj
    return str(obj)


def load(stage_dir: Path) -> ExportResult:
    """Read a finished export folder back (paths + metrics); checks the files exist."""
    stage_dir = Path(stage_dir)
    metrics = json.loads((stage_dir / METRICS_NAME).read_text())

    def opt(name: str) -> Path | None:
        p = stage_dir / name
        return p if p.exists() else None

    usdc = stage_dir / USDC_NAME
    if not usdc.is_file():
        raise ExportFailed(f"{usdc} is missing")
    seq = tuple(sorted((stage_dir / FRAMES_DIR).glob("frame_*"))) if opt(FRAMES_DIR) else ()
    return ExportResult(
        stage_dir,
        usdc,
        opt(USDZ_NAME),
        opt(GLB_NAME),
        opt(PREVIEW_NAME),
        stage_dir / POSTER_NAME,
        seq,
        metrics,
    )
