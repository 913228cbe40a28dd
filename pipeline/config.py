"""Pipeline configuration: one pydantic model per stage, two presets, JSON round-trip.

Configs are frozen and forbid unknown keys, so a typo in ``--set`` is an error. Jobs store
them as JSON; ``stage_hash`` feeds the stage manifests so a changed setting re-runs only the
stages it affects (and the ones after them). The ``preprocess`` section and the sections'
base ``_Section`` live in :mod:`pipeline.config_preprocess` and are re-exported here. This
module imports nothing of ours but that one, which imports nothing of ours.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from typing import Any, Literal, TypeVar, get_args

from pydantic import Field, ValidationInfo, field_validator

from pipeline.config_preprocess import PreprocessConfig, _Section

_T = TypeVar("_T")
PresetName = Literal["preview", "paper"]
StageName = Literal["preprocess", "coarse", "refine", "tracks", "dynamic", "export", "evaluate"]
STAGES: tuple[StageName, ...] = get_args(StageName)
# stages a run without an explicit end (``until``) leaves out: ``evaluate`` scores a result
# (batch items, ``dm4d run --until evaluate``); a plain run makes one
OPTIONAL_STAGES: tuple[StageName, ...] = ("evaluate",)
DEFAULT_STAGES: tuple[StageName, ...] = tuple(s for s in STAGES if s not in OPTIONAL_STAGES)


def _unit_interval(v: tuple[float, float] | None, info: ValidationInfo):
    if v is not None and not 0.0 <= v[0] <= v[1] <= 1.0:
        raise ValueError(f"{info.field_name} must satisfy 0 <= low <= high <= 1, got {list(v)}")
    return v


class GuidanceConfig(_Section):
    """The diffusion model behind ``guidance = zero123`` (docs/guidance.md), read only by a
    stage whose guidance is not ``none`` (and then part of that stage's hash)."""

    model_path: str | None = Field(
        None,
        description="local folder of a Zero123-XL or Stable-Zero123 model in the diffusers "
        "layout (docs/guidance.md §1); nothing is ever downloaded",
    )
    embedding: Literal["auto", "zero123", "stable_zero123"] = Field(
        "auto",
        description="camera embedding: zero123 [dpolar, sin daz, cos daz, dradius] or "
        "stable_zero123 [dpolar, sin daz, cos daz, polar of the input view]; auto = "
        "stable_zero123 when the folder's name contains 'stable'",
    )
    precision: Literal["auto", "fp16", "fp32"] = Field(
        "auto", description="model weights: auto = fp16 on CUDA, fp32 on CPU"
    )
    gradient_checkpointing: bool = Field(
        False, description="recompute the VAE encoder in the backward pass (less GPU memory)"
    )
    elevation_range: tuple[float, float] = Field(
        (-10.0, 80.0), description="novel-view elevations, uniform (degrees; the authors' -10..80)"
    )
    azimuth_range: tuple[float, float] = Field(
        (-180.0, 180.0), description="novel-view azimuths, uniform (degrees)"
    )

    @field_validator("elevation_range", "azimuth_range")
    @classmethod
    def _ordered(cls, v: tuple[float, float], info: ValidationInfo) -> tuple[float, float]:
        if not v[0] <= v[1]:
            raise ValueError(f"{info.field_name} must be (low, high) with low <= high")
        if info.field_name == "elevation_range" and not (-90 < v[0] and v[1] < 90):
            raise ValueError("elevation_range must lie inside (-90, 90)")
        return v


class _SdsSettings(_Section):
    """The SDS term's settings, shared by refine and dynamic (used when guidance != none)."""

    w_sds: float = Field(0.1, ge=0, description="weight of the SDS term (paper 0.1)")
    guidance_scale: float = Field(
        3.5, ge=0, le=100, description="classifier-free guidance scale (the authors' 3.5)"
    )
    sds_views: int = Field(4, ge=1, le=64, description="random novel views per step")
    sds_t_range: tuple[float, float] = Field(
        (0.02, 0.2),
        description="diffusion timesteps drawn, as fractions of the model's training steps "
        "(the authors' refine config 0.02-0.2)",
    )
    sds_t_range_end: tuple[float, float] | None = Field(
        None, description="timestep range at the end of the annealing (None = constant)"
    )
    sds_anneal: tuple[float, float] = Field(
        (0.0, 1.0),
        description="fractions of the steps between which the timestep range moves linearly "
        "from sds_t_range to sds_t_range_end",
    )

    _t_ranges = field_validator("sds_t_range", "sds_t_range_end", "sds_anneal")(_unit_interval)


class CoarseConfig(_SdsSettings):
    """Coarse mesh from the reference frame (the SDS settings apply to method=gaussians with
    guidance on; the paper's static-stage weight lambda_SDS^s = 0.1)."""

    method: Literal["inflate", "provided", "gaussians"] = Field(
        "inflate",
        description="inflate the silhouette, load coarse.mesh_path, or the paper's route: "
        "free 3D Gaussians -> SuGaR regularisers -> Poisson mesh (docs/pipeline.md §2.2)",
    )
    mesh_path: str | None = Field(None, description="OBJ/PLY/GLB file for method=provided")
    grid: int = Field(80, ge=16, le=1024, description="marching-cubes cells across the object")
    inflation: float = Field(1.0, gt=0, le=4, description="depth scale of the height field")
    smooth_iters: int = Field(8, ge=0, le=500, description="Taubin smoothing iterations")
    target_faces: int = Field(
        3000, ge=100, le=2_000_000, description="faces after decimation (6 Gaussians each)"
    )
    decimation: Literal["shortest_edge", "qslim"] = Field(
        "shortest_edge",
        description="edge collapse down to target_faces: shortest_edge keeps the edges near "
        "one length (a tube keeps small triangles along its length, so it can bend); qslim "
        "(quadric error) keeps the shape with fewer faces but leaves body-long needle "
        "triangles on cylinders (docs/tracks.md §6)",
    )
    # method = gaussians (pipeline/stages/coarse_gaussians.py)
    guidance: Literal["none", "zero123"] = Field(
        "none",
        description="SDS guidance on novel views of the Gaussians of method=gaussians (none = "
        "reference view only, the unseen back is unconstrained; zero123 needs "
        "guidance.model_path, docs/guidance.md)",
    )
    sds_t_range: tuple[float, float] = Field(
        (0.02, 0.98),
        description="diffusion timesteps drawn at the start, as fractions of the model's "
        "training steps (from scratch: DreamGaussian's 0.02-0.98)",
    )
    sds_t_range_end: tuple[float, float] | None = Field(
        (0.02, 0.5),
        description="timestep range at the end of the annealing: the noise level falls as "
        "the shape settles (None = constant)",
    )
    gs_steps: int = Field(600, ge=0, le=100_000, description="Adam steps (paper 3000)")
    gs_init: int = Field(
        4000, ge=16, le=1_000_000, description="random Gaussians in the bounding sphere at start"
    )
    gs_max: int = Field(
        8000, ge=16, le=10_000_000, description="densification stops adding at this count"
    )
    gs_densify_every: int = Field(
        100, ge=1, le=100_000, description="steps between densify-and-prune rounds (paper 100)"
    )
    gs_densify_until: float = Field(
        0.5,
        ge=0,
        le=1,
        description="fraction of the steps with densification (paper 1500 of 3000); the "
        "SuGaR regularisers run after it",
    )
    gs_densify_fraction: float = Field(
        0.2, gt=0, le=1, description="share of the Gaussians cloned or split per round"
    )
    gs_w_rgb: float = Field(1000.0, ge=0, description="reference RGB L2 weight (paper 1000)")
    gs_w_mask: float = Field(500.0, ge=0, description="reference mask L2 weight (paper 500)")
    gs_w_prior: float = Field(
        100.0,
        ge=0,
        description="weight of a silhouette prior for what one view cannot see (not in the "
        "paper): the front's depth from the inflation height field and a mirrored back "
        "(mask and depth from the opposite view), as inflate assumes; without guidance "
        "nothing else fixes the depth (0 = off)",
    )
    gs_w_entropy: float = Field(
        1.0, ge=0, description="SuGaR binary-opacity (entropy) regulariser weight"
    )
    gs_w_density: float = Field(1.0, ge=0, description="SuGaR density regulariser weight")
    gs_prune_opacity: float = Field(
        0.5, gt=0, lt=1, description="Gaussians below this opacity are dropped before meshing"
    )
    poisson_grid: int = Field(
        64, ge=16, le=512, description="screened-Poisson grid cells across the object"
    )
    backend: Literal["auto", "cpu", "reference", "cuda"] = Field(
        "auto", description="renderer backend of method=gaussians"
    )


class RefineConfig(_SdsSettings):
    """Static SuGaR refinement of the coarse mesh with surface-bound Gaussians."""

    steps: int = Field(200, ge=0, le=100_000, description="Adam steps (paper 2000)")
    guidance: Literal["none", "zero123"] = Field(
        "none",
        description="SDS guidance on random novel views (none = reference view only; zero123 "
        "needs guidance.model_path, docs/guidance.md)",
    )
    w_rgb: float = Field(1000.0, ge=0, description="reference RGB L2 weight (paper 1000)")
    w_mask: float = Field(500.0, ge=0, description="reference mask L2 weight (paper 500)")
    w_normal: float = Field(10.0, ge=0, description="normal consistency weight")
    w_laplacian: float = Field(50.0, ge=0, description="Laplacian smoothing weight")
    laplacian: Literal["uniform", "cot"] = Field("uniform", description="Laplacian weights")
    laplacian_of: Literal["displacement", "position"] = Field(
        "displacement", description="smooth the offset from the coarse mesh, or the positions"
    )
    lr_verts: float = Field(2e-4, ge=0, description="Adam lr of vertex positions (world units)")
    lr_colors: float = Field(0.01, ge=0)
    lr_opacity: float = Field(0.05, ge=0)
    lr_scales: float = Field(0.01, ge=0)
    lr_rotation: float = Field(0.01, ge=0)
    lr_final_factor: float = Field(
        0.1, gt=0, le=1, description="learning rates decay exponentially to this fraction"
    )
    opacity_init: float = Field(0.95, gt=0, lt=1)
    thickness: float = Field(1e-3, gt=0, description="fixed Gaussian thickness (world units)")
    backend: Literal["auto", "cpu", "reference", "cuda"] = Field(
        "auto", description="renderer backend"
    )


class TracksConfig(_Section):
    """2D point tracks from the video (docs/tracks.md): dense OpenCV flow chained into long
    tracks on the object, each seed lifted to the refined surface point it sees."""

    method: Literal["dis", "dis_medium", "rlof", "deepflow", "farneback"] = Field(
        "dis",
        description="dense flow: DIS with fine settings (default, most accurate measured), "
        "DIS MEDIUM preset, RLOF, DeepFlow (slow) or Farneback",
    )
    image: Literal["auto", "chroma", "gray", "chroma_pca"] = Field(
        "auto",
        description="what the flow sees: chroma (normalised chromaticity, blind to shading), "
        "gray, auto (chroma when the object has colour texture, else gray), or chroma_pca "
        "(the chroma on the video's own first principal colour axis, stretched to its range: "
        "no clipping; measured, not the default: docs/tracks.md section 4)",
    )
    stride: int = Field(4, ge=1, le=64, description="seed grid spacing in working pixels")
    erode_px: int = Field(2, ge=0, le=32, description="seeds keep this far inside the mask")
    fb_abs: float = Field(1.0, gt=0, description="forward-backward check threshold (px)")
    fb_rel: float = Field(0.05, ge=0, description="plus this fraction of the step's motion")
    anchor: bool = Field(True, description="drift correction: match each frame to the seed frame")
    anchor_max_px: float = Field(
        3.0, gt=0, description="largest drift correction accepted from the direct match (px)"
    )
    boundary: float = Field(
        1.0,
        ge=0,
        description="stop a track where the flow's squared gradient exceeds 0.01 |flow|^2 + "
        "this (a motion boundary: an occluding edge; 0 = off)",
    )
    reseed: bool = Field(True, description="start new tracks where the mask has none")
    predict: bool = Field(
        True,
        description="start each step's DIS flow from the previous step's flow (a constant-"
        "velocity guess for fast parts; docs/tracks.md §1)",
    )
    fill_background: bool = Field(
        True,
        description="before the flow, paint each frame's background with its nearest "
        "foreground colour (pipeline.tracking.flow.fill_background), so patches at the "
        "silhouette do not see a still backdrop that pulls the flow of a moving edge to zero "
        "(docs/tracks.md §1)",
    )
    revive: bool = Field(
        True, description="re-find lost reference tracks by direct reference-to-frame matches"
    )
    max_tracks: int = Field(20_000, ge=1, le=1_000_000, description="cap on tracks")


class DynamicConfig(_SdsSettings):
    """Dynamic stage (paper §3.3, docs/dynamic.md): appearance frozen, only motion learns.

    Defaults are the CPU ``preview`` values; ``paper`` sets the paper's (see ``_PAPER``).
    Loss terms are normalised so the weights do not depend on mesh resolution: image terms
    are means over pixels (and sampled frames), ARAP is the dimensionless energy of
    ``pipeline.losses.arap``, normal consistency is scaled by (edge_ref / mean rest edge)².
    """

    # deformation graph (built once on the refined mesh, cached in dynamic/graph.npz)
    n_nodes: int = Field(
        256, ge=2, le=100_000, description="control nodes, farthest-point samples (paper 1024)"
    )
    k: int = Field(4, ge=1, le=32, description="node neighbours per vertex (paper 4)")
    graph: Literal["heat", "dijkstra", "euclidean"] = Field(
        "heat",
        description="neighbour metric: geodesic by the heat method (paper), geodesic by "
        "augmented-edge Dijkstra (~10x faster, same neighbours up to near-ties), or "
        "euclidean (the ablation)",
    )
    heat_t_coef: float = Field(
        1.0,
        gt=0,
        le=100,
        description="heat-method diffusion time in mean squared edge lengths (graph = heat)",
    )
    # deformation network Ψ(p, τ)
    width: int = Field(128, ge=8, le=2048, description="MLP width (paper-preset 256)")
    depth: int = Field(4, ge=2, le=16, description="MLP hidden layers (paper-preset 8)")
    skips: tuple[int, ...] = Field(
        (2,), description="hidden layers that re-inject the encoded input (paper-preset (4,))"
    )
    pos_freqs: int = Field(
        6, ge=0, le=16, description="positional-encoding octaves of p (paper-preset 8)"
    )
    time_freqs: int = Field(
        4, ge=0, le=16, description="positional-encoding octaves of τ (paper-preset 6)"
    )
    eta_bias_init: float = Field(
        0.0, ge=-20, le=20, description="initial logit of the rigidity η (0 -> η = 0.5)"
    )
    skinning: Literal["lbs", "dqs", "hybrid"] = Field(
        "hybrid", description="vertex skinning: the paper's adaptive hybrid, or LBS / DQS only"
    )
    # optimisation
    steps: int = Field(600, ge=0, le=100_000, description="Adam steps (paper 2000)")
    frames_per_step: int = Field(
        4, ge=1, le=64, description="frames sampled per step, without replacement (paper 8)"
    )
    lr: float = Field(
        2e-3,
        gt=0,
        le=1,
        description="Adam learning rate of Ψ (paper 3.2e-4 for 2000 steps of 8 frames; the "
        "preview sees ~7x fewer frame-steps, so it starts ~6x higher and decays: motion "
        "along the view axis is learned slowly, docs/tracks.md §5)",
    )
    lr_final_factor: float = Field(
        0.1, gt=0, le=1, description="the rate decays exponentially to this fraction"
    )
    time_warmup: float = Field(
        0.3,
        ge=0,
        le=1,
        description="fraction of the steps over which the sampled time window grows from the "
        "first frames to all of them (a curriculum for large motions; 0 = off)",
    )
    resolution: int | None = Field(
        None, ge=16, le=2048, description="training render side (None = preprocess resolution)"
    )
    backend: Literal["auto", "cpu", "reference", "cuda"] = Field(
        "auto", description="renderer backend"
    )
    torch_threads: int = Field(
        1,
        ge=0,
        le=256,
        description="torch intra-op threads while the stage runs (0 = leave as is); the "
        "per-step tensors are small, so on CPU one thread is faster than two",
    )
    # losses
    guidance: Literal["none", "zero123"] = Field(
        "none",
        description="SDS guidance on novel views of each sampled frame, conditioned on that "
        "frame (none = off; zero123 needs guidance.model_path, docs/guidance.md)",
    )
    guidance_scale: float = Field(
        3.0, ge=0, le=100, description="classifier-free guidance scale (the authors' 3.0)"
    )
    sds_views: int = Field(
        2, ge=1, le=64, description="random novel views per sampled frame (paper 2)"
    )
    sds_t_range: tuple[float, float] = Field(
        (0.02, 0.5),
        description="diffusion timesteps drawn, as fractions of the model's training steps "
        "(the authors' dynamic config 0.02-0.5)",
    )
    w_ref: float = Field(
        1000.0,
        ge=0,
        description="reference RGB L2 weight (paper 5000; the preview lowers it so the tracks "
        "and rigidity, not the colours of sides the reference never saw, decide a turn)",
    )
    w_mask: float = Field(500.0, ge=0, description="reference mask L2 weight (paper 500)")
    w_mask_coarse: float = Field(
        0.0,
        ge=0,
        description="weight of the mask L2 on alpha and mask blurred by Gaussians of 2, 4, .. "
        "2^mask_levels px (pipeline.losses.image.mask_blur_l2; not in the paper; 0 = off): "
        "a silhouette a few pixels off its target is pulled towards it",
    )
    mask_levels: int = Field(
        3,
        ge=1,
        le=6,
        description="blur levels of the coarse mask term (σ = 2^l px at 256 px, "
        "scaled with the render size)",
    )
    arap: bool = Field(True, description="use the ARAP term (ablation switch)")
    w_arap: float = Field(
        50.0,
        ge=0,
        description="ARAP weight (paper: 1-10 by motion amplitude; the preview's 50 makes "
        "foreshortening a turn rather than a squeeze, see docs/tracks.md)",
    )
    arap_cotangent: Literal["clamped", "intrinsic_delaunay"] = Field(
        "clamped", description="rest-pose cotangent weights of the ARAP term"
    )
    w_depth: float = Field(
        0.0,
        ge=0,
        description="weight of a penalty on vertex motion along the reference view axis "
        "(mean squared, in object radii; not in the paper, 0 in both presets): a prior for "
        "the direction a single view cannot see; it fights every turn (0 = off)",
    )
    w_depth_mean: float = Field(
        100.0,
        ge=0,
        description="weight of a penalty on the mean vertex motion along the reference view "
        "axis (squared, in object radii; not in the paper, paper preset 0): one view cannot "
        "tell a whole object moving towards the camera from one growing, so this anchors the "
        "object's depth while leaving its parts free to turn (0 = off)",
    )
    tracks: bool = Field(
        True,
        description="use the 2D track loss (ablation switch; not in the paper, paper preset off)",
    )
    w_track: float = Field(
        2e5,
        ge=0,
        description="weight of the track loss: Huber reprojection error of each lifted surface "
        "point against its track, in units of the image side, confidence-weighted mean over "
        "visible points (independent of image size and track count)",
    )
    relift: bool = Field(
        False,
        description="lift the tracks re-seeded on later frames through the current motion "
        "estimate (at the steps of relift_at), so they constrain the motion too; without it "
        "only the reference frame's tracks do",
    )
    relift_at: tuple[float, ...] = Field(
        (0.35, 0.6, 0.85),
        description="fractions of the steps at which the re-seeded tracks are (re-)lifted "
        "(after the time curriculum has reached every frame)",
    )
    track_huber_px: float = Field(
        1.0, gt=0, description="Huber threshold of the track loss, in pixels at 256 px"
    )
    track_depth_tol: float = Field(
        0.05,
        gt=0,
        description="a tracked point counts as visible when its depth is at most the rendered "
        "depth at its pixel plus this many object radii",
    )
    rest_depth: bool = Field(
        False,
        description="learn the rest shape's depth along the reference camera's rays (one "
        "offset per node, blended to the vertices; frame 0 looks the same): the static "
        "depth is a guess from the silhouette, and the motion in the tracks corrects it",
    )
    rest_depth_scale: bool = Field(
        False,
        description="learn one scale of the rest shape's depth relief along the reference "
        "rays (frame 0 looks the same): the inflated static mesh has a round section, and a "
        "flat part that turns only fits the silhouettes once its depth is right",
    )
    lr_depth_scale: float = Field(
        3e-3, gt=0, le=1, description="Adam learning rate of the depth scale (log units)"
    )
    lr_rest_depth: float = Field(
        1e-3, gt=0, le=1, description="Adam learning rate of the rest-depth offsets (world units)"
    )
    w_rest_depth: float = Field(
        1.0,
        ge=0,
        description="penalty on the rest-depth offsets: mean squared offset in object radii",
    )
    w_strain: float = Field(
        1000.0,
        ge=0,
        description="weight of an edge-strain penalty: mean squared relative change of the "
        "mesh's edge lengths (0 = off, paper preset 0); pushes foreshortening towards "
        "turning, not shrinking",
    )
    rotation_pivot: Literal["centre", "node"] = Field(
        "centre",
        description="what each node's rotation turns: centre = the node about the rest "
        "mesh's centre as well (the paper's F_p v + t_p about the origin, with the origin at "
        "the mesh's centre), so a part turning rigidly is one rotation and one translation "
        "shared by its nodes; node = each node only about itself (a node moves only by its "
        "translation; slower to learn turns, docs/tracks.md session 12)",
    )
    strain_radius: float = Field(
        0.0,
        ge=0,
        le=4,
        description="0: w_strain charges each edge's strain (per-edge); > 0: it charges the "
        "signed strain averaged over a rest-space ball of this radius in object radii "
        "(pipeline.losses.tracks.ball_strain), so a bend's stretch and compression on the "
        "two sides of a part cancel while a squeeze still costs",
    )
    w_volume: float = Field(
        300.0,
        ge=0,
        description="weight of volume preservation: mean squared relative change of the "
        "enclosed volume of each of volume_segments pieces over the sampled frames "
        "(pipeline.losses.volume; not in the paper, paper preset 0): a squeeze loses volume, "
        "a turn or a bend does not, whatever the rest depth (0 = off)",
    )
    volume_segments: int = Field(
        1,
        ge=1,
        le=256,
        description="pieces the volume term keeps separately (k-means of the rest faces; "
        "1 = the whole closed mesh)",
    )
    rigidity_robust: float = Field(
        0.3,
        ge=0,
        le=10,
        description="robust scale of the ARAP and strain terms, as a relative edge change "
        "(0 = quadratic, paper preset 0): above it an edge's cost grows logarithmically, so "
        "a joint's skin or a gap the static mesh closed can stretch a few edges while a "
        "squeeze of many stays costly (docs/tracks.md session 12: limb 0.775 -> 0.867)",
    )
    normal_consistency: bool = Field(True, description="use normal consistency (ablation)")
    w_normal: float = Field(10.0, ge=0, description="normal-consistency weight (paper 10)")
    normal_edge_ref: float = Field(
        0.03,
        gt=0,
        description="edge length (world units) at which normal consistency is taken as is; "
        "other meshes scale it by (normal_edge_ref / mean edge)², since 1 - cos of the "
        "dihedral angle of a smooth surface grows with the edge length squared",
    )

    @field_validator("skips")
    @classmethod
    def _skips_inside(cls, v: tuple[int, ...], info: ValidationInfo) -> tuple[int, ...]:
        depth = info.data.get("depth")
        if depth is not None and any(not 0 < s < depth for s in v):
            raise ValueError(f"skips must lie in (0, depth={depth}), got {list(v)}")
        return tuple(v)


class ExportConfig(_Section):
    """Result files (docs/results.md): result.usdc always, the rest as chosen here."""

    usdz: bool = Field(True, description="also package result.usdz (usdc + poster thumbnail)")
    glb: bool = Field(True, description="also write result.glb (mesh morph targets, no splats)")
    mesh_sequence: Literal["off", "obj", "ply"] = Field(
        "off", description="also write frames/frame_%04d.<fmt>, one mesh file per frame"
    )
    guide_points: bool = Field(
        False, description="add a guide-purpose Points copy of the splat centres (for DCC tools)"
    )
    preview: bool = Field(True, description="write preview.mp4 (reference beside input, turntable)")
    preview_resolution: int = Field(
        256, ge=16, le=2048, description="side of each preview/poster view in pixels"
    )
    turntable_frames: int = Field(
        36, ge=0, le=3600, description="turntable frames at the end of preview.mp4 (0 = none)"
    )
    turntable_elevation: float = Field(
        15.0, gt=-90, lt=90, description="camera elevation of the turntable and poster (degrees)"
    )
    crf: int = Field(20, ge=0, le=51, description="H.264 quality of preview.mp4 (lower = better)")


class EvaluateConfig(_Section):
    """The evaluate stage (docs/evaluation.md): metrics of a result against the input and,
    when ``<job>/truth/`` is there, against ground truth. The learned metrics run only from
    local weights the operator registers; without them they are reported as absent."""

    lpips_path: str | None = Field(
        None,
        description="local LPIPS (AlexNet, v0.1) weights: a folder with lpips_alex.pt, or "
        "alexnet.pth + alex.pth (docs/evaluation.md); None = LPIPS absent",
    )
    clip_path: str | None = Field(
        None,
        description="local CLIP model folder in the Hugging Face layout (CLIPModel + image "
        "processor); None = CLIP score absent",
    )
    fvd_path: str | None = Field(
        None,
        description="local TorchScript video feature model (I3D-like) for FVD, a file or a "
        "folder holding one; None = FVD absent",
    )
    chamfer_samples: int = Field(
        20_000,
        ge=100,
        le=1_000_000,
        description="surface samples per mesh for Chamfer distance and normal consistency",
    )
    backend: Literal["auto", "cpu", "reference", "cuda"] = Field(
        "auto", description="renderer backend of the evaluation renders"
    )


class PipelineConfig(_Section):
    """Everything a job needs to run. ``preset`` records where the defaults came from."""

    preset: PresetName = "preview"
    seed: int = Field(0, ge=0)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    checkpoint_every: int = Field(50, ge=1, description="steps between in-stage checkpoints")
    preprocess: PreprocessConfig = PreprocessConfig()
    coarse: CoarseConfig = CoarseConfig()
    refine: RefineConfig = RefineConfig()
    tracks: TracksConfig = TracksConfig()
    dynamic: DynamicConfig = DynamicConfig()
    export: ExportConfig = ExportConfig()
    evaluate: EvaluateConfig = EvaluateConfig()
    guidance: GuidanceConfig = GuidanceConfig()

    def stage_hash(self, stage: StageName) -> str:
        """Hash of the settings that affect ``stage`` (its section plus the globals)."""
        section = getattr(self, stage).model_dump(mode="json")
        payload = {"seed": self.seed, "stage": stage, "section": section}
        if section.get("guidance", "none") != "none":
            payload["guidance"] = self.guidance.model_dump(mode="json")
        elif isinstance(getattr(self, stage), _SdsSettings):
            for key in _SdsSettings.model_fields:  # unused without guidance: hashes stay
                section.pop(key)
        return hashlib.sha256(json.dumps(payload, sort_keys=True).encode()).hexdigest()[:16]

    def with_overrides(self, assignments: list[str] | dict[str, Any]) -> PipelineConfig:
        """Apply ``section.key=value`` overrides (values parsed as JSON when they parse)."""
        items = assignments.items() if isinstance(assignments, dict) else _parse(assignments)
        data = self.model_dump(mode="json")
        for key, value in items:
            node = data
            parts = key.split(".")
            for p in parts[:-1]:
                if not isinstance(node.get(p), dict):
                    raise ValueError(f"unknown config section {p!r} in {key!r}")
                node = node[p]
            if parts[-1] not in node:
                raise ValueError(f"unknown config key {key!r}")
            node[parts[-1]] = value
        return PipelineConfig.model_validate(data)


def layer_config(
    cls: type[_T], section: _Section, rename: dict[str, str] | None = None, **extra: Any
) -> _T:
    """``cls`` (a library layer's own validated config dataclass) filled from ``section``'s
    fields of the same names (``rename``: dataclass field -> section field; ``extra``: values
    the section does not hold, e.g. the global seed). The section owns the user-facing
    defaults, the dataclass the validation; a dataclass field the section lacks keeps its
    own default."""
    rename = rename or {}
    values: dict[str, Any] = {}
    for f in dataclasses.fields(cls):  # type: ignore[arg-type]
        name = rename.get(f.name, f.name)
        if f.name in extra:
            values[f.name] = extra[f.name]
        elif name in type(section).model_fields:
            value = getattr(section, name)
            values[f.name] = tuple(value) if isinstance(value, list) else value
    return cls(**values)


def settings_schema() -> dict[str, dict[str, Any]]:
    """Every setting's JSON schema, keyed ``section.field`` (globals by bare name), in the
    form ``api_schema/pipeline_settings.json`` stores: the service reads its job options'
    bounds, types and descriptions from that file, never from this module
    (``make schema`` rewrites it; tests/api_schema fails while it is stale)."""
    schema = PipelineConfig.model_json_schema()
    defs = schema.get("$defs", {})
    out: dict[str, dict[str, Any]] = {}
    for name, prop in schema["properties"].items():
        ref = prop.get("$ref", "")
        if ref.startswith("#/$defs/"):
            for field, sub in defs[ref.removeprefix("#/$defs/")]["properties"].items():
                out[f"{name}.{field}"] = {k: v for k, v in sub.items() if k != "title"}
        else:
            out[name] = {k: v for k, v in prop.items() if k != "title"}
    return out


def _parse(assignments: list[str]) -> list[tuple[str, Any]]:
    out = []
    for a in assignments:
        if "=" not in a:
            raise ValueError(f"override must look like key=value, got {a!r}")
        k, v = a.split("=", 1)
        try:
            val: Any = json.loads(v)
        except json.JSONDecodeError:
            val = v
        out.append((k.strip(), val))
    return out


# Preset values that differ from the field defaults above (which are the preview values).
_PAPER: dict[str, Any] = {
    "preset": "paper",
    "preprocess.resolution": 512,
    "preprocess.n_frames": 32,
    "coarse.grid": 192,
    "coarse.target_faces": 20_000,
    "coarse.gs_steps": 3000,
    "coarse.gs_init": 5000,
    "coarse.gs_max": 100_000,
    "coarse.poisson_grid": 128,
    "refine.steps": 2000,
    # The reference implementation's static refine (sugar_static_refine.yaml): constant lrs.
    "refine.lr_verts": 4.8e-4,
    "refine.lr_scales": 5e-3,
    "refine.lr_colors": 1e-3,
    "refine.lr_opacity": 0.02,
    "refine.lr_rotation": 1e-3,
    "refine.lr_final_factor": 1.0,
    "refine.opacity_init": 0.9,
    "dynamic.steps": 2000,
    "dynamic.n_nodes": 1024,
    "dynamic.width": 256,
    "dynamic.depth": 8,
    "dynamic.skips": [4],
    "dynamic.pos_freqs": 8,
    "dynamic.time_freqs": 6,
    "dynamic.frames_per_step": 8,
    "dynamic.lr": 3.2e-4,
    "dynamic.lr_final_factor": 1.0,  # the paper states one rate and no schedule
    "dynamic.time_warmup": 0.0,  # no curriculum in the paper
    "dynamic.w_ref": 5000.0,
    "dynamic.w_arap": 5.0,
    "dynamic.tracks": False,  # not in the paper
    "dynamic.w_strain": 0.0,  # not in the paper
    "dynamic.w_depth_mean": 0.0,  # not in the paper
    "dynamic.w_volume": 0.0,  # not in the paper
    "dynamic.rigidity_robust": 0.0,  # the paper's ARAP is quadratic
}


def preset(name: PresetName = "preview") -> PipelineConfig:
    """The named preset: ``preview`` (CPU-sized) or ``paper`` (the paper's numbers; GPU)."""
    match name:
        case "preview":
            return PipelineConfig()
        case "paper":
            return PipelineConfig().with_overrides(_PAPER)
        case _:
            raise ValueError(f"unknown preset {name!r}; choose 'preview' or 'paper'")
