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

**Surface-motion fidelity.** Chamfer mixes shape error with motion error (a good shape that
slides along the surface scores well; a rest-pose shape error scores badly in every frame).
:func:`motion_fidelity` scores the motion alone. The result's vertices of every frame are
mapped into the source world (x_source = M^T (x_pipeline − b) / s). At frame 0 each mapped
vertex r_0 is tied to its exact closest point on the ground-truth frame-0 surface (face and
barycentrics, :func:`closest_surface_point`); g_t is that face and those barycentrics on
ground-truth frame t's vertices, so g_0 is the tie itself and g_t − g_0 is where the truth
carries the tied surface point. Over the selected frames S and all result vertices v:

    fidelity = 1 − mean_{t∈S,v} ‖(r_t − r_0) − (g_t − g_0)‖ / mean_{t∈S,v} ‖g_t − g_0‖.

S is the higher-motion half of the moving frames: frames 1..T−1 ranked by mean_v ‖g_t − g_0‖,
the ceil((T − 1) / 2) largest, sorted (frames 8..15 of 16 for a monotone motion). 1 is the
truth's motion exactly; 0 is the unmoved rest mesh (r_t = r_0 makes the numerator equal the
denominator), so no separate static score is reported; < 0 is worse than not moving
(−1 for a motion exactly opposite to the truth's). A vertex off the surface by a constant
normal offset h on a part turning rigidly by θ costs h · 2 sin(θ/2), the same as a tie that
sits h from the vertex's true correspondence. Ratios of means in source units (not a mean
of per-vertex ratios), so slow vertices near a fixed end do not dominate; per-frame values
use the same ratio within one frame.

The closest-point machinery (:func:`closest_point_on_triangles`, :class:`SurfaceTie`) is
:mod:`pipeline.geometry.closest`; both are re-exported here, and
:func:`closest_surface_point` wraps that module's to raise :class:`EvaluationError`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from pipeline.conventions.cameras import OrbitCamera, reference_camera
from pipeline.geometry import closest
from pipeline.geometry.closest import SurfaceTie
from pipeline.geometry.closest import (
    closest_point_on_triangles as closest_point_on_triangles,  # re-export
)
from pipeline.losses.image import mask_iou
from pipeline.losses.metrics import MetricError, sample_with_normals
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
    """``n`` points uniformly by area on the triangle mesh (seeded), float64 [n, 3]
    (``pipeline.losses.metrics.sample_with_normals``'s points)."""
    try:
        return sample_with_normals(verts, faces, n, seed)[0]
    except MetricError as exc:
        raise EvaluationError(str(exc)) from exc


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


def closest_surface_point(
    points: np.ndarray, verts: np.ndarray, faces: np.ndarray, chunk: int = 200_000
) -> SurfaceTie:
    """:func:`pipeline.geometry.closest.closest_surface_point` (the exact closest point on
    the mesh to each of ``points``); a mesh without faces is :class:`EvaluationError`."""
    try:
        return closest.closest_surface_point(points, verts, faces, chunk)
    except closest.EmptyMeshError as exc:
        raise EvaluationError(str(exc)) from None


@dataclass(frozen=True)
class MotionScore:
    """:func:`motion_fidelity`'s result; errors in ground-truth units."""

    fidelity: float
    per_frame: list[float]  # over ``frames``
    frames: list[int]  # the selected higher-motion half (indices into the result's frames)
    err_hi: float  # mean ‖(r_t − r_0) − (g_t − g_0)‖ over the selected frames and vertices
    truth_hi: float  # mean ‖g_t − g_0‖ over the same
    tie_distance: float  # mean distance of r_0 to its tie on the frame-0 truth
    # how much of the truth's displacement the result recovers, along the reference view
    # axis (depth, world Z: the reference camera sits on +Z) and in the image plane (X, Y):
    # the least-squares gain Σ d_r·d_g / Σ d_g² over the selected frames and vertices (1 =
    # all of it, 0 = none, < 0 the opposite direction), and for depth the fraction of
    # vertex-frames moving in depth by more than 10 % of the largest depth motion whose
    # result moves the same way (the sign one view may not tell)
    depth_gain: float = float("nan")
    plane_gain: float = float("nan")
    depth_sign_agreement: float = float("nan")

    def as_dict(self) -> dict:
        return {
            "motion_fidelity": self.fidelity,
            "motion_fidelity_per_frame": list(self.per_frame),
            "motion_frames": list(self.frames),
            "motion_err_hi": self.err_hi,
            "motion_truth_hi": self.truth_hi,
            "motion_tie_distance": self.tie_distance,
            "motion_depth_gain": self.depth_gain,
            "motion_plane_gain": self.plane_gain,
            "motion_depth_sign_agreement": self.depth_sign_agreement,
        }


