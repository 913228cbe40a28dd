"""Motion of the Gaussian-mesh model (paper §3.3): deformation graph, network, skinning.

Owns: the deformation graph (nodes by farthest-point sampling, K geodesic neighbours, Sumner
weights, npz cache), the deformation network Ψ(p, τ) -> (R, S, t, η) per node, and the pure
skinning functions (``lbs``, ``dqs``, ``hybrid``, ``skin``) that move vertices and the
surface Gaussians bound to their faces. ``nn.Module`` only holds parameters; algorithms are
functions. Root exception: ``DeformError``.

Imports ``pipeline.geometry``, ``pipeline.structures`` and ``pipeline.conventions`` only;
``pipeline.losses`` and the stages import this package, never the other way round.
"""

from pipeline.deform.errors import DeformError
from pipeline.deform.gaussians import DeformedGaussians, deform_surface_gaussians, gaussian_centres
from pipeline.deform.graph import (
    GraphConfig,
    GraphMetric,
    build_deformation_graph,
    load_graph,
    mesh_digest,
    save_graph,
    sumner_weights,
)
from pipeline.deform.network import DeformationNetwork, DeformNetConfig, positional_encoding
from pipeline.deform.skinning import (
    SkinnedVertices,
    SkinningMode,
    dqs,
    effective_strain,
    hybrid,
    lbs,
    skin,
    vertex_blend,
    vertex_rotation_log,
    vertex_strain,
)
from pipeline.deform.transforms import NodeTransforms, symmetric_from_6

__all__ = [
    "DeformError",
    "DeformNetConfig",
    "DeformationNetwork",
    "DeformedGaussians",
    "GraphConfig",
    "GraphMetric",
    "NodeTransforms",
    "SkinnedVertices",
    "SkinningMode",
    "build_deformation_graph",
    "deform_surface_gaussians",
    "dqs",
    "effective_strain",
    "gaussian_centres",
    "hybrid",
    "lbs",
    "load_graph",
    "mesh_digest",
    "positional_encoding",
    "save_graph",
    "skin",
    "sumner_weights",
    "symmetric_from_6",
    "vertex_blend",
    "vertex_rotation_log",
    "vertex_strain",
]
