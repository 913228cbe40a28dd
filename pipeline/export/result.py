"""The in-memory result that the writers consume: a fixed-topology animated mesh plus
Gaussian splats bound to its faces.

Three containers, all frozen and validated on construction (errors name the field):

- :class:`ResultStatic`: everything that does not change over time (faces, colours, the
  binding, opacities, SH, fps, provenance).
- :class:`ResultFrame`: what one frame adds (vertices, Gaussian positions/orientations/
  scales).
- :class:`AnimatedResult`: both, with every frame stacked in memory ([T, ...] arrays).

:class:`FrameStream` pairs a :class:`ResultStatic` with an iterable of frames so that a
writer can stream a result that never sits in memory whole.

Gaussians are stored **sorted by face** (``gs_face_index`` non-decreasing), so each face's
splats form one contiguous run ``[offset, offset + count)``; the constructors refuse
unsorted input, and :meth:`ResultStatic.sorted` / :meth:`AnimatedResult.sorted` sort it.
Quaternions are wxyz (``pipeline.conventions``). Arrays are numpy: floats become float32,
indices int64.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np

from pipeline.conventions.cameras import PinholeCamera
from pipeline.export.errors import ExportError

SH_C0 = 0.28209479177387814  # degree-0 real SH basis constant: colour = 0.5 + SH_C0 * sh0
QUAT_TOL = 1e-3  # accepted | |q| - 1 | for a "unit" quaternion


def sh0_to_rgb(sh0: np.ndarray) -> np.ndarray:
    """Degree-0 SH coefficients -> RGB (not clipped)."""
    return (0.5 + SH_C0 * np.asarray(sh0, dtype=np.float32)).astype(np.float32)


def rgb_to_sh0(rgb: np.ndarray) -> np.ndarray:
    """RGB -> degree-0 SH coefficients (inverse of :func:`sh0_to_rgb`)."""
    return ((np.asarray(rgb, dtype=np.float32) - 0.5) / SH_C0).astype(np.float32)


def srgb_to_linear(c: np.ndarray) -> np.ndarray:
    """sRGB-encoded colour in [0, 1] -> linear (IEC 61966-2-1)."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    out = np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)
    return out.astype(np.float32)


def linear_to_srgb(c: np.ndarray) -> np.ndarray:
    """Linear colour in [0, 1] -> sRGB-encoded (inverse of :func:`srgb_to_linear`)."""
    c = np.clip(np.asarray(c, dtype=np.float64), 0.0, 1.0)
    out = np.where(c <= 0.0031308, c * 12.92, 1.055 * c ** (1 / 2.4) - 0.055)
    return out.astype(np.float32)


