"""Typed stage artifacts and their files: what preprocess, coarse and refine leave behind.

Each ``save_*`` writes into a stage folder and each ``load_*`` reads it back into the same
dataclass, so later stages (and the worker) get typed values, never file paths. Files:

- preprocess: ``frames.npz`` (rgb uint8 [T, H, W, 3] on white, masks uint8 [T, H, W], times,
  fps), ``record.json`` (:class:`CropRecord`), ``frames/frame_%04d.png`` (RGBA, for people).
- coarse: ``mesh.npz`` (verts, faces, vert_colors), ``mesh.ply``, ``metrics.json``.
- refine: ``mesh.npz``, ``mesh.ply``, ``surface_gaussians.npz``, ``reference.png``,
  ``metrics.json``.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from pipeline.conventions import reference_camera
from pipeline.conventions.cameras import OrbitCamera
from pipeline.stages.context import atomic_write_bytes
from pipeline.structures import SurfaceGaussians, TriMesh, VideoFrames


@dataclass(frozen=True)
class CropRecord:
    """How working-resolution pixels map back to the source video.

    A working pixel (u, v) (pixel-centre convention) comes from source pixel
    ``(crop_x0 + u / scale, crop_y0 + v / scale)`` of source frame ``frame_indices[i]``.
    """

    source_name: str
    kind: str
    decoder: str
    source_width: int
    source_height: int
    n_source_frames: int
    source_fps: float
    fps: float  # frame rate of the sampled frames
    frame_indices: list[int]
    crop_x0: int
    crop_y0: int
    crop_side: int
    scale: float  # working pixels per source pixel
    resolution: int
    mask_method: str
    background_rgb: list[float] | None = None
    touches_border: bool = False
    object_radius: float = 0.5
    warnings: list[str] = field(default_factory=list)
    mask_reason: str = ""  # why mask_method was chosen (auto) or "preprocess.mask=..."
    mask_details: dict = field(default_factory=dict)  # measurements behind the choice

    def to_source(self, uv: np.ndarray) -> np.ndarray:
        """Working-resolution pixel coordinates [..., 2] -> source pixel coordinates."""
        uv = np.asarray(uv, dtype=np.float64)
        return uv / self.scale + np.array([self.crop_x0, self.crop_y0], dtype=np.float64)

    def to_working(self, xy: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy, dtype=np.float64)
        return (xy - np.array([self.crop_x0, self.crop_y0], dtype=np.float64)) * self.scale


MASK_PREVIEW_NAME = "mask_preview.png"


@dataclass(frozen=True)
class PreprocessResult:
    frames: VideoFrames
    record: CropRecord
    preview: np.ndarray | None = None  # float32 [H, W, 3] mask preview; not reloaded

    @property
    def camera(self) -> OrbitCamera:
        """The reference camera at the working resolution."""
        return reference_camera(self.record.resolution)


@dataclass(frozen=True)
class CoarseResult:
    mesh: TriMesh  # world frame, outward CCW faces, vertex colours in [0, 1]
    metrics: dict[str, Any]


@dataclass(frozen=True)
class RefineResult:
    mesh: TriMesh  # refined vertices; vertex colours baked from the Gaussians
    gaussians: SurfaceGaussians
    metrics: dict[str, Any]


def write_json(path: Path, obj: Any) -> None:
    atomic_write_bytes((json.dumps(obj, indent=2, sort_keys=True) + "\n").encode(), Path(path))


def _save_npz(path: Path, **arrays: Any) -> None:
    import io

    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(buf.getvalue(), Path(path))


def to_uint8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.round(np.asarray(x, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)


def write_png(path: Path, img: np.ndarray) -> None:
    """Write a float [0, 1] or uint8 RGB/RGBA/gray image."""
    import cv2

    a = img if img.dtype == np.uint8 else to_uint8(img)
    if a.ndim == 3 and a.shape[2] == 3:
        a = a[..., ::-1]
    elif a.ndim == 3 and a.shape[2] == 4:
        a = a[..., [2, 1, 0, 3]]
    ok, data = cv2.imencode(".png", np.ascontiguousarray(a))
    if not ok:
        raise OSError(f"could not encode {path}")
    atomic_write_bytes(data.tobytes(), Path(path))


# -- preprocess ---------------------------------------------------------------------------
def save_preprocess(result: PreprocessResult, stage_dir: Path) -> None:
    stage_dir = Path(stage_dir)
    f = result.frames
    _save_npz(
        stage_dir / "frames.npz",
        rgb=to_uint8(f.rgb),
        masks=to_uint8(f.masks),
        times=np.asarray(f.times, np.float32),
        fps=np.float64(f.fps),
    )
    write_json(stage_dir / "record.json", asdict(result.record))
    if result.preview is not None:
        write_png(stage_dir / MASK_PREVIEW_NAME, result.preview)
    png_dir = stage_dir / "frames"
    png_dir.mkdir(exist_ok=True)
    for i in range(f.n_frames):
        write_png(png_dir / f"frame_{i:04d}.png", np.dstack([f.rgb[i], f.masks[i]]))


def load_preprocess(stage_dir: Path) -> PreprocessResult:
    stage_dir = Path(stage_dir)
    with np.load(stage_dir / "frames.npz") as z:
        frames = VideoFrames(
            rgb=z["rgb"].astype(np.float32) / 255.0,
            masks=z["masks"].astype(np.float32) / 255.0,
            fps=float(z["fps"]),
            times=z["times"].astype(np.float32),
        )
    record = CropRecord(**json.loads((stage_dir / "record.json").read_text()))
    return PreprocessResult(frames, record)


# -- meshes -------------------------------------------------------------------------------
def save_mesh(mesh: TriMesh, stage_dir: Path, stem: str = "mesh") -> None:
    import trimesh

    v = mesh.verts.detach().cpu().numpy().astype(np.float32)
    f = mesh.faces.detach().cpu().numpy().astype(np.int64)
    arrays = {"verts": v, "faces": f}
    colors = None
    if mesh.vert_colors is not None:
        colors = mesh.vert_colors.detach().cpu().numpy().astype(np.float32)
        arrays["vert_colors"] = colors
    _save_npz(Path(stage_dir) / f"{stem}.npz", **arrays)
    tm = trimesh.Trimesh(
        v, f, vertex_colors=None if colors is None else to_uint8(colors), process=False
    )
    data = tm.export(file_type="ply")
    if not isinstance(data, bytes):
        raise TypeError(f"trimesh returned {type(data).__name__} for a PLY export")
    atomic_write_bytes(data, Path(stage_dir) / f"{stem}.ply")


def load_mesh(stage_dir: Path, stem: str = "mesh") -> TriMesh:
    with np.load(Path(stage_dir) / f"{stem}.npz") as z:
        colors = torch.from_numpy(z["vert_colors"]) if "vert_colors" in z else None
        return TriMesh(torch.from_numpy(z["verts"]), torch.from_numpy(z["faces"]), colors)


def surface_gaussians_arrays(sg: SurfaceGaussians, prefix: str = "") -> dict[str, np.ndarray]:
    """The arrays a ``SurfaceGaussians`` is stored as (keys ``prefix + field``)."""
    f32 = {
        k: getattr(sg, k).detach().cpu().numpy().astype(np.float32)
        for k in ("barycentrics", "inplane_angle", "log_scales", "opacity_logit", "colors")
    }
    return {
        f"{prefix}face_index": sg.face_index.detach().cpu().numpy().astype(np.int64),
        **{f"{prefix}{k}": v for k, v in f32.items()},
        f"{prefix}thickness": np.asarray(sg.thickness, np.float64),
    }


def surface_gaussians_from_arrays(a: Any, prefix: str = "") -> SurfaceGaussians:
    """The inverse of ``surface_gaussians_arrays`` (``a``: a mapping or an open npz)."""
    return SurfaceGaussians(
        face_index=torch.from_numpy(a[f"{prefix}face_index"]),
        barycentrics=torch.from_numpy(a[f"{prefix}barycentrics"]),
        inplane_angle=torch.from_numpy(a[f"{prefix}inplane_angle"]),
        log_scales=torch.from_numpy(a[f"{prefix}log_scales"]),
        opacity_logit=torch.from_numpy(a[f"{prefix}opacity_logit"]),
        colors=torch.from_numpy(a[f"{prefix}colors"]),
        thickness=float(a[f"{prefix}thickness"]),
    )


def save_surface_gaussians(sg: SurfaceGaussians, path: Path) -> None:
    _save_npz(Path(path), **surface_gaussians_arrays(sg))


def load_surface_gaussians(path: Path) -> SurfaceGaussians:
    with np.load(Path(path)) as z:
        return surface_gaussians_from_arrays(z)


def save_coarse(result: CoarseResult, stage_dir: Path) -> None:
    save_mesh(result.mesh, stage_dir)
    write_json(Path(stage_dir) / "metrics.json", result.metrics)


def load_coarse(stage_dir: Path) -> CoarseResult:
    metrics = json.loads((Path(stage_dir) / "metrics.json").read_text())
    return CoarseResult(load_mesh(stage_dir), metrics)


def save_refine(result: RefineResult, stage_dir: Path) -> None:
    save_mesh(result.mesh, stage_dir)
    save_surface_gaussians(result.gaussians, Path(stage_dir) / "surface_gaussians.npz")
    write_json(Path(stage_dir) / "metrics.json", result.metrics)


def load_refine(stage_dir: Path) -> RefineResult:
    stage_dir = Path(stage_dir)
    metrics = json.loads((stage_dir / "metrics.json").read_text())
    gaussians = load_surface_gaussians(stage_dir / "surface_gaussians.npz")
    return RefineResult(load_mesh(stage_dir), gaussians, metrics)
