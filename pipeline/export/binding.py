"""The face binding as stored in result files: face frames, barycentric positions, local
rotations, and the conversion of one frame to the renderer's :class:`Gaussians`.

Face frame of triangle (v0, v1, v2), the convention the stored local rotations refer to:
``x = normalize(v1 - v0)``, ``z = normalize((v1 - v0) x (v2 - v0))`` (the outward normal of
a counter-clockwise face), ``y = z x x``. Its rotation matrix has columns (x, y, z), so a
Gaussian's world rotation is ``q_face ⊗ q_local`` and its local scales are (in-plane x,
in-plane y, thickness along the normal).
"""

from __future__ import annotations

import numpy as np
import torch

from pipeline.conventions.rotations import (
    matrix_to_quat,
    quat_conjugate,
    quat_multiply,
    quat_normalize,
)
from pipeline.export.errors import ExportError
from pipeline.export.result import AnimatedResult, ResultFrame, ResultStatic, sh0_to_rgb
from pipeline.structures import Gaussians

FACE_FRAME_CONVENTION = (
    "x=normalize(v1-v0), z=normalize((v1-v0)x(v2-v0)), y=z x x; q=q_face*q_local"
)


def _f64(name: str, x: np.ndarray, last: int) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim < 2 or a.shape[-1] != last:
        raise ExportError(f"{name} must have shape (..., {last}), got {a.shape}")
    return a


def face_frames_wxyz(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Face-frame rotations (wxyz) of every face: ``[..., V, 3] -> [..., F, 4]`` (float64)."""
    v = _f64("verts", verts, 3)
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ExportError(f"faces must have shape (F, 3), got {f.shape}")
    a, b, c = v[..., f[:, 0], :], v[..., f[:, 1], :], v[..., f[:, 2], :]
    e1, e2 = b - a, c - a
    x = e1 / np.maximum(np.linalg.norm(e1, axis=-1, keepdims=True), 1e-20)
    z = np.cross(e1, e2)
    z = z / np.maximum(np.linalg.norm(z, axis=-1, keepdims=True), 1e-20)
    y = np.cross(z, x)
    R = np.stack([x, y, z], axis=-1)  # columns
    return matrix_to_quat(torch.from_numpy(R)).numpy()


def binding_positions(
    verts: np.ndarray, faces: np.ndarray, face_index: np.ndarray, barycentrics: np.ndarray
) -> np.ndarray:
    """Gaussian centres from the mesh: ``[..., V, 3] -> [..., N, 3]`` (float64)."""
    v = _f64("verts", verts, 3)
    f = np.asarray(faces, dtype=np.int64)
    tri = f[np.asarray(face_index, dtype=np.int64)]  # [N, 3]
    w = np.asarray(barycentrics, dtype=np.float64)
    if w.shape != tri.shape:
        raise ExportError(f"barycentrics must have shape {tri.shape}, got {w.shape}")
    return (
        v[..., tri[:, 0], :] * w[:, 0:1]
        + v[..., tri[:, 1], :] * w[:, 1:2]
        + v[..., tri[:, 2], :] * w[:, 2:3]
    )


def _qmul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    ta = torch.from_numpy(np.array(a, dtype=np.float64))  # copies: inputs may be read-only
    tb = torch.from_numpy(np.array(b, dtype=np.float64))
    return quat_multiply(*torch.broadcast_tensors(ta, tb)).numpy()


def world_quats(
    verts: np.ndarray, faces: np.ndarray, face_index: np.ndarray, local_quat_wxyz: np.ndarray
) -> np.ndarray:
    """World rotations ``q_face(verts) ⊗ q_local`` (what a rigid face carries along)."""
    qf = face_frames_wxyz(verts, faces)[..., np.asarray(face_index, dtype=np.int64), :]
    ql = _f64("local_quat_wxyz", local_quat_wxyz, 4)
    return quat_normalize(torch.from_numpy(_qmul(qf, ql))).numpy()


def local_quats(
    verts: np.ndarray, faces: np.ndarray, face_index: np.ndarray, quats_wxyz: np.ndarray
) -> np.ndarray:
    """Rotations relative to the face frames: ``conj(q_face(verts)) ⊗ q`` (inverse of
    :func:`world_quats`), canonicalised to w >= 0."""
    qf = face_frames_wxyz(verts, faces)[..., np.asarray(face_index, dtype=np.int64), :]
    q = _f64("quats_wxyz", quats_wxyz, 4)
    out = _qmul(quat_conjugate(torch.from_numpy(qf)).numpy(), q)
    out /= np.linalg.norm(out, axis=-1, keepdims=True)
    return np.where(out[..., :1] < 0, -out, out)


def frame_gaussians(static: ResultStatic, frame: ResultFrame) -> Gaussians:
    """One frame as the renderer's :class:`Gaussians` (RGB colours from SH degree 0)."""
    static.check_frame(frame, 0)
    rgb = np.clip(sh0_to_rgb(static.gs_sh0), 0.0, 1.0)
    return Gaussians(
        means=torch.from_numpy(frame.gs_positions.copy()),
        quats_wxyz=torch.from_numpy(frame.gs_quats_wxyz.copy()),
        scales=torch.from_numpy(frame.gs_scales.copy()),
        opacities=torch.from_numpy(static.gs_opacities.copy()),
        colors=torch.from_numpy(rgb),
    )


def gaussians_at(result: AnimatedResult, t: int) -> Gaussians:
    """Frame ``t`` of an in-memory result as :class:`Gaussians`."""
    return frame_gaussians(result.static, result.frame(t))