def _array(owner: str, name: str, x: Any, shape: tuple, integer: bool = False) -> np.ndarray:
    """Coerce ``x`` to float32 (or int64) and check its shape; ints in ``shape`` are fixed
    sizes, ``None`` is free. Floats must be finite."""
    if not isinstance(x, np.ndarray):
        if hasattr(x, "detach"):  # a torch tensor: accept it, it is a common caller
            x = x.detach().cpu().numpy()
        else:
            raise ExportError(f"{owner}.{name} must be a numpy array, got {type(x).__name__}")
    if x.dtype == np.bool_ or not np.issubdtype(x.dtype, np.number):
        raise ExportError(f"{owner}.{name} must be numeric, got dtype {x.dtype}")
    if integer and not np.issubdtype(x.dtype, np.integer):
        raise ExportError(f"{owner}.{name} must be an integer array, got dtype {x.dtype}")
    if x.ndim != len(shape) or any(s is not None and s != d for s, d in zip(shape, x.shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise ExportError(f"{owner}.{name} must have shape {want}, got {tuple(x.shape)}")
    if integer:
        return np.ascontiguousarray(x, dtype=np.int64)
    out = np.ascontiguousarray(x, dtype=np.float32)
    if not np.isfinite(out).all():
        bad = int(np.flatnonzero(~np.isfinite(out).reshape(len(out), -1).all(-1))[0])
        raise ExportError(f"{owner}.{name} has NaN or infinite values (first at row {bad})")
    return out


def _check_unit_quats(owner: str, name: str, q: np.ndarray) -> None:
    err = np.abs(np.linalg.norm(q.astype(np.float64), axis=-1) - 1.0)
    if err.size and float(err.max()) > QUAT_TOL:
        idx = np.unravel_index(int(err.argmax()), err.shape)
        raise ExportError(
            f"{owner}.{name} must hold unit quaternions (wxyz); entry {tuple(map(int, idx))} "
            f"has norm {1.0 + float(err.max()):.6g} (tolerance {QUAT_TOL})"
        )


def _check_positive(owner: str, name: str, x: np.ndarray) -> None:
    if x.size and float(x.min()) <= 0:
        raise ExportError(f"{owner}.{name} must be > 0, got min {float(x.min()):.6g}")


def _check_range(owner: str, name: str, x: np.ndarray, lo: float, hi: float) -> None:
    if x.size and (float(x.min()) < lo or float(x.max()) > hi):
        raise ExportError(
            f"{owner}.{name} must lie in [{lo}, {hi}], got [{float(x.min()):.6g}, "
            f"{float(x.max()):.6g}]"
        )


def bounds(a: np.ndarray) -> np.ndarray:
    """Per-column ``[min, max]`` of an [n, C] array as [2, C] (zeros when n = 0).

    Column by column: numpy's ``a.min(0)`` on a narrow [n, 3] array is ~15x slower."""
    a = np.asarray(a)
    a2 = a.reshape(len(a), int(np.prod(a.shape[1:])))
    if not len(a2):
        return np.zeros((2, a2.shape[1]), dtype=a2.dtype)
    cols = range(a2.shape[1])
    return np.array([[a2[:, k].min() for k in cols], [a2[:, k].max() for k in cols]])


def face_sort_order(face_index: np.ndarray) -> np.ndarray:
    """Stable permutation that sorts Gaussians by face: ``sorted = given[order]``."""
    return np.argsort(np.asarray(face_index), kind="stable")


def gaussian_runs(face_index: np.ndarray, n_faces: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-face ``(offsets [F], counts [F])`` into a face-sorted Gaussian list."""
    counts = np.bincount(np.asarray(face_index, dtype=np.int64), minlength=n_faces)
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]) if n_faces else counts
    return offsets.astype(np.int64), counts.astype(np.int64)


@dataclass(frozen=True)
class ResultStatic:
    """The time-invariant part of a result.

    Binding: Gaussian g sits on face ``gs_face_index[g]`` at barycentrics
    ``gs_barycentrics[g]``; ``gs_local_quat_wxyz`` is its rotation relative to the face frame
    (see :func:`pipeline.export.binding.face_frames_wxyz`, the pipeline's face frame with
    columns normal, e1, e2) and ``gs_local_scales`` its (thickness, in-plane s1, in-plane s2)
    standard deviations at rest along those local axes.
    """

    faces: np.ndarray  # int [F, 3]
    vert_colors: np.ndarray  # float32 [V, 3] in [0, 1], sRGB-encoded (as seen in images)
    gs_face_index: np.ndarray  # int [N], non-decreasing
    gs_barycentrics: np.ndarray  # float32 [N, 3], rows sum to 1
    gs_local_quat_wxyz: np.ndarray  # float32 [N, 4], unit
    gs_local_scales: np.ndarray  # float32 [N, 3], > 0
    gs_opacities: np.ndarray  # float32 [N], linear in [0, 1]
    gs_sh0: np.ndarray  # float32 [N, 3] SH degree-0 coefficients
    fps: float
    provenance: dict = field(default_factory=dict)  # JSON-serialisable
    # the input video's camera in the result's world (full source frame), when known
    input_camera: PinholeCamera | None = None

    def __post_init__(self) -> None:
        own = "ResultStatic"
        put = object.__setattr__
        put(self, "faces", _array(own, "faces", self.faces, (None, 3), integer=True))
        put(self, "vert_colors", _array(own, "vert_colors", self.vert_colors, (None, 3)))
        fi = _array(own, "gs_face_index", self.gs_face_index, (None,), integer=True)
        put(self, "gs_face_index", fi)
        N = len(fi)
        for name, shape in (
            ("gs_barycentrics", (N, 3)),
            ("gs_local_quat_wxyz", (N, 4)),
            ("gs_local_scales", (N, 3)),
            ("gs_opacities", (N,)),
            ("gs_sh0", (N, 3)),
        ):
            put(self, name, _array(own, name, getattr(self, name), shape))
        V, F = len(self.vert_colors), len(self.faces)
        if F and (int(self.faces.min()) < 0 or int(self.faces.max()) >= V):
            raise ExportError(
                f"{own}.faces must index vertices in [0, {V}) (V = len(vert_colors)), got "
                f"[{int(self.faces.min())}, {int(self.faces.max())}]"
            )
        if N and (int(fi.min()) < 0 or int(fi.max()) >= F):
            raise ExportError(
                f"{own}.gs_face_index must index faces in [0, {F}), got "
                f"[{int(fi.min())}, {int(fi.max())}]"
            )
        if N > 1 and (np.diff(fi) < 0).any():
            first = int(np.flatnonzero(np.diff(fi) < 0)[0]) + 1
            raise ExportError(
                f"{own}.gs_face_index must be non-decreasing (Gaussians sorted by face); "
                f"entry {first} goes back from face {int(fi[first - 1])} to {int(fi[first])}. "
                "Use ResultStatic.sorted(...) / AnimatedResult.sorted(...)."
            )
        _check_range(own, "vert_colors", self.vert_colors, 0.0, 1.0)
        _check_range(own, "gs_opacities", self.gs_opacities, 0.0, 1.0)
        _check_range(own, "gs_barycentrics", self.gs_barycentrics, -1e-5, 1.0 + 1e-5)
        bsum = self.gs_barycentrics.sum(-1)
        if N and float(np.abs(bsum - 1).max()) > 1e-4:
            raise ExportError(
                f"{own}.gs_barycentrics rows must sum to 1, got sums in "
                f"[{float(bsum.min()):.6g}, {float(bsum.max()):.6g}]"
            )
        _check_unit_quats(own, "gs_local_quat_wxyz", self.gs_local_quat_wxyz)
        _check_positive(own, "gs_local_scales", self.gs_local_scales)
        if not (isinstance(self.fps, int | float) and math.isfinite(self.fps) and self.fps > 0):
            raise ExportError(f"{own}.fps must be a positive finite number, got {self.fps!r}")
        put(self, "fps", float(self.fps))
        if not isinstance(self.provenance, dict):
            raise ExportError(
                f"{own}.provenance must be a dict, got {type(self.provenance).__name__}"
            )
        try:
            json.dumps(self.provenance, allow_nan=False)
        except (TypeError, ValueError) as exc:
            raise ExportError(f"{own}.provenance must be JSON-serialisable: {exc}") from exc
        if self.input_camera is not None and not isinstance(self.input_camera, PinholeCamera):
            raise ExportError(
                f"{own}.input_camera must be a PinholeCamera or None, got "
                f"{type(self.input_camera).__name__}"
            )

    @property
    def n_verts(self) -> int:
        return int(self.vert_colors.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def n_gaussians(self) -> int:
        return int(self.gs_face_index.shape[0])

    def gaussian_runs(self) -> tuple[np.ndarray, np.ndarray]:
        """Per-face ``(offsets [F], counts [F])`` into the Gaussian list."""
        return gaussian_runs(self.gs_face_index, self.n_faces)

    def check_frame(self, frame: ResultFrame, index: int) -> ResultFrame:
        """Raise :class:`ExportError` unless ``frame`` has this result's V and N."""
        if not isinstance(frame, ResultFrame):
            raise ExportError(f"frame {index} must be a ResultFrame, got {type(frame).__name__}")
        V, N = self.n_verts, self.n_gaussians
        for name, want in (
            ("verts", (V, 3)),
            ("gs_positions", (N, 3)),
            ("gs_quats_wxyz", (N, 4)),
            ("gs_scales", (N, 3)),
        ):
            got = getattr(frame, name).shape
            if got != want:
                raise ExportError(f"frame {index}: {name} must have shape {want}, got {got}")
        return frame

    @classmethod
    def sorted(cls, **kwargs: Any) -> tuple[ResultStatic, np.ndarray]:
        """Build from possibly unsorted Gaussians; returns ``(static, order)`` where
        ``order`` must also be applied to every frame (:meth:`ResultFrame.permuted`)."""
        order = face_sort_order(np.asarray(kwargs["gs_face_index"]))
        for name in _STATIC_PER_GAUSSIAN:
            kwargs[name] = np.asarray(kwargs[name])[order]
        return cls(**kwargs), order


_STATIC_PER_GAUSSIAN = (
    "gs_face_index",
    "gs_barycentrics",
    "gs_local_quat_wxyz",
    "gs_local_scales",
    "gs_opacities",
    "gs_sh0",
)
_FRAME_PER_GAUSSIAN = ("gs_positions", "gs_quats_wxyz", "gs_scales")


@dataclass(frozen=True)
class ResultFrame:
    """One frame: mesh vertices and the world-space Gaussians."""

    verts: np.ndarray  # float32 [V, 3]
    gs_positions: np.ndarray  # float32 [N, 3]
    gs_quats_wxyz: np.ndarray  # float32 [N, 4] world orientation, unit
    gs_scales: np.ndarray  # float32 [N, 3] standard deviations, > 0

    def __post_init__(self) -> None:
        own = "ResultFrame"
        put = object.__setattr__
        put(self, "verts", _array(own, "verts", self.verts, (None, 3)))
        pos = _array(own, "gs_positions", self.gs_positions, (None, 3))
        put(self, "gs_positions", pos)
        N = len(pos)
        put(self, "gs_quats_wxyz", _array(own, "gs_quats_wxyz", self.gs_quats_wxyz, (N, 4)))
        put(self, "gs_scales", _array(own, "gs_scales", self.gs_scales, (N, 3)))
        _check_unit_quats(own, "gs_quats_wxyz", self.gs_quats_wxyz)
        _check_positive(own, "gs_scales", self.gs_scales)

    def permuted(self, order: np.ndarray) -> ResultFrame:
        """The same frame with its Gaussians reordered: ``new[i] = old[order[i]]``."""
        return ResultFrame(
            self.verts, self.gs_positions[order], self.gs_quats_wxyz[order], self.gs_scales[order]
        )


@dataclass(frozen=True)
class FrameStream:
    """A result whose frames arrive one at a time (e.g. from a generator).

    ``n_frames`` is optional; when given, a writer checks that exactly that many arrive.
    The iterable is consumed once.
    """

    static: ResultStatic
    frames: Iterable[ResultFrame]
    n_frames: int | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.static, ResultStatic):
            raise ExportError(
                f"FrameStream.static must be a ResultStatic, got {type(self.static).__name__}"
            )
        if self.n_frames is not None and (not isinstance(self.n_frames, int) or self.n_frames < 1):
            raise ExportError(f"FrameStream.n_frames must be a positive int, got {self.n_frames!r}")

    def checked(self) -> Iterator[ResultFrame]:
        """Iterate the frames, checking each against the static part and the count."""
        k = -1
        for k, frame in enumerate(self.frames):
            if self.n_frames is not None and k >= self.n_frames:
                raise ExportError(f"FrameStream yielded more than n_frames={self.n_frames} frames")
            yield self.static.check_frame(frame, k)
        if k < 0:
            raise ExportError("FrameStream yielded no frames")
        if self.n_frames is not None and k + 1 != self.n_frames:
            raise ExportError(f"FrameStream yielded {k + 1} frames, expected {self.n_frames}")


@dataclass(frozen=True)
class AnimatedResult:
    """A whole result in memory: static part plus T stacked frames."""

    faces: np.ndarray  # int32/64 [F, 3]
    verts: np.ndarray  # float32 [T, V, 3] per-frame vertices
    vert_colors: np.ndarray  # float32 [V, 3] in [0, 1]
    gs_face_index: np.ndarray  # int [N], non-decreasing
    gs_barycentrics: np.ndarray  # float32 [N, 3]
    gs_local_quat_wxyz: np.ndarray  # float32 [N, 4] rotation relative to the face frame
    gs_local_scales: np.ndarray  # float32 [N, 3] (thickness, in-plane s1, s2)
    gs_positions: np.ndarray  # float32 [T, N, 3]
    gs_quats_wxyz: np.ndarray  # float32 [T, N, 4] world orientation, unit
    gs_scales: np.ndarray  # float32 [T, N, 3]
    gs_opacities: np.ndarray  # float32 [N] linear 0..1
    gs_sh0: np.ndarray  # float32 [N, 3] SH degree-0 (colour = 0.5 + SH_C0 * sh0)
    fps: float
    provenance: dict = field(default_factory=dict)
    input_camera: PinholeCamera | None = None

    def __post_init__(self) -> None:
        static = ResultStatic(**{n: getattr(self, n) for n in _STATIC_FIELDS})
        put = object.__setattr__
        for n in _STATIC_FIELDS:
            put(self, n, getattr(static, n))
        put(self, "_static", static)
        own = "AnimatedResult"
        V, N = static.n_verts, static.n_gaussians
        verts = _array(own, "verts", self.verts, (None, V, 3))
        T = len(verts)
        if T < 1:
            raise ExportError(f"{own}.verts must hold at least one frame, got shape {verts.shape}")
        put(self, "verts", verts)
        put(self, "gs_positions", _array(own, "gs_positions", self.gs_positions, (T, N, 3)))
        put(self, "gs_quats_wxyz", _array(own, "gs_quats_wxyz", self.gs_quats_wxyz, (T, N, 4)))
        put(self, "gs_scales", _array(own, "gs_scales", self.gs_scales, (T, N, 3)))
        _check_unit_quats(own, "gs_quats_wxyz", self.gs_quats_wxyz)
        _check_positive(own, "gs_scales", self.gs_scales)

    @property
    def static(self) -> ResultStatic:
        return self._static  # type: ignore[attr-defined]

    @property
    def n_frames(self) -> int:
        return int(self.verts.shape[0])

    @property
    def n_verts(self) -> int:
        return self.static.n_verts

    @property
    def n_faces(self) -> int:
        return self.static.n_faces

    @property
    def n_gaussians(self) -> int:
        return self.static.n_gaussians

    def frame(self, t: int) -> ResultFrame:
        if not (isinstance(t, int | np.integer) and 0 <= t < self.n_frames):
            raise ExportError(f"frame index must be an int in [0, {self.n_frames}), got {t!r}")
        return ResultFrame(
            self.verts[t], self.gs_positions[t], self.gs_quats_wxyz[t], self.gs_scales[t]
        )

    def frames(self) -> Iterator[ResultFrame]:
        for t in range(self.n_frames):
            yield self.frame(t)

    def stream(self) -> FrameStream:
        return FrameStream(self.static, self.frames(), self.n_frames)

    @classmethod
    def from_frames(cls, static: ResultStatic, frames: Iterable[ResultFrame]) -> AnimatedResult:
        """Stack streamed frames into one in-memory result."""
        got = list(FrameStream(static, frames).checked())
        return cls(
            **{n: getattr(static, n) for n in _STATIC_FIELDS},
            verts=np.stack([f.verts for f in got]),
            gs_positions=np.stack([f.gs_positions for f in got]),
            gs_quats_wxyz=np.stack([f.gs_quats_wxyz for f in got]),
            gs_scales=np.stack([f.gs_scales for f in got]),
        )

    @classmethod
    def sorted(cls, **kwargs: Any) -> AnimatedResult:
        """Build from possibly unsorted Gaussians, sorting them by face (stable)."""
        order = face_sort_order(np.asarray(kwargs["gs_face_index"]))
        for name in _STATIC_PER_GAUSSIAN:
            kwargs[name] = np.asarray(kwargs[name])[order]
        for name in _FRAME_PER_GAUSSIAN:
            kwargs[name] = np.asarray(kwargs[name])[:, order]
        return cls(**kwargs)


_STATIC_FIELDS = tuple(f.name for f in fields(ResultStatic))


def as_frame_stream(source: AnimatedResult | FrameStream) -> FrameStream:
    """The frames of a whole result, or the stream itself (what the writers consume)."""
    if isinstance(source, AnimatedResult):
        return source.stream()
    if isinstance(source, FrameStream):
        return source
    raise ExportError(
        f"source must be an AnimatedResult or a FrameStream, got {type(source).__name__}"
    )
