"""The dynamic stage's fixed part (``pipeline.stages.dynamic``): the deformation graph
(built once, cached), the network's config, and :class:`RestModel`, the rest-pose
quantities computed once (mesh, graph, Gaussian binding, loss weights, the optional learned
rest depth)."""

from __future__ import annotations

import dataclasses
import logging
from pathlib import Path

import torch
from jaxtyping import Float, Int
from torch import Tensor

from pipeline.config import DynamicConfig, layer_config
from pipeline.deform import (
    DeformationNetwork,
    DeformError,
    DeformNetConfig,
    GraphConfig,
    build_deformation_graph,
    deform_surface_gaussians,
    load_graph,
    save_graph,
    skin,
)
from pipeline.deform.gaussians import DeformedGaussians
from pipeline.deform.skinning import SkinnedVertices
from pipeline.geometry.binding import surface_gaussians_to_gaussians
from pipeline.geometry.mesh_ops import unique_edges
from pipeline.losses.arap import ArapWeights, arap_weights
from pipeline.losses.mesh_reg import face_pairs
from pipeline.stages.artifacts import RefineResult
from pipeline.stages.errors import DynamicStageError
from pipeline.structures import DeformationGraph, Gaussians, SurfaceGaussians, TriMesh

log = logging.getLogger("pipeline.stages.dynamic")

GRAPH_NAME = "graph.npz"


def graph_config(cfg: DynamicConfig, seed: int) -> GraphConfig:
    return layer_config(GraphConfig, cfg, {"metric": "graph"}, seed=seed)


def network_config(cfg: DynamicConfig, rest_verts: Tensor) -> DeformNetConfig:
    """Ψ's config from the section; with ``rotation_pivot`` = centre its pivot is the centre
    of ``rest_verts``' bounding box (the refined mesh's)."""
    pivot = None
    if cfg.rotation_pivot == "centre":
        v = rest_verts.detach().float().cpu()
        c = 0.5 * (v.min(0).values + v.max(0).values)
        pivot = (float(c[0]), float(c[1]), float(c[2]))
    return layer_config(DeformNetConfig, cfg, {}, pivot=pivot)


def build_or_load_graph(
    mesh: TriMesh, config: GraphConfig, path: Path
) -> tuple[DeformationGraph, bool]:
    """The cached graph at ``path`` if it was built for this mesh and config, else a new one
    (written to ``path``). Returns (graph, loaded_from_cache)."""
    if path.is_file():
        try:
            return load_graph(path, mesh=mesh, config=config), True
        except DeformError as exc:
            log.info("rebuilding the deformation graph: %s", exc)
    try:
        graph = build_deformation_graph(mesh, config)
    except DeformError as exc:
        raise DynamicStageError(f"cannot build the deformation graph: {exc}") from exc
    save_graph(path, graph, config=config, mesh=mesh)
    return graph, False