def _gain(dr: np.ndarray, dg: np.ndarray) -> float:
    den = float((dg * dg).sum())
    return float((dr * dg).sum()) / den if den > 0 else float("nan")


def depth_and_plane_gains(dr: np.ndarray, dg: np.ndarray) -> tuple[float, float, float]:
    """(depth gain, image-plane gain, depth sign agreement) of result displacements ``dr``
    against the truth's ``dg`` ([..., 3] source-world vectors; see :class:`MotionScore`)."""
    zr, zg = dr[..., 2].ravel(), dg[..., 2].ravel()
    big = np.abs(zg) > 0.1 * np.abs(zg).max() if zg.size and np.abs(zg).max() > 0 else None
    sign = float(np.mean(np.sign(zr[big]) == np.sign(zg[big]))) if big is not None else float("nan")
    return _gain(zr, zg), _gain(dr[..., :2], dg[..., :2]), sign


def motion_fidelity(
    result_verts_src: np.ndarray, truth_verts: np.ndarray, truth_faces: np.ndarray
) -> MotionScore:
    """Surface-motion fidelity (module docstring) of the result's vertices
    ``result_verts_src`` [T, V, 3], already in the source world, against the ground-truth
    vertices ``truth_verts`` [T, Vg, 3] (the same T frames) on ``truth_faces`` [Fg, 3]."""
    r = np.asarray(result_verts_src, np.float64)
    g_all = np.asarray(truth_verts, np.float64)
    if r.ndim != 3 or g_all.ndim != 3 or r.shape[-1] != 3 or g_all.shape[-1] != 3:
        raise EvaluationError(f"expected [T, V, 3] vertices, got {r.shape} and {g_all.shape}")
    if len(r) != len(g_all):
        raise EvaluationError(f"{len(r)} result frames but {len(g_all)} truth frames")
    if len(r) < 2:
        raise EvaluationError("motion fidelity needs at least two frames")
    tie = closest_surface_point(r[0], g_all[0], truth_faces)
    g = tie.at(g_all)  # [T, V, 3]
    d_r, d_g = r - r[:1], g - g[:1]  # displacements from frame 0, [T, V, 3]
    truth_disp = np.linalg.norm(d_g, axis=-1)  # [T, V]
    err = np.linalg.norm(d_r - d_g, axis=-1)  # [T, V]
    moving = np.arange(1, len(r))
    n = math.ceil(len(moving) / 2)
    rank = np.argsort(-truth_disp[moving].mean(1), kind="stable")
    frames = np.sort(moving[rank[:n]])
    e_hi, d_hi = float(err[frames].mean()), float(truth_disp[frames].mean())
    if not d_hi > 0:
        raise EvaluationError("the ground truth does not move: motion fidelity is undefined")
    e_f, d_f = err[frames].mean(1), truth_disp[frames].mean(1)
    per = [1.0 - float(e) / float(d) if d > 0 else float("nan") for e, d in zip(e_f, d_f)]
    depth_gain, plane_gain, sign = depth_and_plane_gains(d_r[frames], d_g[frames])
    return MotionScore(
        1.0 - e_hi / d_hi,
        per,
        frames.tolist(),
        e_hi,
        d_hi,
        float(tie.distance.mean()),
        depth_gain,
        plane_gain,
        sign,
    )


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
    """Chamfer (learned and unmoved rest mesh) per frame and over the high-motion third, the
    surface-motion fidelity (:func:`motion_fidelity`, ``motion_*`` keys) and the test-view
    mask IoU (when ``gaussians_per_frame`` is given). ``verts`` [T, V, 3] are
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
    src_verts = np.stack([wm.to_source(verts[i]) for i in range(T)])
    out |= motion_fidelity(src_verts, gt, truth.faces).as_dict()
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
