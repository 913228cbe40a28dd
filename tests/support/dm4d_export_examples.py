"""Small synthetic results for tests, benchmarks and demos of the writers.

A torus (``rings x segments`` vertices, two triangles per grid cell, so V and F are exact)
that twists and sways over T frames, with ``per_face`` Gaussians on every face at the
SuGaR barycentrics. The Gaussians follow the binding exactly: centres are the barycentric
combination of the deformed vertices and rotations are ``q_face ⊗ q_local``. Frames are
generated lazily, so a large stream never sits in memory whole.
"""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np

from pipeline.export.binding import binding_positions, world_quats
from pipeline.export.errors import ExportError
from pipeline.export.result import (
    AnimatedResult,
    FrameStream,
    ResultFrame,
    ResultStatic,
    rgb_to_sh0,
)
from pipeline.structures import BINDING_BARYCENTRICS


def torus(rings: int, segments: int, major: float = 0.34, minor: float = 0.13):
    """``(verts [V, 3] float64, faces [F, 3] int64)`` with V = rings * segments, F = 2 V,
    counter-clockwise faces (normals point outwards)."""
    if rings < 3 or segments < 3:
        raise ExportError(f"rings and segments must be >= 3, got {rings}, {segments}")
    u = 2 * np.pi * np.arange(rings) / rings
    w = 2 * np.pi * np.arange(segments) / segments
    uu, ww = np.meshgrid(u, w, indexing="ij")
    ring_r = major + minor * np.cos(ww)
    verts = np.stack([ring_r * np.cos(uu), minor * np.sin(ww), ring_r * np.sin(uu)], -1)
    verts = verts.reshape(-1, 3)
    i, j = np.meshgrid(np.arange(rings), np.arange(segments), indexing="ij")
    a = i * segments + j
    b = ((i + 1) % rings) * segments + j
    c = ((i + 1) % rings) * segments + (j + 1) % segments
    d = i * segments + (j + 1) % segments
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], 0).reshape(-1, 3)
    # orient outwards: compare each face normal with the direction from the tube's centre line
    tri = verts[faces]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    cen = tri.mean(1)
    axis = cen * np.array([1.0, 0.0, 1.0])
    axis = major * axis / np.linalg.norm(axis, axis=1, keepdims=True)
    flip = (n * (cen - axis)).sum(1) < 0
    faces[flip] = faces[flip][:, [0, 2, 1]]
    return verts, faces.astype(np.int64)


def _deform(rest: np.ndarray, tau: float) -> np.ndarray:
    """Twist about Y growing with x, a sway, and a small vertical bounce."""
    ang = 1.2 * tau * rest[:, 0] + 0.5 * math.sin(2 * math.pi * tau)
    c, s = np.cos(ang), np.sin(ang)
    x, y, z = rest[:, 0], rest[:, 1], rest[:, 2]
    out = np.stack([c * x + s * z, y * (1 + 0.2 * math.sin(math.pi * tau)), -s * x + c * z], -1)
    return out + np.array([0.0, 0.05 * math.sin(2 * math.pi * tau), 0.0])


def synthetic_stream(
    n_frames: int = 5,
    rings: int = 8,
    segments: int = 12,
    per_face: int = 6,
    fps: float = 12.0,
    seed: int = 0,
) -> FrameStream:
    """A lazily generated synthetic result (see module docstring)."""
    if not 1 <= per_face <= len(BINDING_BARYCENTRICS):
        raise ExportError(f"per_face must be in [1, {len(BINDING_BARYCENTRICS)}], got {per_face}")
    if n_frames < 1:
        raise ExportError(f"n_frames must be >= 1, got {n_frames}")
    rng = np.random.default_rng(seed)
    rest, faces = torus(rings, segments)
    F = len(faces)
    face_index = np.repeat(np.arange(F), per_face)
    bary = np.tile(BINDING_BARYCENTRICS[:per_face], (F, 1))
    theta = rng.uniform(-np.pi, np.pi, len(face_index))
    local_q = np.stack(
        [np.cos(theta / 2), np.sin(theta / 2), np.zeros_like(theta), np.zeros_like(theta)], -1
    )  # in-plane rotations about the face normal (local x, pipeline.export.binding)
    edge = np.linalg.norm(rest[faces[:, 1]] - rest[faces[:, 0]], axis=1)[face_index]
    local_s = np.stack(
        [
            np.full_like(edge, 1e-3),
            0.3 * edge * rng.uniform(0.7, 1.3, len(edge)),
            0.2 * edge * rng.uniform(0.7, 1.3, len(edge)),
        ],
        -1,
    )  # (thickness along the normal, in-plane s1, in-plane s2)
    vert_colors = np.clip(0.5 + 0.9 * rest, 0.0, 1.0)
    gs_rgb = binding_positions(vert_colors, faces, face_index, bary)
    static = ResultStatic(
        faces=faces,
        vert_colors=vert_colors,
        gs_face_index=face_index,
        gs_barycentrics=bary,
        gs_local_quat_wxyz=local_q,
        gs_local_scales=local_s,
        gs_opacities=rng.uniform(0.5, 1.0, len(face_index)),
        gs_sh0=rgb_to_sh0(gs_rgb),
        fps=fps,
        provenance={
            "job_id": "synthetic",
            "generator": "dm4d_export_examples.synthetic_stream",
            "parameters": {"rings": rings, "segments": segments, "per_face": per_face},
            "seed": seed,
        },
    )

    def frames() -> Iterator[ResultFrame]:
        for t in range(n_frames):
            tau = 0.0 if n_frames == 1 else t / (n_frames - 1)
            v = _deform(rest, tau)
            stretch = 1.0 + 0.1 * math.sin(math.pi * tau)
            yield ResultFrame(
                verts=v,
                gs_positions=binding_positions(v, faces, face_index, bary),
                gs_quats_wxyz=world_quats(v, faces, face_index, local_q),
                gs_scales=static.gs_local_scales * np.array([1.0, stretch, 1.0]),
            )

    return FrameStream(static, frames(), n_frames)


def synthetic_result(**kwargs) -> AnimatedResult:
    """:func:`synthetic_stream`, stacked in memory."""
    s = synthetic_stream(**kwargs)
    return AnimatedResult.from_frames(s.static, s.frames)


# an off-centre crop of a non-square frame (it even leaves the frame at the top)
OFF_CENTRE_CROP = dict(crop_x0=37.0, crop_y0=-9.0, scale=64 / 83, width=160, height=90)


def off_centre_camera():
    """The input camera of :data:`OFF_CENTRE_CROP` of a 64 px reference view."""
    from pipeline.conventions import crop_camera, reference_camera

    return crop_camera(reference_camera(64), **OFF_CENTRE_CROP)  # type: ignore[arg-type]


def project(cam, pts: np.ndarray) -> np.ndarray:
    """Pixels of world points [n, 3] (float64) through ``cam``; all must be in front."""
    import torch

    uv, z = cam.project(torch.from_numpy(np.asarray(pts, dtype=np.float64)))
    if not bool((z > 0).all()):
        raise ValueError("points behind the camera")
    return uv.numpy()
