"""What every synthetic scene shares: the :class:`SyntheticScene` base and its helpers.

:class:`SyntheticScene` seeds the colours and the motion amplitude, builds the float32 rest
mesh, defines the field contract (``_build``, ``_field``) and the public API on top of it
(``transform_at``, ``verts_at``, ``frames``, ``mesh_at``). The helpers the scenes' fields
are written with live here too: ``ease`` and ``smoothstep`` (easing), ``rot_x`` / ``rot_y``
/ ``rot_z`` / ``rot_axis`` (batched rotation matrices, float64), and the argument checks
``_check_tau`` and ``_as_points64``. The scenes themselves and ``get_scene`` are in
:mod:`pipeline.synthetic.scenes`, which re-exports these names.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import ClassVar

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

from pipeline.conventions import frame_times
from pipeline.structures import TriMesh
from pipeline.synthetic.errors import SyntheticError
from pipeline.synthetic.primitives import TubeMesh, banded_colors


def ease(tau: float) -> float:
    """Smooth 0 -> 1 over tau in [0, 1] with zero velocity at both ends (exact at 0 and 1)."""
    return 0.5 - 0.5 * math.cos(math.pi * tau)


def smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _rot_planar(angle: np.ndarray, i: int, j: int, k: int) -> np.ndarray:
    """Rotations turning axis i towards axis j about the fixed axis k, [M] -> [M, 3, 3]."""
    c, s = np.cos(angle), np.sin(angle)
    R = np.zeros(angle.shape + (3, 3))
    R[..., i, i], R[..., i, j] = c, -s
    R[..., j, i], R[..., j, j] = s, c
    R[..., k, k] = 1.0
    return R


def rot_z(angle: np.ndarray) -> np.ndarray:
    """Rotations about +Z (counter-clockwise seen from +Z), [M] -> [M, 3, 3]."""
    return _rot_planar(angle, 0, 1, 2)


def rot_y(angle: np.ndarray) -> np.ndarray:
    """Rotations about +Y (right-handed), [M] -> [M, 3, 3]."""
    return _rot_planar(angle, 2, 0, 1)


def rot_x(angle: np.ndarray) -> np.ndarray:
    """Rotations about +X (right-handed), [M] -> [M, 3, 3]."""
    return _rot_planar(angle, 1, 2, 0)


def rot_axis(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotations about the unit ``axis`` (3,) by ``angle`` [M] (Rodrigues) -> [M, 3, 3]."""
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    Kx = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
    angle = np.asarray(angle, dtype=np.float64)
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * Kx + (1.0 - c) * (Kx @ Kx)


def _check_tau(tau: float) -> float:
    if isinstance(tau, Tensor):
        if tau.numel() != 1:
            raise SyntheticError(f"tau must be a scalar, got a tensor of shape {tuple(tau.shape)}")
        tau = float(tau)
    if isinstance(tau, bool) or not isinstance(tau, int | float | np.floating | np.integer):
        raise SyntheticError(f"tau must be a float in [0, 1], got {type(tau).__name__}")
    tau = float(tau)
    if not (0.0 <= tau <= 1.0):
        raise SyntheticError(f"tau must be in [0, 1], got {tau!r}")
    return tau


def _as_points64(points) -> np.ndarray:
    if isinstance(points, Tensor):
        p = points.detach().cpu().to(torch.float64).numpy()
    elif isinstance(points, np.ndarray):
        p = points.astype(np.float64, copy=False)
    else:
        raise SyntheticError(
            f"points must be a torch.Tensor or numpy array, got {type(points).__name__}"
        )
    if p.ndim != 2 or p.shape[1] != 3:
        raise SyntheticError(f"points must have shape (M, 3), got {tuple(p.shape)}")
    if not np.isfinite(p).all():
        raise SyntheticError("points contains NaN or infinite values")
    return p


