"""OpenUSD result files: stream a result into ``.usdc``, package ``.usdz``, read it back.

One module per job; every public name is re-exported here, so callers import from
``pipeline.export.usd`` (or ``pipeline.export``):

- :mod:`~pipeline.export.usd.layout`: the file layout (docs/results.md has the
  full table): prim paths, attribute names, ``FORMAT_VERSION``, the conversions to ``Vt``
  arrays (quaternions wxyz <-> USD's xyzw in :func:`quats_to_vt` / :func:`quats_from_vt`)
  and :func:`splat_extent`.
- :mod:`~pipeline.export.usd.write`: :func:`write_usd` (frames streamed into
  ``<stem>.partial<suffix>``, saved every ``save_every`` frames, validated, then renamed)
  and :func:`write_usdz`, :func:`write_usdz_arkit` (the ARKit-safe package without splats).
- :mod:`~pipeline.export.usd.camera`: the input camera as a ``UsdGeom.Camera`` and back.
- :mod:`~pipeline.export.usd.validate`: :func:`validate_usd`, OpenUSD's validators plus our
  layout checks, which live in :mod:`~pipeline.export.usd.checks` (one function per part of
  the layout: root-layer metadata, mesh, binding, splats, time samples, frames, guide points).
- :mod:`~pipeline.export.usd.read`: :func:`open_usd` (lazy frames), :func:`read_usd`,
  :func:`usd_frame_count` and :func:`describe_usd` (a summary without the splat arrays).
"""

from pipeline.export.usd.camera import read_input_camera, write_input_camera
from pipeline.export.usd.layout import (
    ATTR_BARYCENTRICS,
    ATTR_FACE_INDEX,
    ATTR_LOCAL_QUATS,
    ATTR_LOCAL_SCALES,
    EXTENT_SIGMAS,
    FORMAT_VERSION,
    GAUSSIANS_PATH,
    GUIDE_PATH,
    LAYER_DATA_KEY,
    MESH_PATH,
    PRIMVAR_COUNT,
    PRIMVAR_OFFSET,
    REL_MESH,
    ROOT_PATH,
    USD_SUFFIXES,
    quats_from_vt,
    quats_to_vt,
    splat_extent,
)
from pipeline.export.usd.read import (
    camera_summary,
    describe_usd,
    open_usd,
    read_usd,
    usd_frame_count,
)
from pipeline.export.usd.validate import validate_usd
from pipeline.export.usd.write import (
    WrittenUsd,
    arkit_problems,
    write_usd,
    write_usdz,
    write_usdz_arkit,
)

__all__ = [
    "ATTR_BARYCENTRICS",
    "ATTR_FACE_INDEX",
    "ATTR_LOCAL_QUATS",
    "ATTR_LOCAL_SCALES",
    "EXTENT_SIGMAS",
    "FORMAT_VERSION",
    "GAUSSIANS_PATH",
    "GUIDE_PATH",
    "LAYER_DATA_KEY",
    "MESH_PATH",
    "PRIMVAR_COUNT",
    "PRIMVAR_OFFSET",
    "REL_MESH",
    "ROOT_PATH",
    "USD_SUFFIXES",
    "WrittenUsd",
    "arkit_problems",
    "camera_summary",
    "describe_usd",
    "open_usd",
    "quats_from_vt",
    "quats_to_vt",
    "read_input_camera",
    "read_usd",
    "splat_extent",
    "usd_frame_count",
    "validate_usd",
    "write_input_camera",
    "write_usd",
    "write_usdz",
    "write_usdz_arkit",
]
