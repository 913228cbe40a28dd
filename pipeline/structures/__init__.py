"""Typed containers (frozen dataclasses) passed between pipeline layers.

Each validates its fields on construction and names the offending field in the error.
This layer imports nothing of ours.
"""

from pipeline.structures.containers import (
    BINDING_BARYCENTRICS,
    DeformationGraph,
    Gaussians,
    StructureError,
    SurfaceGaussians,
    TriMesh,
    VideoFrames,
)

__all__ = [
    "BINDING_BARYCENTRICS",
    "DeformationGraph",
    "Gaussians",
    "StructureError",
    "SurfaceGaussians",
    "TriMesh",
    "VideoFrames",
]
