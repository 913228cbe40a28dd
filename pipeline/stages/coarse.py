"""Stage 2, coarse: a watertight, outward-oriented, coloured mesh of the reference frame.

``inflate`` (default, no model weights): the reference mask is inflated into a closed
volume (``pipeline.geometry.inflate``); vertex colours come from the reference frame at
each vertex's projection, which for vertices hidden behind the front surface is the colour
of the front point on the same ray (a mirrored fill). ``provided``: a user mesh file
(OBJ/PLY/GLB) loaded with trimesh, normalised into the radius-``object_radius`` sphere,
oriented outwards and decimated to ``target_faces``; its own vertex colours are kept, else
they are projected from the reference frame the same way. ``gaussians``: the paper's route,
free 3D Gaussians fitted to the reference view (plus SDS when a guidance model is given)
and meshed by screened Poisson reconstruction (``pipeline.stages.coarse_gaussians``).
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.config import PipelineConfig
from pipeline.conventions.cameras import OrbitCamera
from pipeline.geometry import remesh
from pipeline.geometry.inflate import InflateError, inflate_silhouette
from pipeline.geometry.projection import mask_iou, mesh_silhouette, sample_vertex_colors
from pipeline.stages import coarse_gaussians
from pipeline.stages.artifacts import CoarseResult, PreprocessResult, load_coarse, save_coarse
from pipeline.stages.context import StageContext, StageInterrupted
from pipeline.stages.errors import BadMeshFile, CoarseMeshFailed, GuidanceUnavailable
from pipeline.stages.refine import resolve_device
from pipeline.stages.sds import ViewsSds, load_sds
from pipeline.structures import TriMesh

log = logging.getLogger(__name__)

MESH_EXTS = (".obj", ".ply", ".glb", ".gltf", ".stl", ".off")


@dataclass(frozen=True)
class Inputs:
    preprocess: PreprocessResult


def load_mesh_file(path: str | Path) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """(verts, faces, vertex colours in [0, 1] or None) of a mesh file; scenes (GLB) are
    flattened with their transforms. Vertices of the file are kept in order, then merged
    where they coincide (split UV seams would otherwise leave the mesh open)."""
    import trimesh

    p = Path(path).expanduser()
    if not p.is_file():
        raise BadMeshFile(f"coarse.mesh_path {str(p)!r} is not a file")
    if p.suffix.lower() not in MESH_EXTS:
        raise BadMeshFile(f"coarse.mesh_path must be one of {', '.join(MESH_EXTS)}, got {p.name}")
    try:
        loaded = trimesh.load(str(p), process=False, force="mesh")
    except Exception as exc:  # noqa: BLE001 - trimesh raises many kinds
        raise BadMeshFile(f"cannot read mesh {p.name}: {exc}") from exc
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0:
        raise BadMeshFile(f"mesh {p.name} holds no triangles")
    colors = None
    visual: Any = loaded.visual
    try:
        if visual.kind == "texture":
            visual = visual.to_color()
        if visual.kind == "vertex":
            vc = np.asarray(visual.vertex_colors, dtype=np.float64)[:, :3] / 255.0
            if len(vc) == len(loaded.vertices):
                colors = vc
    except Exception as exc:  # noqa: BLE001 - colours are optional
        log.debug("ignoring the colours of %s: %s", p.name, exc)
    tm = trimesh.Trimesh(
        np.asarray(loaded.vertices, np.float64),
        np.asarray(loaded.faces, np.int64),
        vertex_colors=None if colors is None else (colors * 255).astype(np.uint8),
        process=False,
    )
    tm.merge_vertices()
    tm.update_faces(tm.nondegenerate_faces())
    tm.remove_unreferenced_vertices()
    if len(tm.faces) == 0:
        raise BadMeshFile(f"mesh {p.name} has only degenerate triangles")
    out_colors = None
    if colors is not None:
        merged: Any = tm.visual
        out_colors = np.asarray(merged.vertex_colors, np.float64)[:, :3] / 255.0
    return np.asarray(tm.vertices, np.float64), np.asarray(tm.faces, np.int64), out_colors


def normalise_to_sphere(verts: np.ndarray, radius: float = 0.5) -> np.ndarray:
    """Centre the bounding box at the origin and scale the farthest vertex to ``radius``."""
    v = np.asarray(verts, np.float64)
    c = 0.5 * (v.min(0) + v.max(0))
    r = float(np.linalg.norm(v - c, axis=1).max())
    if not r > 0:
        raise BadMeshFile("mesh has zero extent")
    return (v - c) * (radius / r)


def provided_mesh(
    path: str | Path,
    camera: OrbitCamera,
    image: np.ndarray,
    mask: np.ndarray,
    *,
    radius: float,
    target_faces: int,
    decimation: remesh.DecimationMethod = "shortest_edge",
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    v, f, colors = load_mesh_file(path)
    v = normalise_to_sphere(v, radius)
    f = remesh.orient_outward(v, f)
    if len(f) > target_faces:
        v, f = remesh.decimate(v, f, target_faces, decimation)
        f = remesh.orient_outward(v, f)
        colors = None  # decimation drops the vertex correspondence
    if colors is None:
        colors = sample_vertex_colors(v, camera, image, mask)
    return v, f, colors


def run(
    config: PipelineConfig,
    ctx: StageContext,
    inputs: Inputs,
    *,
    novel_view_loss: coarse_gaussians.NovelViewLoss | None = None,
) -> CoarseResult:
    """The coarse mesh; ``novel_view_loss`` (an SDS term) joins ``method=gaussians``'s
    training when given."""
    cfg = config.coarse
    pre = inputs.preprocess
    cam = pre.camera
    rgb0 = pre.frames.rgb[0]
    mask0 = pre.frames.masks[0]
    if cfg.method == "gaussians" and cfg.guidance != "none" and novel_view_loss is None:
        novel_view_loss = _reference_sds(config, ctx, rgb0, cam)
    t0 = time.perf_counter()
    ctx.report(0, 1, {})
    match cfg.method:
        case "inflate":
            try:
                res = inflate_silhouette(
                    mask0,
                    cam,
                    grid=cfg.grid,
                    inflation=cfg.inflation,
                    smooth_iters=cfg.smooth_iters,
                    target_faces=cfg.target_faces,
                    decimation=cfg.decimation,
                )
            except InflateError as exc:
                raise CoarseMeshFailed(f"cannot inflate the reference silhouette: {exc}") from exc
            v, f = res.verts, res.faces
            colors = sample_vertex_colors(v, cam, rgb0, mask0)
            info = res.info
        case "provided":
            if not cfg.mesh_path:
                raise BadMeshFile("coarse.method is 'provided' but coarse.mesh_path is not set")
            v, f, colors = provided_mesh(
                cfg.mesh_path,
                cam,
                rgb0,
                mask0,
                radius=pre.record.object_radius,
                target_faces=cfg.target_faces,
                decimation=cfg.decimation,
            )
            info = {"source": str(cfg.mesh_path)}
        case "gaussians":
            v, f, colors, info = coarse_gaussians.gaussian_mesh(config, ctx, pre, novel_view_loss)
    if ctx.should_stop():
        raise StageInterrupted(ctx.stage, 0)
    sil = mesh_silhouette(v, f, cam)
    metrics: dict[str, Any] = {
        "method": cfg.method,
        "verts": int(len(v)),
        "faces": int(len(f)),
        "watertight": bool(remesh.is_watertight(f)),
        "volume": remesh.signed_volume(v, f),
        "silhouette_iou": mask_iou(sil, mask0 > 0.5),
        "seconds": time.perf_counter() - t0,
        "info": info,
    }
    ctx.log(
        f"coarse mesh: {len(v)} verts, {len(f)} faces, watertight={metrics['watertight']}, "
        f"silhouette IoU {metrics['silhouette_iou']:.3f}"
    )
    mesh = TriMesh(
        torch.from_numpy(v.astype(np.float32)),
        torch.from_numpy(f.astype(np.int64)),
        torch.from_numpy(colors.astype(np.float32)),
    )
    result = CoarseResult(mesh, metrics)
    save_coarse(result, ctx.stage_dir)
    ctx.report(1, 1, {"silhouette_iou": metrics["silhouette_iou"]}, force=True)
    return result


def load(stage_dir: Path) -> CoarseResult:
    return load_coarse(stage_dir)


def _reference_sds(
    config: PipelineConfig, ctx: StageContext, rgb0: np.ndarray, cam: OrbitCamera
) -> coarse_gaussians.NovelViewLoss:
    """The SDS hook of ``coarse.guidance``: the guidance model (GuidanceUnavailable when it
    cannot be loaded), conditioned on the reference frame."""
    term = load_sds(config, "coarse", resolve_device(config.device))
    if term is None:  # guidance == "none" is handled by the caller
        raise GuidanceUnavailable("coarse.guidance is 'none'")
    ctx.log(term.describe())
    return ViewsSds(term, term.condition(rgb0[None], cam))
