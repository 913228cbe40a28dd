"""Scoring a static (coarse or refined) mesh against a synthetic scene's ground truth.

One view cannot see the back of an object, so without guidance only the visible surface is
constrained; :func:`visible_chamfer` scores just that. Both meshes are sampled uniformly by
area (seeded); a sample counts as visible from the camera when its depth is at most the
mesh's own z-buffer depth (``pipeline.synthetic.rasterize``, an independent rasteriser) at
its pixel, taking the farthest finite depth of the 3x3 pixels around it, plus ``tol``
(so samples near a silhouette or on a steep slope are not lost to the pixel grid). The
score is the symmetric Chamfer distance between the two visible sample sets (mean of the
two mean nearest-neighbour distances, in the ground truth's units). The result mesh is
mapped into the source world first (:class:`pipeline.stages.dynamic_eval.WorldMap`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from pipeline.conventions.cameras import OrbitCamera
from pipeline.geometry.projection import project_np
from pipeline.stages.artifacts import load_coarse, load_preprocess
from pipeline.stages.dynamic_eval import EvaluationError, GroundTruth, sample_surface
from pipeline.synthetic import rasterize


def visible_samples(
    verts: np.ndarray,
    faces: np.ndarray,
    camera: OrbitCamera,
    n: int = 20_000,
    seed: int = 0,
    tol: float = 0.01,
) -> np.ndarray:
    """Area-uniform samples [M, 3] of the mesh that ``camera`` sees (module docstring)."""
    pts = sample_surface(verts, faces, n, seed)
    frag = rasterize(verts, faces, camera, supersample=1)
    far = np.where(np.isfinite(frag.depth), frag.depth, -np.inf)
    far = ndimage.maximum_filter(far, size=3, mode="constant", cval=-np.inf)
    uv, z = project_np(pts, camera)
    col = np.clip(np.floor(uv[:, 0]).astype(np.int64), 0, camera.width - 1)
    row = np.clip(np.floor(uv[:, 1]).astype(np.int64), 0, camera.height - 1)
    inside = (uv[:, 0] >= 0) & (uv[:, 0] < camera.width) & (uv[:, 1] >= 0)
    inside &= uv[:, 1] < camera.height
    keep = inside & (z <= far[row, col] + tol)
    if not keep.any():
        raise EvaluationError("no part of the mesh is visible from the camera")
    return pts[keep]


def visible_chamfer(
    verts_a: np.ndarray,
    faces_a: np.ndarray,
    verts_b: np.ndarray,
    faces_b: np.ndarray,
    camera: OrbitCamera,
    n: int = 20_000,
    seed: int = 0,
) -> float:
    """Symmetric Chamfer distance between the parts of two meshes ``camera`` sees."""
    pa = visible_samples(verts_a, faces_a, camera, n, seed)
    pb = visible_samples(verts_b, faces_b, camera, n, seed + 1)
    da, _ = cKDTree(pb).query(pa)
    db, _ = cKDTree(pa).query(pb)
    return 0.5 * (float(da.mean()) + float(db.mean()))


def score_coarse(job: Path, synth: Path, n: int = 20_000) -> dict[str, float]:
    """Reference-visible Chamfer of a job's coarse mesh against frame 0 of a ``dm4d synth``
    folder's ground truth (source units), and the same as a fraction of the truth's
    bounding-box diagonal."""
    truth = GroundTruth.load(synth)
    pre = load_preprocess(Path(job) / "preprocess")
    mesh = load_coarse(Path(job) / "coarse").mesh
    wm = truth.world_map(pre.record)
    verts = wm.to_source(mesh.verts.numpy().astype(np.float64))
    faces = mesh.faces.numpy().astype(np.int64)
    cam = truth.camera("ref")
    gt = truth.verts[0]
    d = visible_chamfer(verts, faces, gt, truth.faces, cam, n)
    diag = float(np.linalg.norm(gt.max(0) - gt.min(0)))
    return {"visible_chamfer": d, "visible_chamfer_rel": d / diag}
