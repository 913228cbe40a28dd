"""Scoring a dynamic result against ground truth (the synthetic scenes of ``dm4d synth``).

The pipeline works in its own normalised world: preprocess crops the video to the union of
the masks and scales it so the object looks like a radius-``object_radius`` sphere in the
reference camera. A scene whose truth lives in another world (the synthetic one) has to be
mapped before meshes or views can be compared. :class:`WorldMap` does that from the crop
record alone.

**The map.** Both worlds are seen from the same reference pose (azimuth 0, distance
D = 3.8). The working image is a crop of the source image, shifted and zoomed
(``CropRecord``: ``crop_x0/y0``, ``scale``). To first order that is the view of a camera
turned about its centre so that the ray through the crop's centre becomes the optical axis
(rotation Q, a few degrees when the object is off-centre), with the object enlarged by
s = scale · f_source / f_working about the point on that axis at depth D. In world axes:

    x_pipeline = s · M x_source + b,   M = R^T Q R,   b = C + (1 − s) P − s M C,

with R, C the camera's rotation and centre and P = R^T (0, 0, D) (= −C). Exact for points
on the crop-centre ray and, for a centred crop, on the plane z = 0; elsewhere the errors are
the crop's keystone (second order in the turn) and the perspective of the rescaled object,
s f x (1 / (D − s z) − 1 / (D − z)) per image axis: ≤ 0.3 px for the synthetic scenes at
256 px (objects ≤ 0.1 deep, s ≈ 1.1), ~2 px for a ±0.5 cube at 128 px and s = 1.18.
Checked by tests, including: the ground-truth mesh of each frame mapped this way and
projected with the pipeline's camera covers the preprocess mask with IoU ≥ 0.98.

**Metrics.** Chamfer distance between two meshes: area-uniform surface samples of each
(seeded), mean nearest-neighbour distance both ways, averaged; in source (ground-truth)
units. Test-view mask IoU: the learned Gaussians mapped into the source world, rendered
from the stored test cameras (centres mapped, orientations turned by M^T, sizes divided by
s), alpha > 0.5 against the RGBA frames' alpha > 0.5.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pipeline.conventions.cameras import OrbitCamera, reference_camera
from pipeline.losses.image import mask_iou
from pipeline.render import Backend, render
from pipeline.stages.artifacts import CropRecord
from pipeline.stages.errors import PipelineError
from pipeline.structures import Gaussians

TEST_VIEWS = ("az090_el00", "az180_el00", "az270_el00", "az045_el30")


class EvaluationError(PipelineError):
    """Ground truth that does not fit the result (missing files, frame counts, ...)."""

    code = "evaluation_failed"


@dataclass(frozen=True)
class WorldMap:
    """``x_pipeline = scale * rotation @ x_source + offset`` (a similarity transform)."""

    scale: float
    rotation: np.ndarray  # (3, 3) float64, proper rotation
    offset: np.ndarray  # (3,) float64

    @classmethod
    def from_crop(cls, record: CropRecord, source_camera: OrbitCamera) -> WorldMap:
        """The map of a video seen by ``source_camera`` (its reference view, at the source
        resolution) and preprocessed with ``record``."""
        if (record.source_width, record.source_height) != (
            source_camera.width,
            source_camera.height,
        ):
            raise EvaluationError(
                f"source_camera is {source_camera.width}x{source_camera.height} but the video "
                f"was {record.source_width}x{record.source_height}"
            )
        work = reference_camera(record.resolution, source_camera.elevation_deg)
        if (
            abs(source_camera.azimuth_deg) > 1e-9
            or abs(work.distance - source_camera.distance) > 1e-9
        ):
            raise EvaluationError("source_camera must be the reference pose (azimuth 0)")
        Ks, Kw = source_camera.K, work.K
        D = source_camera.distance
        s = record.scale * Ks[0, 0] / Kw[0, 0]
        # the source ray through the crop's centre (the working principal point) ...
        centre = record.to_source(np.array([Kw[0, 2], Kw[1, 2]]))
        d = np.array([(centre[0] - Ks[0, 2]) / Ks[0, 0], (centre[1] - Ks[1, 2]) / Ks[1, 1], 1.0])
        Q = _rotation_onto_z(d / np.linalg.norm(d))  # ... becomes the optical axis
        V = source_camera.viewmat
        R, C = V[:3, :3], source_camera.position
        M = R.T @ Q @ R  # the camera's turn, in world axes
        P = R.T @ np.array([0.0, 0.0, D])  # = -C: the scale centre, on the axis at depth D
        offset = C + (1.0 - s) * P - s * (M @ C)
        return cls(float(s), M, offset)

    def to_pipeline(self, points: np.ndarray) -> np.ndarray:
        return self.scale * np.asarray(points, np.float64) @ self.rotation.T + self.offset

    def to_source(self, points: np.ndarray) -> np.ndarray:
        return (np.asarray(points, np.float64) - self.offset) @ self.rotation / self.scale


def _rotation_onto_z(d: np.ndarray) -> np.ndarray:
    """The smallest rotation taking the unit vector ``d`` onto +z (Rodrigues)."""
    z = np.array([0.0, 0.0, 1.0])
    axis = np.cross(d, z)
    sin, cos = np.linalg.norm(axis), float(d @ z)
    if sin < 1e-15:
        return np.eye(3)
    k = axis / sin
    Kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + sin * Kx + (1 - cos) * (Kx @ Kx)


def sample_surface(verts: np.ndarray, faces: np.ndarray, n: int, seed: int = 0) -> np.ndarray:
    """``n`` points uniformly by area on the triangle mesh (seeded), float64 [n, 3]."""
    v = np.asarray(verts, np.float64)
    f = np.asarray(faces, np.int64)
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    if not area.sum() > 0:
        raise EvaluationError("the mesh has no area to sample")
    rng = np.random.default_rng(seed)
    fi = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    flip = r1 + r2 > 1
    r1[flip], r2[flip] = 1 - r1[flip], 1 - r2[flip]
    return a[fi] + r1[:, None] * (b[fi] - a[fi]) + r2[:, None] * (c[fi] - a[fi])


def chamfer(
    verts_a: np.ndarray,
    faces_a: np.ndarray,
    verts_b: np.ndarray,
    faces_b: np.ndarray,
    n: int = 20_000,
    seed: int = 0,
) -> float:
    """Symmetric Chamfer distance (mean of the two mean nearest-neighbour distances)."""
    from scipy.spatial import cKDTree

    pa = sample_surface(verts_a, faces_a, n, seed)
    pb = sample_surface(verts_b, faces_b, n, seed + 1)
    da, _ = cKDTree(pb).query(pa)
    db, _ = cKDTree(pa).query(pb)
    return 0.5 * (float(da.mean()) + float(db.mean()))


@dataclass(frozen=True)
class GroundTruth:
    """A ``dm4d synth`` folder: meshes per frame, cameras, RGBA test views."""

    folder: Path
    verts: np.ndarray  # [T_src, V, 3]
    faces: np.ndarray  # [F, 3]
    cameras: dict

    @classmethod
    def load(cls, folder: Path) -> GroundTruth:
        folder = Path(folder)
        try:
            with np.load(folder / "gt_meshes.npz") as z:
                verts, faces = z["verts"].astype(np.float64), z["faces"].astype(np.int64)
            cameras = json.loads((folder / "cameras.json").read_text())
        except (OSError, KeyError, json.JSONDecodeError) as exc:
            raise EvaluationError(f"{folder} is not a dm4d synth folder: {exc}") from exc
        return cls(folder, verts, faces, cameras)

    def camera(self, view: str) -> OrbitCamera:
        return OrbitCamera.from_dict(self.cameras["views"][view])

    def view_alpha(self, view: str, frame: int) -> np.ndarray:
        import cv2

        folder = self.folder / self.cameras["views"][view].get("folder", f"views/{view}")
        if not folder.is_absolute() and not folder.exists():
            folder = self.folder / "views" / view
        img = cv2.imread(str(folder / f"frame_{frame:04d}.png"), cv2.IMREAD_UNCHANGED)
        if img is None or img.ndim != 3 or img.shape[2] != 4:
            raise EvaluationError(f"no RGBA frame {frame} in {folder}")
        return img[..., 3].astype(np.float32) / 255.0

    def world_map(self, record: CropRecord) -> WorldMap:
        return WorldMap.from_crop(record, self.camera("ref"))


def high_motion_frames(gt_verts: np.ndarray, frac: float = 1.0 / 3.0) -> np.ndarray:
    """Indices (into ``gt_verts``) of the ceil(frac·T) frames whose mean vertex displacement
    from frame 0 is largest, sorted."""
    disp = np.linalg.norm(gt_verts - gt_verts[:1], axis=-1).mean(-1)
    n = max(1, math.ceil(frac * len(gt_verts)))
    return np.sort(np.argsort(-disp, kind="stable")[:n])


def evaluate(
    verts: np.ndarray,
    rest_verts: np.ndarray,
    faces: np.ndarray,
    gaussians_per_frame: list[Gaussians] | None,
    record: CropRecord,
    truth: GroundTruth,
    *,
    views: tuple[str, ...] = TEST_VIEWS,
    chamfer_samples: int = 20_000,
    backend: Backend = "auto",
) -> dict:
    """Chamfer (learned and unmoved rest mesh) per frame and over the high-motion third, and
    the test-view mask IoU (when ``gaussians_per_frame`` is given). ``verts`` [T, V, 3] are
    the result's per-frame vertices and ``rest_verts`` [V, 3] the unmoved (refined) mesh,
    both in the pipeline world; frame i is source frame ``record.frame_indices[i]``."""
    T = len(verts)
    if len(record.frame_indices) != T:
        raise EvaluationError(f"{T} result frames but {len(record.frame_indices)} in the record")
    src = np.asarray(record.frame_indices)
    if src.max() >= len(truth.verts):
        raise EvaluationError(f"frame {src.max()} is beyond the {len(truth.verts)} truth frames")
    wm = truth.world_map(record)
    gt = truth.verts[src]
    rest = wm.to_source(rest_verts)
    learned = [
        chamfer(wm.to_source(verts[i]), faces, gt[i], truth.faces, chamfer_samples, seed=i)
        for i in range(T)
    ]
    static = [chamfer(rest, faces, gt[i], truth.faces, chamfer_samples, seed=i) for i in range(T)]
    hi = high_motion_frames(gt)
    out: dict = {
        "world_scale": wm.scale,
        "world_offset": wm.offset.tolist(),
        "world_turn_deg": float(
            np.degrees(np.arccos(np.clip((np.trace(wm.rotation) - 1) / 2, -1, 1)))
        ),
        "chamfer_learned": learned,
        "chamfer_static": static,
        "hi_frames": hi.tolist(),
        "chamfer_learned_hi": float(np.mean([learned[i] for i in hi])),
        "chamfer_static_hi": float(np.mean([static[i] for i in hi])),
        "chamfer_learned_mean": float(np.mean(learned)),
        "chamfer_static_mean": float(np.mean(static)),
    }
    if gaussians_per_frame is not None:
        ious: dict[str, list[float]] = {}
        for view in views:
            cam = truth.camera(view)
            per = []
            for i, g in enumerate(gaussians_per_frame):
                o = render(to_source_gaussians(g, wm), cam, None, backend=backend)
                per.append(mask_iou(o.alpha, truth.view_alpha(view, int(src[i]))))
            ious[view] = per
        out["test_mask_iou_per_view"] = {k: float(np.mean(v)) for k, v in ious.items()}
        out["test_mask_iou"] = float(np.mean([np.mean(v) for v in ious.values()]))
    return out


def to_source_gaussians(g: Gaussians, wm: WorldMap) -> Gaussians:
    """Gaussians of the pipeline world in the source world: centres mapped, orientations
    turned back by the map's rotation, sizes divided by its scale."""
    from pipeline.conventions.rotations import matrix_to_quat, quat_multiply

    dt, dev = g.means.dtype, g.means.device
    off = torch.as_tensor(wm.offset, dtype=dt, device=dev)
    Rt = torch.as_tensor(wm.rotation.T.copy(), dtype=dt, device=dev)
    q = matrix_to_quat(Rt).expand_as(g.quats_wxyz)
    means = (g.means - off) @ Rt.T / wm.scale
    return Gaussians(
        means, quat_multiply(q, g.quats_wxyz), g.scales / wm.scale, g.opacities, g.colors
    )
