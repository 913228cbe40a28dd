"""Triangle mesh, video frames + masks, Gaussians, surface-bound Gaussians, deformation graph.

Axis glossary: V vertices, F faces, N Gaussians, P control nodes, K neighbours, T frames,
H W pixels. Containers hold torch tensors (geometry) or numpy arrays (images).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np
import torch
from jaxtyping import Float, Int
from torch import Tensor


class StructureError(ValueError):
    """A container was built with a field of the wrong type, shape, dtype or value."""


def _shape(x) -> tuple:
    return tuple(x.shape)


def _need_tensor(owner: str, name: str, x, shape: tuple, floating: bool = True) -> None:
    """shape uses ints for fixed sizes and strings for sizes shared across fields."""
    if not isinstance(x, Tensor):
        raise StructureError(f"{owner}.{name} must be a torch.Tensor, got {type(x).__name__}")
    if floating and not x.is_floating_point():
        raise StructureError(f"{owner}.{name} must be floating point, got {x.dtype}")
    if not floating and x.dtype not in (torch.int32, torch.int64):
        raise StructureError(f"{owner}.{name} must be int32 or int64, got {x.dtype}")
    if x.ndim != len(shape) or any(isinstance(s, int) and s != d for s, d in zip(shape, x.shape)):
        want = "(" + ", ".join(str(s) for s in shape) + ")"
        raise StructureError(f"{owner}.{name} must have shape {want}, got {_shape(x)}")
    if floating and not torch.isfinite(x).all():
        raise StructureError(f"{owner}.{name} contains NaN or infinite values")


def _same(owner: str, sizes: dict[str, list[tuple[str, int]]]) -> None:
    for sym, seen in sizes.items():
        vals = {v for _, v in seen}
        if len(vals) > 1:
            desc = ", ".join(f"{n}: {v}" for n, v in seen)
            raise StructureError(f"{owner}: fields disagree on size {sym} ({desc})")


def _collect(owner: str, spec: dict[str, tuple], obj) -> None:
    sizes: dict[str, list[tuple[str, int]]] = {}
    for name, shape in spec.items():
        x = getattr(obj, name)
        for s, d in zip(shape, x.shape):
            if isinstance(s, str):
                sizes.setdefault(s, []).append((name, int(d)))
    _same(owner, sizes)


@dataclass(frozen=True)
class TriMesh:
    """Triangle mesh with optional per-vertex RGB colours in [0, 1]."""

    verts: Float[Tensor, "V 3"]
    faces: Int[Tensor, "F 3"]
    vert_colors: Float[Tensor, "V 3"] | None = None

    def __post_init__(self) -> None:
        _need_tensor("TriMesh", "verts", self.verts, ("V", 3))
        _need_tensor("TriMesh", "faces", self.faces, ("F", 3), floating=False)
        if self.faces.numel() and (
            int(self.faces.min()) < 0 or int(self.faces.max()) >= self.verts.shape[0]
        ):
            raise StructureError(
                f"TriMesh.faces indexes vertices outside [0, {self.verts.shape[0]}): "
                f"min {int(self.faces.min())}, max {int(self.faces.max())}"
            )
        if self.vert_colors is not None:
            _need_tensor("TriMesh", "vert_colors", self.vert_colors, (self.verts.shape[0], 3))

    @property
    def n_verts(self) -> int:
        return int(self.verts.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    def face_normals(self, verts: Tensor | None = None) -> Float[Tensor, "F 3"]:
        v = self.verts if verts is None else verts
        a, b, c = (v[self.faces[:, i]] for i in range(3))
        n = torch.cross(b - a, c - a, dim=-1)
        return n / n.norm(dim=-1, keepdim=True).clamp_min(1e-20)

    def with_verts(self, verts: Tensor) -> TriMesh:
        return TriMesh(verts, self.faces, self.vert_colors)


@dataclass(frozen=True)
class VideoFrames:
    """T frames of RGB (composited, straight colour) with masks and their times."""

    rgb: np.ndarray  # float32 [T, H, W, 3] in [0, 1]
    masks: np.ndarray  # float32 [T, H, W] in [0, 1]
    fps: float
    times: np.ndarray | None = None  # float32 [T]; default i / (T - 1)

    def __post_init__(self) -> None:
        for name, arr, nd in (("rgb", self.rgb, 4), ("masks", self.masks, 3)):
            if not isinstance(arr, np.ndarray):
                raise StructureError(
                    f"VideoFrames.{name} must be a numpy array, got {type(arr).__name__}"
                )
            if arr.dtype != np.float32:
                raise StructureError(f"VideoFrames.{name} must be float32, got {arr.dtype}")
            if arr.ndim != nd:
                raise StructureError(f"VideoFrames.{name} must have {nd} dims, got {arr.shape}")
        if self.rgb.shape[-1] != 3:
            raise StructureError(f"VideoFrames.rgb must be [T, H, W, 3], got {self.rgb.shape}")
        if self.rgb.shape[:3] != self.masks.shape:
            raise StructureError(
                f"VideoFrames.masks shape {self.masks.shape} does not match rgb "
                f"{self.rgb.shape[:3]}"
            )
        if self.rgb.shape[0] < 1:
            raise StructureError("VideoFrames.rgb must hold at least one frame")
        if not (self.fps > 0 and np.isfinite(self.fps)):
            raise StructureError(f"VideoFrames.fps must be positive, got {self.fps!r}")
        if self.times is None:
            T = self.rgb.shape[0]
            t = np.zeros(1) if T == 1 else np.arange(T) / (T - 1)
            object.__setattr__(self, "times", t.astype(np.float32))
        elif self.times.shape != (self.rgb.shape[0],):
            raise StructureError(
                f"VideoFrames.times must have shape ({self.rgb.shape[0]},), got {self.times.shape}"
            )

    @property
    def n_frames(self) -> int:
        return int(self.rgb.shape[0])

    @property
    def resolution(self) -> tuple[int, int]:
        """(width, height)."""
        return int(self.rgb.shape[2]), int(self.rgb.shape[1])


@dataclass(frozen=True)
class Gaussians:
    """Free 3D Gaussians, the renderer's input. Activated values (not logits)."""

    means: Float[Tensor, "N 3"]
    quats_wxyz: Float[Tensor, "N 4"]
    scales: Float[Tensor, "N 3"]  # standard deviations along the local axes, > 0
    opacities: Float[Tensor, " N"]  # in [0, 1]
    colors: Float[Tensor, "N C"]

    def __post_init__(self) -> None:
        spec = {
            "means": ("N", 3),
            "quats_wxyz": ("N", 4),
            "scales": ("N", 3),
            "opacities": ("N",),
            "colors": ("N", "C"),
        }
        for name, shape in spec.items():
            _need_tensor("Gaussians", name, getattr(self, name), shape)
        _collect("Gaussians", spec, self)
        devices = {getattr(self, f.name).device for f in fields(self)}
        if len(devices) > 1:
            raise StructureError(f"Gaussians fields are on different devices: {devices}")
        dtypes = {getattr(self, f.name).dtype for f in fields(self)}
        if len(dtypes) > 1:
            raise StructureError(f"Gaussians fields have different dtypes: {dtypes}")

    @property
    def n(self) -> int:
        return int(self.means.shape[0])


