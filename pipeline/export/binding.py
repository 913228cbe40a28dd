"""The face binding as stored in result files: face frames, barycentric positions, local
rotations, and the conversion of one frame to the renderer's :class:`Gaussians`.

The face frame is THE one the pipeline uses (:func:`pipeline.geometry.binding.face_frames`,
the SuGaR binding of the refine and dynamic stages): for triangle (v0, v1, v2) the rotation
whose columns are ``(n, e1, e2)`` with ``n = normalize((v1 - v0) x (v2 - v0))`` (the outward
normal of a counter-clockwise face), ``e1 = normalize(v1 - v0)`` and ``e2 = n x e1``. A
Gaussian's world rotation is ``q_face ⊗ q_local`` and its local scales are the standard
deviations along the local axes ``(thickness along n, in-plane s1, in-plane s2)``, the order
of :func:`pipeline.geometry.binding.surface_gaussians_to_gaussians`. A surface Gaussian with
in-plane angle θ therefore has ``q_local = (cos θ/2, sin θ/2, 0, 0)`` (a turn about n).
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
from pipeline.geometry.binding import face_frames
from pipeline.structures import Gaussians, SurfaceGaussians

FACE_FRAME_CONVENTION = (
    "columns (n, e1, e2): n=normalize((v1-v0)x(v2-v0)), e1=normalize(v1-v0), e2=n x e1 "
    "(pipeline.geometry.binding.face_frames); q=q_face*q_local; "
    "localScales=(thickness along n, s1 along e1, s2 along e2)"
)


def _f64(name: str, x: np.ndarray, last: int) -> np.ndarray:
    a = np.asarray(x, dtype=np.float64)
    if a.ndim < 2 or a.shape[-1] != last:
        raise ExportError(f"{name} must have shape (..., {last}), got {a.shape}")
    return a


def face_frames_wxyz(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Face-frame rotations (wxyz) of every face: ``[..., V, 3] -> [..., F, 4]`` (float64).

    The rotation of :func:`pipeline.geometry.binding.face_frames` (columns n, e1, e2)."""
    v = _f64("verts", verts, 3)
    f = np.asarray(faces, dtype=np.int64)
    if f.ndim != 2 or f.shape[1] != 3:
        raise ExportError(f"faces must have shape (F, 3), got {f.shape}")
    if f.size and (int(f.min()) < 0 or int(f.max()) >= v.shape[-2]):
        raise ExportError(f"faces must index vertices in [0, {v.shape[-2]}), got {f.max()}")
    lead = v.shape[:-2]
    flat = v.reshape(-1, *v.shape[-2:])
    ft = torch.from_numpy(f)
    out = np.empty((len(flat), len(f), 4), dtype=np.float64)
    for k, vk in enumerate(flat):
        n, e1, e2 = face_frames(torch.from_numpy(vk), ft)
        out[k] = matrix_to_quat(torch.stack([n, e1, e2], dim=-1)).numpy()
    return out.reshape(*lead, len(f), 4)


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


def surface_binding(sg: SurfaceGaussians) -> tuple[np.ndarray, np.ndarray]:
    """``(local_quat_wxyz [N, 4], local_scales [N, 3])`` of surface-bound Gaussians in the
    stored convention: a turn by ``inplane_angle`` about the face normal, and scales
    ``(thickness, exp(log_scales))`` (exactly what ``surface_gaussians_to_gaussians``
    composes with the face frame)."""
    if not isinstance(sg, SurfaceGaussians):
        raise ExportError(f"sg must be SurfaceGaussians, got {type(sg).__name__}")
    half = 0.5 * sg.inplane_angle.detach().cpu().double().numpy()
    zero = np.zeros_like(half)
    q = np.stack([np.cos(half), np.sin(half), zero, zero], axis=-1)
    q = np.where(q[:, :1] < 0, -q, q)
    s = np.exp(sg.log_scales.detach().cpu().double().numpy())
    scales = np.concatenate([np.full((sg.n, 1), float(sg.thickness)), s], axis=1)
    return q.astype(np.float32), scales.astype(np.float32)


def frame_gaussians(static: ResultStatic, frame: ResultFrame) -> Gaussians:
    """One frame as the renderer's :class:`Gaussians` (RGB colours from SH degree 0, not
    clamped: the pipeline's renders use the optimised colours as they are)."""
    static.check_frame(frame, 0)
    rgb = sh0_to_rgb(static.gs_sh0)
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
