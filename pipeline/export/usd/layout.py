"""The layout of a dm4d OpenUSD result: prim paths, attribute names, conversions to ``Vt``.

Layout (docs/results.md has the full table):

- stage: defaultPrim ``/Result``, upAxis Y, metersPerUnit 1, timeCodesPerSecond =
  framesPerSecond = fps, time codes 0 .. T-1 (frame i at time code i); provenance in the root
  layer's ``customLayerData["dm4d"]``.
- ``/Result`` (Xform, kind component).
- ``/Result/Mesh`` (Mesh, subdivisionScheme none): time-sampled points, normals (vertex)
  and extent; vertex ``primvars:displayColor`` (linear, converted from the sRGB
  ``vert_colors``); uniform ``primvars:gs:gaussianOffset`` /
  ``primvars:gs:gaussianCount`` into the splat list.
- ``/Result/Gaussians`` (ParticleField3DGaussianSplat): time-sampled positions,
  orientations, scales, extent; static opacities and SH (degree 0); the binding as custom
  ``dm4d:binding:*`` attributes and the ``dm4d:binding:mesh`` relationship.
- ``/Result/GaussianCentres`` (Points, purpose guide), only when asked for.
- ``/Result/Materials/VertexColor`` (Material): a UsdPreviewSurface whose diffuseColor is
  a ``UsdPrimvarReader_float3`` of ``displayColor``, bound to the mesh.
- ``/Result/InputCamera`` (Camera): the input video's camera, when the result knows it
  (:mod:`pipeline.export.usd.camera`).

Every time-sampled attribute also has frame 0 as its default value, so ``Get()`` at the
default time code gives the first frame.

Quaternions are wxyz everywhere in dm4d; the one conversion to USD's numpy layout
(``Vt.QuatfArray.FromNumpy`` takes xyzw) lives in :func:`quats_to_vt` / :func:`quats_from_vt`.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from pipeline.export.errors import ExportError
from pipeline.export.result import bounds

FORMAT_VERSION = 1
ROOT_PATH = "/Result"
MESH_PATH = "/Result/Mesh"
GAUSSIANS_PATH = "/Result/Gaussians"
GUIDE_PATH = "/Result/GaussianCentres"
MATERIALS_PATH = "/Result/Materials"
MATERIAL_PATH = "/Result/Materials/VertexColor"
SURFACE_SHADER_PATH = "/Result/Materials/VertexColor/PreviewSurface"
COLOR_READER_PATH = "/Result/Materials/VertexColor/DisplayColor"
INPUT_CAMERA_PATH = "/Result/InputCamera"
ATTR_IMAGE_WIDTH = "dm4d:imageWidth"
ATTR_IMAGE_HEIGHT = "dm4d:imageHeight"
PRIMVAR_OFFSET = "gs:gaussianOffset"
PRIMVAR_COUNT = "gs:gaussianCount"
ATTR_FACE_INDEX = "dm4d:binding:faceIndex"
ATTR_BARYCENTRICS = "dm4d:binding:barycentrics"
ATTR_LOCAL_QUATS = "dm4d:binding:localOrientations"
ATTR_LOCAL_SCALES = "dm4d:binding:localScales"
REL_MESH = "dm4d:binding:mesh"
LAYER_DATA_KEY = "dm4d"
EXTENT_SIGMAS = 3.0  # splat extent: centres +- 3 standard deviations of the largest axis
USD_SUFFIXES = (".usdc", ".usd")


def quats_to_vt(q_wxyz: np.ndarray) -> Any:
    """wxyz [N, 4] -> ``Vt.QuatfArray`` (whose numpy layout is xyzw)."""
    from pxr import Vt

    q = np.asarray(q_wxyz, dtype=np.float32)
    if q.ndim != 2 or q.shape[1] != 4:
        raise ExportError(f"q_wxyz must have shape (N, 4), got {q.shape}")
    return Vt.QuatfArray.FromNumpy(np.ascontiguousarray(q[:, [1, 2, 3, 0]]))


def quats_from_vt(arr: Any) -> np.ndarray:
    """``Vt.QuatfArray`` -> wxyz float32 [N, 4]."""
    q = np.asarray(arr, dtype=np.float32).reshape(-1, 4)
    return np.ascontiguousarray(q[:, [3, 0, 1, 2]])


def _vec3(x: np.ndarray) -> Any:
    from pxr import Vt

    return Vt.Vec3fArray.FromNumpy(np.ascontiguousarray(x, dtype=np.float32))


def _ints(x: np.ndarray) -> Any:
    from pxr import Vt

    x = np.asarray(x)
    if x.size and (int(x.max()) > np.iinfo(np.int32).max or int(x.min()) < 0):
        raise ExportError(f"index array out of int32 range: [{int(x.min())}, {int(x.max())}]")
    return Vt.IntArray.FromNumpy(np.ascontiguousarray(x, dtype=np.int32))


def _float_array(x: np.ndarray) -> Any:
    from pxr import Vt

    return Vt.FloatArray.FromNumpy(np.ascontiguousarray(x, dtype=np.float32))


def _get_array(attr: Any, t: Any = None) -> np.ndarray | None:
    """The authored value of ``attr`` (at time code ``t``) as numpy, or None."""
    if not attr or not attr.HasAuthoredValue():
        return None
    v = attr.Get() if t is None else attr.Get(t)
    return None if v is None else np.asarray(v)


def _to_layer_data(value: Any) -> Any:
    """JSON value -> something a usdc VtDictionary can hold (lists become typed arrays or,
    when mixed, their JSON text). The exact provenance also travels as JSON text."""
    from pxr import Vt

    if isinstance(value, dict):
        return {str(k): _to_layer_data(v) for k, v in value.items() if v is not None}
    if isinstance(value, bool | str | float):
        return value
    if isinstance(value, int):
        return value if -(2**63) <= value < 2**63 else str(value)
    if isinstance(value, list | tuple):
        if all(isinstance(v, str) for v in value):
            return Vt.StringArray(list(value))
        if all(isinstance(v, bool) for v in value) and value:
            return Vt.BoolArray(list(value))
        if all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            return Vt.DoubleArray([float(v) for v in value])
        return json.dumps(value)
    return json.dumps(value)


def splat_extent(positions: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """[2, 3] box holding every centre +- ``EXTENT_SIGMAS`` x its largest std."""
    r = EXTENT_SIGMAS * np.maximum(np.maximum(scales[:, 0], scales[:, 1]), scales[:, 2])
    lo, hi = bounds(positions - r[:, None])[0], bounds(positions + r[:, None])[1]
    return np.stack([lo, hi]).astype(np.float32)
