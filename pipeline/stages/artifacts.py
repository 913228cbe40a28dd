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

from pipeline import fileio
from pipeline.conventions import crop_camera, reference_camera
from pipeline.conventions.cameras import OrbitCamera, PinholeCamera
from pipeline.stages.errors import DynamicStageError
from pipeline.structures import Gaussians, SurfaceGaussians, TriMesh, VideoFrames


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

    def input_camera(self) -> PinholeCamera:
        """The input video's camera in the pipeline's world: the reference pose with the
        intrinsics that put the working frame back where it was cut from the source frame
        (``source_width`` x ``source_height`` pixels; :func:`~pipeline.conventions.crop_camera`).
        """
        return crop_camera(
            reference_camera(self.resolution),
            self.crop_x0,
            self.crop_y0,
            self.scale,
            self.source_width,
            self.source_height,
        )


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
    fileio.atomic_write_text(path, json.dumps(obj, indent=2, sort_keys=True) + "\n")


def save_npz(path: Path, compressed: bool = True, **arrays: Any) -> None:
    """``arrays`` as one ``.npz`` at ``path``, written atomically (``pipeline.fileio``)."""
    import io

    buf = io.BytesIO()
    (np.savez_compressed if compressed else np.savez)(buf, **arrays)
    fileio.atomic_write_bytes(path, buf.getvalue())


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
    fileio.atomic_write_bytes(path, data.tobytes())


# -- preprocess ---------------------------------------------------------------------------
def save_preprocess(result: PreprocessResult, stage_dir: Path) -> None:
    stage_dir = Path(stage_dir)
    f = result.frames
    save_npz(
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
    save_npz(Path(stage_dir) / f"{stem}.npz", **arrays)
    tm = trimesh.Trimesh(
        v, f, vertex_colors=None if colors is None else to_uint8(colors), process=False
    )
    data = tm.export(file_type="ply")
    if not isinstance(data, bytes):
        raise TypeError(f"trimesh returned {type(data).__name__} for a PLY export")
    fileio.atomic_write_bytes(Path(stage_dir) / f"{stem}.ply", data)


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
    save_npz(Path(path), **surface_gaussians_arrays(sg))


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


# -- dynamic ------------------------------------------------------------------------------
DYNAMIC_RESULT_NAME = "result.npz"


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


def save_dynamic(result: DynamicResult, stage_dir: Path) -> None:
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
    save_npz(Path(stage_dir) / DYNAMIC_RESULT_NAME, compressed=False, **arrays)
    write_json(Path(stage_dir) / "metrics.json", result.metrics)


def load_dynamic(stage_dir: Path) -> DynamicResult:
    """Read ``result.npz`` (+ ``metrics.json``) of a finished dynamic stage."""
    stage_dir = Path(stage_dir)
    path = stage_dir / DYNAMIC_RESULT_NAME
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