class SyntheticScene(ABC):
    """A mesh with fixed topology and a known deformation over tau in [0, 1].

    Attributes: ``name``, ``seed``, ``rest_mesh`` (TriMesh, float32 verts, int64 faces,
    float32 vert_colors), ``landmarks`` (named vertex ids, e.g. the tips), ``amplitude``
    (the seed's motion scale, 1 +- 0.05).
    """

    name: ClassVar[str]
    summary: ClassVar[str]  # what the scene tests, one line
    _salt: ClassVar[int]

    def __init__(self, seed: int = 0) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise SyntheticError(f"seed must be a non-negative integer, got {seed!r}")
        self.seed = int(seed)
        rng = np.random.default_rng([self.seed, self._salt])
        self.amplitude = float(1.0 + rng.uniform(-0.05, 0.05))
        self._hue0 = float(rng.uniform(0.0, 1.0))
        self._phase = float(rng.uniform(0.0, 1.0))
        tube, colors = self._build()
        verts32 = torch.from_numpy(tube.verts.astype(np.float32))
        self._rest64 = verts32.numpy().astype(np.float64)  # the field acts on the float32 rest
        self.rest_mesh = TriMesh(
            verts32,
            torch.from_numpy(tube.faces.astype(np.int64)),
            torch.from_numpy(colors.astype(np.float32)),
        )
        self.landmarks: dict[str, int] = self._landmarks(tube)

    # --- what a scene defines -------------------------------------------------------
    @abstractmethod
    def _build(self) -> tuple[TubeMesh, np.ndarray]:
        """The rest mesh and its colours [V, 3]."""

    @abstractmethod
    def _field(self, p: np.ndarray, tau: float) -> tuple[np.ndarray, np.ndarray]:
        """float64 rest points [M, 3] -> (R [M, 3, 3], t [M, 3])."""

    def _landmarks(self, tube: TubeMesh) -> dict[str, int]:
        return {"bottom": tube.first_pole, "top": tube.last_pole}

    def _colors(self, tube: TubeMesh, hue_span: float, n_bands: int, n_sectors: int):
        return banded_colors(
            tube.s,
            tube.phi,
            hue0=self._hue0,
            hue_span=hue_span,
            n_bands=n_bands,
            n_sectors=n_sectors,
            phase=self._phase,
        )

    # --- public API -----------------------------------------------------------------
    @property
    def n_verts(self) -> int:
        return self.rest_mesh.n_verts

    def transform_at(
        self, points: Float[Tensor, "M 3"], tau: float
    ) -> tuple[Float[Tensor, "M 3 3"], Float[Tensor, "M 3"]]:
        """Local rigid part of the deformation at rest-pose points: deformed = R @ p + t."""
        p = _as_points64(points)
        tau = _check_tau(tau)
        R, t = self._field(p, tau)
        return torch.from_numpy(R.astype(np.float32)), torch.from_numpy(t.astype(np.float32))

    def verts_at(self, tau: float) -> Float[Tensor, "V 3"]:
        """Vertices at time tau (float32 [V, 3]); tau = 0 gives the rest vertices exactly."""
        tau = _check_tau(tau)
        R, t = self._field(self._rest64, tau)
        v = np.einsum("mij,mj->mi", R, self._rest64) + t
        return torch.from_numpy(v.astype(np.float32))

    def frames(self, n_frames: int) -> Float[Tensor, "T V 3"]:
        """Vertices of T frames at tau_i = i / (T - 1)."""
        if isinstance(n_frames, bool) or not isinstance(n_frames, int) or n_frames < 1:
            raise SyntheticError(f"n_frames must be a positive integer, got {n_frames!r}")
        return torch.stack([self.verts_at(float(tau)) for tau in frame_times(n_frames)])

    def mesh_at(self, tau: float) -> TriMesh:
        return self.rest_mesh.with_verts(self.verts_at(tau))

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(seed={self.seed}, V={self.rest_mesh.n_verts}, "
            f"F={self.rest_mesh.n_faces})"
        )
