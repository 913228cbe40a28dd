"""Deformation graph: control nodes on the mesh and, per vertex, K weighted node neighbours.

Nodes: ``n_nodes`` mesh vertices by seeded farthest-point sampling (all vertices, with a
warning, if the mesh has fewer). Neighbours: the K nearest nodes by the chosen metric
(geodesic by default, see ``pipeline.geometry.geodesic``) plus the (K+1)-th, whose distance
is d_max. Weights (Sumner et al. 2007), in the same metric:

    ŵ_k = (1 - clamp(d_k / d_max, 0, 1))²,   w_k = ŵ_k / Σ_j ŵ_j,

with uniform weights where Σ ŵ vanishes (all K neighbours as far as the (K+1)-th) and the
ratio taken as 0 where d_max is 0 (coincident vertices).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from jaxtyping import Float

from pipeline import fileio
from pipeline.deform.errors import DeformError
from pipeline.geometry.geodesic import nearest_sources
from pipeline.geometry.sampling import farthest_point_sampling
from pipeline.structures import DeformationGraph, TriMesh

GraphMetric = Literal["heat", "dijkstra", "euclidean"]
_METRIC_NAME = {"heat": "geodesic:heat", "dijkstra": "geodesic:dijkstra", "euclidean": "euclidean"}


@dataclass(frozen=True)
class GraphConfig:
    """How the deformation graph is built.

    n_nodes: control nodes (farthest-point samples of the vertices); the paper uses 1024.
    k: node neighbours per vertex (the paper's N_neighbor = 4).
    metric: ``heat`` (geodesic, heat method), ``dijkstra`` (geodesic, augmented edge graph,
        ~10x faster, same neighbours up to near-ties) or ``euclidean`` (the ablation).
    seed: seeds the first farthest-point sample.
    heat_t_coef: heat-method diffusion time in units of mean edge length squared.
    dijkstra_radius_factor: first Dijkstra search radius in node covering radii (speed only).
    """

    n_nodes: int = 1024
    k: int = 4
    metric: GraphMetric = "heat"
    seed: int = 0
    heat_t_coef: float = 1.0
    dijkstra_radius_factor: float = 3.0

    def __post_init__(self) -> None:
        if not isinstance(self.n_nodes, int) or self.n_nodes < 1:
            raise DeformError(f"GraphConfig.n_nodes must be a positive int, got {self.n_nodes!r}")
        if not isinstance(self.k, int) or self.k < 1:
            raise DeformError(f"GraphConfig.k must be a positive int, got {self.k!r}")
        if self.metric not in _METRIC_NAME:
            raise DeformError(
                f"GraphConfig.metric must be one of {sorted(_METRIC_NAME)}, got {self.metric!r}"
            )
        if not self.heat_t_coef > 0 or not self.dijkstra_radius_factor > 0:
            raise DeformError("GraphConfig.heat_t_coef and dijkstra_radius_factor must be > 0")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> GraphConfig:
        return cls(**d)


def sumner_weights(distances: Float[np.ndarray, "V K1"]) -> Float[np.ndarray, "V K"]:
    """Sumner weights from the distances to the K+1 nearest nodes (nearest first)."""
    d = np.asarray(distances, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] < 2:
        raise DeformError(f"distances must have shape (V, K+1) with K >= 1, got {d.shape}")
    if not np.isfinite(d).all() or (d < 0).any():
        raise DeformError("distances must be finite and non-negative")
    dk, dmax = d[:, :-1], d[:, -1:]
    safe = np.where(dmax > 0, dmax, 1.0)
    ratio = np.where(dmax > 0, np.clip(dk / safe, 0.0, 1.0), 0.0)
    w = (1.0 - ratio) ** 2
    s = w.sum(axis=1, keepdims=True)
    K = dk.shape[1]
    return np.where(s > 1e-12, w / np.where(s > 1e-12, s, 1.0), 1.0 / K)


def build_deformation_graph(mesh: TriMesh, config: GraphConfig = GraphConfig()) -> DeformationGraph:
    """Sample nodes, find each vertex's K nearest nodes by ``config.metric``, weight them."""
    if not isinstance(mesh, TriMesh):
        raise DeformError(f"mesh must be a TriMesh, got {type(mesh).__name__}")
    if not isinstance(config, GraphConfig):
        raise DeformError(f"config must be a GraphConfig, got {type(config).__name__}")
    V = mesh.n_verts
    if V < config.k + 1:
        raise DeformError(f"mesh needs at least k + 1 = {config.k + 1} vertices, got {V}")
    verts = mesh.verts.detach().cpu().double().numpy()
    faces = mesh.faces.detach().cpu().numpy()
    nodes = farthest_point_sampling(verts, config.n_nodes, seed=config.seed)
    if len(nodes) < config.k + 1:
        raise DeformError(f"need at least k + 1 = {config.k + 1} nodes, got {len(nodes)}")
    near = nearest_sources(
        verts,
        faces,
        nodes,
        config.k + 1,
        backend=config.metric,
        heat_t_coef=config.heat_t_coef,
        dijkstra_radius_factor=config.dijkstra_radius_factor,
    )
    w = sumner_weights(near.distance)
    dtype, device = mesh.verts.dtype, mesh.verts.device
    return DeformationGraph(
        node_positions=mesh.verts.detach()[torch.as_tensor(nodes, device=device)].clone(),
        node_vertex=torch.as_tensor(nodes, dtype=torch.long, device=device),
        neighbors=torch.as_tensor(near.index[:, : config.k], dtype=torch.long, device=device),
        weights=torch.as_tensor(w, dtype=dtype, device=device),
        metric=_METRIC_NAME[config.metric],
    )


def mesh_digest(mesh: TriMesh) -> str:
    """Short hash of a mesh's vertices (float32) and faces, to key a cached graph."""
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.verts.detach().cpu().float().numpy()).tobytes())
    h.update(np.ascontiguousarray(mesh.faces.detach().cpu().numpy().astype(np.int64)).tobytes())
    return h.hexdigest()[:16]