# The SuGaR binding: 6 Gaussians per face at fixed barycentric coordinates.
BINDING_BARYCENTRICS = np.array(
    [
        [2 / 3, 1 / 6, 1 / 6],
        [1 / 6, 2 / 3, 1 / 6],
        [1 / 6, 1 / 6, 2 / 3],
        [1 / 6, 5 / 12, 5 / 12],
        [5 / 12, 1 / 6, 5 / 12],
        [5 / 12, 5 / 12, 1 / 6],
    ],
    dtype=np.float64,
)


@dataclass(frozen=True)
class SurfaceGaussians:
    """Gaussians bound to mesh faces (SuGaR): positions follow the mesh.

    Gaussian g lives on face ``face_index[g]`` at barycentrics ``barycentrics[g]``. Its frame
    is the face frame (normal + in-plane axes) rotated in-plane by ``inplane_angle``; it has
    two in-plane log-scales and a fixed thickness along the normal.
    """

    face_index: Int[Tensor, " N"]
    barycentrics: Float[Tensor, "N 3"]
    inplane_angle: Float[Tensor, " N"]
    log_scales: Float[Tensor, "N 2"]
    opacity_logit: Float[Tensor, " N"]
    colors: Float[Tensor, "N C"]
    thickness: float = 1e-3

    def __post_init__(self) -> None:
        _need_tensor("SurfaceGaussians", "face_index", self.face_index, ("N",), floating=False)
        spec = {
            "face_index": ("N",),
            "barycentrics": ("N", 3),
            "inplane_angle": ("N",),
            "log_scales": ("N", 2),
            "opacity_logit": ("N",),
            "colors": ("N", "C"),
        }
        for name, shape in spec.items():
            if name != "face_index":
                _need_tensor("SurfaceGaussians", name, getattr(self, name), shape)
        _collect("SurfaceGaussians", spec, self)
        if not self.thickness > 0:
            raise StructureError(f"SurfaceGaussians.thickness must be > 0, got {self.thickness}")

    @property
    def n(self) -> int:
        return int(self.face_index.shape[0])


@dataclass(frozen=True)
class DeformationGraph:
    """Control nodes and, per vertex, K node neighbours with normalised weights."""

    node_positions: Float[Tensor, "P 3"]
    node_vertex: Int[Tensor, " P"]  # the mesh vertex each node sits on
    neighbors: Int[Tensor, "V K"]
    weights: Float[Tensor, "V K"]
    metric: str = "geodesic"

    def __post_init__(self) -> None:
        _need_tensor("DeformationGraph", "node_positions", self.node_positions, ("P", 3))
        _need_tensor("DeformationGraph", "node_vertex", self.node_vertex, ("P",), floating=False)
        _need_tensor("DeformationGraph", "neighbors", self.neighbors, ("V", "K"), floating=False)
        _need_tensor("DeformationGraph", "weights", self.weights, ("V", "K"))
        spec = {"node_positions": ("P", 3), "node_vertex": ("P",)}
        _collect("DeformationGraph", spec, self)
        if self.weights.shape != self.neighbors.shape:
            raise StructureError(
                f"DeformationGraph.weights shape {_shape(self.weights)} must equal "
                f"neighbors shape {_shape(self.neighbors)}"
            )
        P = self.node_positions.shape[0]
        if self.neighbors.numel() and (
            int(self.neighbors.min()) < 0 or int(self.neighbors.max()) >= P
        ):
            raise StructureError(f"DeformationGraph.neighbors must index nodes in [0, {P})")
        if self.weights.numel() and (self.weights < 0).any():
            raise StructureError("DeformationGraph.weights must be non-negative")
        if self.weights.numel():
            s = self.weights.sum(-1)
            if not torch.allclose(s, torch.ones_like(s), atol=1e-4):
                raise StructureError("DeformationGraph.weights must sum to 1 per vertex")

    @property
    def n_nodes(self) -> int:
        return int(self.node_positions.shape[0])

    @property
    def k(self) -> int:
        return int(self.neighbors.shape[1])
