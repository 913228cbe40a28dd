"""Result files users can open anywhere: OpenUSD (.usdc/.usdz) with Gaussian splats, GLB,
OBJ/PLY sequences, mp4/PNG previews.

Owns the typed in-memory result (:mod:`~pipeline.export.result`), the face-binding maths
as stored in files (:mod:`~pipeline.export.binding`), the writers and readers
(:mod:`~pipeline.export.usd`, :mod:`~pipeline.export.gltf`, :mod:`~pipeline.export.video`,
:mod:`~pipeline.export.splats` for 3DGS PLY and SPZ) and their checks. The file layout is
documented in docs/results.md.

Import direction: imports ``pipeline.structures``, ``pipeline.conventions`` and
``pipeline.geometry`` (and, lazily inside :func:`turntable_frames`, ``pipeline.render``;
``gsply`` inside :func:`write_splat_spz`);
imported by ``pipeline.stages`` and above. One root exception: :class:`ExportError`.
"""

from pipeline.export.binding import (
    FACE_FRAME_CONVENTION,
    binding_positions,
    face_frames_wxyz,
    frame_gaussians,
    gaussians_at,
    local_quats,
    surface_binding,
    world_quats,
)
from pipeline.export.errors import ExportError, Problem
from pipeline.export.gltf import (
    GlbAnimation,
    WrittenGlb,
    gltf_camera,
    read_glb,
    write_glb,
    write_mesh_sequence,
)
from pipeline.export.result import (
    SH_C0,
    AnimatedResult,
    FrameStream,
    ResultFrame,
    ResultStatic,
    face_sort_order,
    linear_to_srgb,
    rgb_to_sh0,
    sh0_to_rgb,
    srgb_to_linear,
)
from pipeline.export.splats import (
    ply_property_names,
    splat_records,
    write_splat_ply,
    write_splat_sequence,
    write_splat_spz,
)
from pipeline.export.usd import (
    WrittenUsd,
    arkit_problems,
    camera_summary,
    describe_usd,
    open_usd,
    quats_from_vt,
    quats_to_vt,
    read_input_camera,
    read_usd,
    usd_frame_count,
    validate_usd,
    write_usd,
    write_usdz,
    write_usdz_arkit,
)
from pipeline.export.video import (
    png_bytes,
    read_mp4,
    side_by_side,
    to_uint8,
    turntable_frames,
    write_mp4,
    write_png,
)

__all__ = [
    "FACE_FRAME_CONVENTION",
    "SH_C0",
    "AnimatedResult",
    "ExportError",
    "FrameStream",
    "GlbAnimation",
    "Problem",
    "ResultFrame",
    "ResultStatic",
    "WrittenGlb",
    "WrittenUsd",
    "arkit_problems",
    "binding_positions",
    "camera_summary",
    "describe_usd",
    "face_frames_wxyz",
    "face_sort_order",
    "frame_gaussians",
    "gaussians_at",
    "gltf_camera",
    "linear_to_srgb",
    "local_quats",
    "open_usd",
    "ply_property_names",
    "png_bytes",
    "quats_from_vt",
    "quats_to_vt",
    "read_glb",
    "read_input_camera",
    "read_mp4",
    "read_usd",
    "rgb_to_sh0",
    "sh0_to_rgb",
    "side_by_side",
    "splat_records",
    "srgb_to_linear",
    "surface_binding",
    "to_uint8",
    "turntable_frames",
    "usd_frame_count",
    "validate_usd",
    "world_quats",
    "write_glb",
    "write_mesh_sequence",
    "write_mp4",
    "write_png",
    "write_splat_ply",
    "write_splat_sequence",
    "write_splat_spz",
    "write_usd",
    "write_usdz",
    "write_usdz_arkit",
]