def save_graph(
    path: str | Path,
    graph: DeformationGraph,
    *,
    config: GraphConfig | None = None,
    mesh: TriMesh | None = None,
) -> Path:
    """Write the graph to ``path`` (.npz) atomically; optionally record config + mesh hash."""
    path = Path(path)
    meta = {
        "metric": graph.metric,
        "config": config.to_dict() if config is not None else None,
        "mesh_digest": mesh_digest(mesh) if mesh is not None else None,
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    with fileio.atomic_path(path) as tmp:
        np.savez(
            tmp,
            node_positions=graph.node_positions.detach().cpu().numpy(),
            node_vertex=graph.node_vertex.detach().cpu().numpy(),
            neighbors=graph.neighbors.detach().cpu().numpy(),
            weights=graph.weights.detach().cpu().numpy(),
            meta=np.array(json.dumps(meta)),
        )
    return path


def load_graph(
    path: str | Path, *, mesh: TriMesh | None = None, config: GraphConfig | None = None
) -> DeformationGraph:
    """Read a graph written by ``save_graph``.

    With ``mesh`` (and/or ``config``) given, a graph saved for another mesh (or config)
    raises ``DeformError``, so a stale cache is never used silently.
    """
    path = Path(path)
    if not path.is_file():
        raise DeformError(f"no deformation graph at {path}")
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"]))
        arrays = {k: z[k] for k in ("node_positions", "node_vertex", "neighbors", "weights")}
    if mesh is not None and meta.get("mesh_digest") != mesh_digest(mesh):
        raise DeformError(f"graph at {path} was built for another mesh")
    if config is not None and meta.get("config") != config.to_dict():
        raise DeformError(
            f"graph at {path} was built with config {meta.get('config')}, want {config.to_dict()}"
        )
    return DeformationGraph(
        node_positions=torch.from_numpy(arrays["node_positions"]),
        node_vertex=torch.from_numpy(arrays["node_vertex"]).long(),
        neighbors=torch.from_numpy(arrays["neighbors"]).long(),
        weights=torch.from_numpy(arrays["weights"]),
        metric=str(meta["metric"]),
    )