class RestModel:
    """Rest-pose quantities computed once: mesh, graph, Gaussian binding, loss weights."""

    def __init__(
        self,
        refine: RefineResult,
        graph: DeformationGraph,
        cfg: DynamicConfig,
        device: torch.device,
    ) -> None:
        mesh, sg = refine.mesh, refine.gaussians
        self.cfg = cfg
        self.mode = cfg.skinning
        self.verts: Float[Tensor, "V 3"] = mesh.verts.detach().float().to(device)
        self.faces: Int[Tensor, "F 3"] = mesh.faces.long().to(device)
        self.graph = DeformationGraph(
            node_positions=graph.node_positions.float().to(device),
            node_vertex=graph.node_vertex.to(device),
            neighbors=graph.neighbors.to(device),
            weights=graph.weights.float().to(device),
            metric=graph.metric,
        )
        self.face_index = sg.face_index.long().to(device)
        self.barycentrics = sg.barycentrics.float().to(device)
        sg_dev = SurfaceGaussians(
            self.face_index,
            self.barycentrics,
            sg.inplane_angle.float().to(device),
            sg.log_scales.float().to(device),
            sg.opacity_logit.float().to(device),
            sg.colors.float().to(device),
            thickness=sg.thickness,
        )
        rest = surface_gaussians_to_gaussians(self.verts, self.faces, sg_dev)
        self.rest_gaussians = Gaussians(
            rest.means.detach(),
            rest.quats_wxyz.detach(),
            rest.scales.detach(),
            rest.opacities.detach(),
            rest.colors.detach().clamp(0.0, 1.0),  # frozen appearance, as exported
        )
        self.arap: ArapWeights | None = None
        if cfg.arap and cfg.w_arap > 0:
            self.arap = arap_weights(self.verts, self.faces, mode=cfg.arap_cotangent).to(device)
        self.pairs = face_pairs(self.faces)
        e = unique_edges(self.faces)
        mean_edge = float((self.verts[e[:, 0]] - self.verts[e[:, 1]]).norm(dim=-1).mean())
        self.mean_edge = mean_edge
        self.nc_scale = (cfg.normal_edge_ref / mean_edge) ** 2 if mean_edge > 0 else 1.0
        self.edges = e.to(device)
        self.rest_edge_len = (self.verts[e[:, 0]] - self.verts[e[:, 1]]).norm(dim=-1)
        # Rest depth along the reference rays (``DynamicConfig.rest_depth``): one offset per
        # node, blended to the vertices with the graph weights, each vertex moving along
        # the ray from the reference camera through it, so frame 0 looks the same.
        # ``rest_depth_scale``: one log-scale of the depth relief instead, about the middle
        # of the mesh's depth range along the same rays (the static stage's inflation guesses
        # a round section; a flat bar is ~2x shallower, and only the motion can tell).
        self.rest_depth: torch.nn.Parameter | None = None
        self.depth_log_scale: torch.nn.Parameter | None = None
        if cfg.rest_depth or cfg.rest_depth_scale:
            from pipeline.conventions import reference_camera

            centre = torch.as_tensor(
                reference_camera(64).position, dtype=torch.float32, device=device
            )
            ray = self.verts - centre
            self.ray_depth = ray.norm(dim=-1)
            self.rays = ray / self.ray_depth[:, None]
            self.depth_mid = 0.5 * (self.ray_depth.min() + self.ray_depth.max())
        if cfg.rest_depth:
            self.rest_depth = torch.nn.Parameter(
                torch.zeros(self.graph.node_positions.shape[0], device=device)
            )
        if cfg.rest_depth_scale:
            self.depth_log_scale = torch.nn.Parameter(torch.zeros((), device=device))

    @property
    def learns_shape(self) -> bool:
        return self.rest_depth is not None or self.depth_log_scale is not None

    def rest_shape(self) -> tuple[Float[Tensor, "V 3"], DeformationGraph]:
        """The rest vertices and graph, with the learned depth offsets applied (computed once
        per step by the caller and passed on: it is differentiable in the offsets)."""
        if not self.learns_shape:
            return self.verts, self.graph
        g = self.graph
        v = self.verts
        if self.rest_depth is not None:
            dv = (g.weights * self.rest_depth[g.neighbors]).sum(-1)
            v = v + dv[:, None] * self.rays
        if self.depth_log_scale is not None:
            d = self.ray_depth
            scaled = self.depth_mid + torch.exp(self.depth_log_scale) * (d - self.depth_mid)
            v = v + (scaled - d)[:, None] * self.rays
        moved = DeformationGraph(
            node_positions=v[g.node_vertex],
            node_vertex=g.node_vertex,
            neighbors=g.neighbors,
            weights=g.weights,
            metric=g.metric,
        )
        return v, moved

    def rest_edge_lengths(self, rest_verts: Tensor) -> Tensor:
        """Edge lengths of ``rest_verts`` (the stored ones while the rest shape is fixed)."""
        if not self.learns_shape:
            return self.rest_edge_len
        e = self.edges
        return (rest_verts[e[:, 0]] - rest_verts[e[:, 1]]).norm(dim=-1)

    def arap_at(self, rest_verts: Tensor) -> ArapWeights | None:
        """The ARAP rest data for ``rest_verts`` (same cotangent weights)."""
        if self.arap is None or not self.learns_shape:
            return self.arap
        i, j = self.arap.edges[:, 0], self.arap.edges[:, 1]
        d = rest_verts[i] - rest_verts[j]
        norm = 2.0 * (self.arap.weights * (d * d).sum(-1)).sum()
        return dataclasses.replace(self.arap, rest_edges=d, normaliser=norm)

    @property
    def n_gaussians(self) -> int:
        return self.rest_gaussians.n

    def deform(
        self,
        net: DeformationNetwork,
        taus: Float[Tensor, " T"],
        shape: tuple[Tensor, DeformationGraph] | None = None,
    ) -> tuple[SkinnedVertices, DeformedGaussians]:
        """Skinned vertices and Gaussians at ``taus``; ``shape`` is ``rest_shape()`` when
        the caller already has it."""
        tf = net(self.graph.node_positions, taus)  # Ψ sees the refined node positions
        verts, graph = shape if shape is not None else self.rest_shape()
        sk = skin(verts, graph, tf, self.mode)
        g = self.rest_gaussians
        dg = deform_surface_gaussians(
            sk, self.faces, self.face_index, self.barycentrics, g.quats_wxyz, g.scales
        )
        return sk, dg

    def frame_gaussians(self, dg: DeformedGaussians, i: int) -> Gaussians:
        g = self.rest_gaussians
        return Gaussians(dg.means[i], dg.quats_wxyz[i], dg.scales[i], g.opacities, g.colors)
