"""OpenUSD result files: stream a result into ``.usdc``, package ``.usdz``, read it back.

Layout (DESIGN.md §6; docs/results.md has the full table):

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

Frames are written into ``<stem>.partial<suffix>`` and saved every ``save_every`` frames
(usdc saves incrementally, so memory stays bounded), checked with :func:`validate_usd`,
then renamed onto the final name. Quaternions are wxyz everywhere in dm4d; the one
conversion to USD's numpy layout (``Vt.QuatfArray.FromNumpy`` takes xyzw) lives in
:func:`quats_to_vt` / :func:`quats_from_vt`.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from pipeline import fileio
from pipeline.export.binding import FACE_FRAME_CONVENTION
from pipeline.export.errors import ExportError, Problem
from pipeline.export.result import (
    AnimatedResult,
    FrameStream,
    ResultFrame,
    ResultStatic,
    as_frame_stream,
    bounds,
    linear_to_srgb,
    srgb_to_linear,
)
from pipeline.geometry.mesh_ops import vertex_normals

log = logging.getLogger(__name__)

FORMAT_VERSION = 1
ROOT_PATH = "/Result"
MESH_PATH = "/Result/Mesh"
GAUSSIANS_PATH = "/Result/Gaussians"
GUIDE_PATH = "/Result/GaussianCentres"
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


@dataclass(frozen=True)
class WrittenUsd:
    """What :func:`write_usd` produced."""

    path: Path
    n_frames: int
    size_bytes: int
    seconds: float
    thumbnail: Path | None
    warnings: tuple[Problem, ...]


def _partial_path(path: Path) -> Path:
    return fileio.partial_path(path)


def _png_bytes(thumbnail: bytes | str | Path) -> bytes:
    data = Path(thumbnail).read_bytes() if isinstance(thumbnail, str | Path) else thumbnail
    if not isinstance(data, bytes) or not data.startswith(b"\x89PNG\r\n\x1a\n"):
        raise ExportError("thumbnail must be PNG bytes or the path of a PNG file")
    return data


class _Writer:
    """Holds the stage and attribute handles while frames stream in."""

    def __init__(self, path: Path, static: ResultStatic, guide_points: bool, thumb: str | None):
        from pxr import Kind, Sdf, Usd, UsdGeom, UsdMedia, UsdVol

        self.static = static
        self.faces_t = torch.from_numpy(static.faces)
        held = Sdf.Layer.Find(str(path))
        if held is not None:
            # an earlier failed write in this process still holds the layer (e.g. through a
            # traceback); CreateNew would refuse, so empty and reuse it
            held.Clear()
            stage = Usd.Stage.Open(held)
        else:
            stage = Usd.Stage.CreateNew(str(path))
        if stage is None:
            raise ExportError(f"could not create a USD stage at {path}")
        self.stage = stage
        UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
        UsdGeom.SetStageMetersPerUnit(stage, 1.0)
        stage.SetTimeCodesPerSecond(static.fps)
        stage.SetFramesPerSecond(static.fps)
        stage.SetStartTimeCode(0)
        stage.SetEndTimeCode(0)

        root = UsdGeom.Xform.Define(stage, ROOT_PATH)
        stage.SetDefaultPrim(root.GetPrim())
        Usd.ModelAPI(root.GetPrim()).SetKind(Kind.Tokens.component)
        if thumb is not None:
            previews = UsdMedia.AssetPreviewsAPI.Apply(root.GetPrim())
            previews.SetDefaultThumbnails(
                UsdMedia.AssetPreviewsAPI.Thumbnails(Sdf.AssetPath(thumb))
            )

        # mesh
        mesh = UsdGeom.Mesh.Define(stage, MESH_PATH)
        mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
        mesh.CreateOrientationAttr(UsdGeom.Tokens.rightHanded)
        mesh.CreateFaceVertexCountsAttr(_ints(np.full(static.n_faces, 3)))
        mesh.CreateFaceVertexIndicesAttr(_ints(static.faces.reshape(-1)))
        mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
        color = mesh.CreateDisplayColorPrimvar(UsdGeom.Tokens.vertex)
        color.Set(_vec3(srgb_to_linear(static.vert_colors)))  # USD colours are linear
        offsets, counts = static.gaussian_runs()
        pv = UsdGeom.PrimvarsAPI(mesh.GetPrim())
        for name, arr, doc in (
            (PRIMVAR_OFFSET, offsets, "index of the face's first Gaussian in /Result/Gaussians"),
            (PRIMVAR_COUNT, counts, "number of Gaussians bound to the face"),
        ):
            var = pv.CreatePrimvar(name, Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.uniform)
            var.Set(_ints(arr))
            var.GetAttr().SetDocumentation(doc)
        self.points = mesh.CreatePointsAttr()
        self.normals = mesh.CreateNormalsAttr()
        self.mesh_extent = mesh.CreateExtentAttr()

        # Gaussians
        gs = UsdVol.ParticleField3DGaussianSplat.Define(stage, GAUSSIANS_PATH)
        gs.CreateOpacitiesAttr().Set(
            _float_array(static.gs_opacities),
        )
        gs.CreateRadianceSphericalHarmonicsDegreeAttr().Set(0)
        gs.CreateRadianceSphericalHarmonicsCoefficientsAttr().Set(_vec3(static.gs_sh0))
        prim = gs.GetPrim()
        for name, type_name, value, doc in (
            (
                ATTR_FACE_INDEX,
                Sdf.ValueTypeNames.IntArray,
                _ints(static.gs_face_index),
                "face of /Result/Mesh each Gaussian is bound to (sorted, non-decreasing)",
            ),
            (
                ATTR_BARYCENTRICS,
                Sdf.ValueTypeNames.Float3Array,
                _vec3(static.gs_barycentrics),
                "barycentric coordinates of each centre in its face: position(t) = "
                "sum_k b_k * points(t)[faceVertexIndices[3 f + k]]",
            ),
            (
                ATTR_LOCAL_QUATS,
                Sdf.ValueTypeNames.QuatfArray,
                quats_to_vt(static.gs_local_quat_wxyz),
                "rotation relative to the face frame (" + FACE_FRAME_CONVENTION + ")",
            ),
            (
                ATTR_LOCAL_SCALES,
                Sdf.ValueTypeNames.Float3Array,
                _vec3(static.gs_local_scales),
                "standard deviations at rest along the local axes (normal, e1, e2): "
                "thickness, in-plane s1, in-plane s2",
            ),
        ):
            attr = prim.CreateAttribute(name, type_name, True, Sdf.VariabilityUniform)
            attr.Set(value)
            attr.SetDocumentation(doc)
        rel = prim.CreateRelationship(REL_MESH, True)
        rel.SetTargets([Sdf.Path(MESH_PATH)])
        self.gs_positions = gs.CreatePositionsAttr()
        self.gs_orientations = gs.CreateOrientationsAttr()
        self.gs_scales = gs.CreateScalesAttr()
        self.gs_extent = gs.CreateExtentAttr()

        self.guide = None
        if guide_points:
            pts = UsdGeom.Points.Define(stage, GUIDE_PATH)
            pts.CreatePurposeAttr(UsdGeom.Tokens.guide)
            pts.CreateWidthsAttr().Set(_float_array(np.array([0.004])))
            pts.SetWidthsInterpolation(UsdGeom.Tokens.constant)
            self.guide = (pts.CreatePointsAttr(), pts.CreateExtentAttr())

        data: dict[str, Any] = {
            "formatVersion": FORMAT_VERSION,
            "faceFrame": FACE_FRAME_CONVENTION,
            "provenanceJson": json.dumps(static.provenance, sort_keys=True),
        }
        if static.provenance:
            data["provenance"] = _to_layer_data(static.provenance)
        stage.GetRootLayer().customLayerData = {LAYER_DATA_KEY: data}
        stage.Save()

    def add(self, t: int, frame: ResultFrame) -> None:
        v = frame.verts
        n = vertex_normals(torch.from_numpy(v), self.faces_t).numpy()
        self.points.Set(_vec3(v), t)
        self.normals.Set(_vec3(n), t)
        self.mesh_extent.Set(_vec3(bounds(v)), t)
        p = frame.gs_positions
        self.gs_positions.Set(_vec3(p), t)
        self.gs_orientations.Set(quats_to_vt(frame.gs_quats_wxyz), t)
        self.gs_scales.Set(_vec3(frame.gs_scales), t)
        self.gs_extent.Set(_vec3(splat_extent(p, frame.gs_scales)), t)
        if self.guide is not None:
            self.guide[0].Set(_vec3(p), t)
            self.guide[1].Set(_vec3(bounds(p)), t)

    def finish(self, n_frames: int) -> None:
        self.stage.SetEndTimeCode(n_frames - 1)
        self.stage.Save()


def _float_array(x: np.ndarray) -> Any:
    from pxr import Vt

    return Vt.FloatArray.FromNumpy(np.ascontiguousarray(x, dtype=np.float32))


def splat_extent(positions: np.ndarray, scales: np.ndarray) -> np.ndarray:
    """[2, 3] box holding every centre +- ``EXTENT_SIGMAS`` x its largest std."""
    r = EXTENT_SIGMAS * np.maximum(np.maximum(scales[:, 0], scales[:, 1]), scales[:, 2])
    lo, hi = bounds(positions - r[:, None])[0], bounds(positions + r[:, None])[1]
    return np.stack([lo, hi]).astype(np.float32)


def write_usd(
    source: AnimatedResult | FrameStream,
    path: str | Path,
    *,
    thumbnail: bytes | str | Path | None = None,
    guide_points: bool = False,
    save_every: int = 1,
    validate: bool = True,
    check_binding: bool = True,
) -> WrittenUsd:
    """Stream ``source`` into a ``.usdc`` file at ``path`` (layout: module docstring).

    ``thumbnail`` (PNG bytes or file) is written beside the file as
    ``<stem>_thumbnail.png`` and referenced through ``UsdMedia.AssetPreviewsAPI`` so that
    :func:`write_usdz` packages it. ``guide_points`` adds a guide-purpose Points copy of the
    splat centres. Raises :class:`ExportError` (leaving only the ``.partial`` file) if the
    input is malformed or :func:`validate_usd` finds an error (``check_binding=False``
    skips its "centres lie on the bound mesh" check, for results built another way).
    """
    stream = as_frame_stream(source)
    path = Path(path)
    if path.suffix not in USD_SUFFIXES:
        raise ExportError(f"path must end in one of {USD_SUFFIXES} (crate files), got {path}")
    if not (isinstance(save_every, int) and save_every >= 1):
        raise ExportError(f"save_every must be an int >= 1, got {save_every!r}")
    png = _png_bytes(thumbnail) if thumbnail is not None else None
    path.parent.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()

    thumb_path = None
    if png is not None:
        thumb_path = path.with_name(f"{path.stem}_thumbnail.png")
        fileio.atomic_write_bytes(thumb_path, png)
    with fileio.atomic_path(path, keep_on_error=True) as partial:
        thumb_ref = f"./{thumb_path.name}" if thumb_path is not None else None
        writer = _Writer(partial, stream.static, guide_points, thumb_ref)
        n = 0
        try:
            for t, frame in enumerate(stream.checked()):
                writer.add(t, frame)
                n = t + 1
                if n % save_every == 0:
                    writer.stage.Save()
            writer.finish(n)
        finally:
            del writer  # release the stage (and its layer) before checking / renaming

        warnings: tuple[Problem, ...] = ()
        if validate:
            problems = validate_usd(partial, check_binding=check_binding)
            errors = [p for p in problems if p.severity == "error"]
            if errors:
                lines = "\n  ".join(str(p) for p in errors[:20])
                more = f"\n  ... and {len(errors) - 20} more" if len(errors) > 20 else ""
                raise ExportError(
                    f"{partial} failed validation ({len(errors)} errors):\n  {lines}{more}"
                )
            warnings = tuple(problems)
    _reload_if_open(path)
    seconds = time.perf_counter() - t0
    log.info("wrote %s: %d frames, %.1f MB, %.2f s", path, n, path.stat().st_size / 1e6, seconds)
    return WrittenUsd(path, n, path.stat().st_size, seconds, thumb_path, warnings)


def _reload_if_open(path: Path) -> None:
    """A layer of the replaced file still open in this process would show stale data."""
    from pxr import Sdf

    layer = Sdf.Layer.Find(str(path))
    if layer is not None:
        layer.Reload(True)


def write_usdz(usdc_path: str | Path, usdz_path: str | Path | None = None) -> Path:
    """Package a written ``.usdc`` (and its thumbnail, if it has one) as ``.usdz``.

    The package is written to ``<stem>.partial.usdz``, opened and checked with the
    usdz validators, then renamed. Returns the final path.
    """
    from pxr import Sdf, UsdUtils

    src = Path(usdc_path)
    if not src.is_file():
        raise ExportError(f"usdc_path must be an existing file, got {src}")
    dst = Path(usdz_path) if usdz_path is not None else src.with_suffix(".usdz")
    if dst.suffix != ".usdz":
        raise ExportError(f"usdz_path must end in .usdz, got {dst}")
    with fileio.atomic_path(dst, keep_on_error=True) as partial:
        if not UsdUtils.CreateNewUsdzPackage(Sdf.AssetPath(str(src)), str(partial)):
            raise ExportError(f"UsdUtils.CreateNewUsdzPackage failed for {src}")
        problems = [p for p in _usd_validators(partial, package=True) if p.severity == "error"]
        if problems:
            raise ExportError(f"{partial} failed validation: " + "; ".join(map(str, problems)))
    _reload_if_open(dst)
    return dst


# --------------------------------------------------------------------------- checks


def _usd_validators(path: Path, *, package: bool = False, stage: Any = None) -> list[Problem]:
    """Run OpenUSD's registered validators (UsdValidation) on the stage at ``path``."""
    from pxr import Usd, UsdValidation

    if stage is None:
        stage = Usd.Stage.Open(str(path))
    registry = UsdValidation.ValidationRegistry()
    validators = [
        v
        for v in registry.GetOrLoadAllValidators()
        if package or "UsdzValidators" not in v.GetMetadata().GetKeywords()
    ]
    out = []
    for err in UsdValidation.ValidationContext(validators).Validate(stage):
        kind = err.GetType()
        sev: Literal["error", "warning"]
        if kind == UsdValidation.ValidationErrorType.Error:
            sev = "error"
        elif kind == UsdValidation.ValidationErrorType.Warn:
            sev = "warning"
        else:
            continue
        sites = [
            str(s.GetProperty().GetPath() if s.IsProperty() else s.GetPrim().GetPath())
            for s in err.GetSites()
            if s.IsValid() and (s.IsProperty() or s.IsPrim())
        ]
        out.append(Problem(sev, err.GetName(), err.GetMessage(), ", ".join(sites), "usdValidation"))
    return out


class _Checks:
    def __init__(self) -> None:
        self.problems: list[Problem] = []

    def error(self, code: str, message: str, site: str = "") -> None:
        self.problems.append(Problem("error", code, message, site))

    def warn(self, code: str, message: str, site: str = "") -> None:
        self.problems.append(Problem("warning", code, message, site))


def _get_array(attr: Any, t: Any = None) -> np.ndarray | None:
    if not attr or not attr.HasAuthoredValue():
        return None
    v = attr.Get() if t is None else attr.Get(t)
    return None if v is None else np.asarray(v)


def validate_usd(
    path: str | Path, *, usd_validators: bool = True, check_binding: bool = True
) -> list[Problem]:
    """Check a result file: OpenUSD's validators plus our layout checks.

    Ours: stage metadata (default prim, kind, Y up, metres, fps, time range), triangle
    topology, array lengths at every time sample (points == V, every splat array == N),
    finite values, unit quaternions, positive scales, time-sample counts == T at 0..T-1,
    extents that hold their points, per-face offsets/counts that match the binding, and
    (``check_binding``) Gaussian centres that equal the barycentric combination of the mesh
    points at every frame. Returns every problem found (empty = clean).
    """
    from pxr import Tf, Usd

    path = Path(path)
    c = _Checks()
    if not path.is_file():
        c.error("missing", f"no file at {path}")
        return c.problems
    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as exc:
        c.error("unreadable", f"USD could not open {path}: {str(exc).strip()[:500]}")
        return c.problems
    if stage is None:
        c.error("unreadable", f"USD could not open {path}")
        return c.problems
    try:
        _check_stage(stage, c, check_binding)
    except Tf.ErrorException as exc:  # e.g. a truncated file fails when values are read
        c.error("unreadable", f"reading values failed: {str(exc).strip()[:500]}")
    if usd_validators:
        c.problems.extend(_usd_validators(path, package=path.suffix == ".usdz", stage=stage))
    return c.problems


def _check_stage(stage: Any, c: _Checks, check_binding: bool) -> None:
    from pxr import Usd, UsdGeom, UsdVol

    root = stage.GetDefaultPrim()
    if not root or str(root.GetPath()) != ROOT_PATH:
        c.error("defaultPrim", f"default prim must be {ROOT_PATH}, got {root and root.GetPath()}")
    elif Usd.ModelAPI(root).GetKind() != "component":
        c.error("kind", f"{ROOT_PATH} must have kind 'component'", ROOT_PATH)
    if UsdGeom.GetStageUpAxis(stage) != UsdGeom.Tokens.y:
        c.error("upAxis", f"upAxis must be Y, got {UsdGeom.GetStageUpAxis(stage)}")
    if not math.isclose(UsdGeom.GetStageMetersPerUnit(stage), 1.0):
        c.error(
            "metersPerUnit", f"metersPerUnit must be 1, got {UsdGeom.GetStageMetersPerUnit(stage)}"
        )
    fps = stage.GetTimeCodesPerSecond()
    if not (fps > 0 and math.isfinite(fps)):
        c.error("timeCodesPerSecond", f"timeCodesPerSecond must be positive, got {fps}")
    layer_data = stage.GetRootLayer().customLayerData.get(LAYER_DATA_KEY)
    if not isinstance(layer_data, dict) or "provenanceJson" not in layer_data:
        c.error("provenance", f"customLayerData['{LAYER_DATA_KEY}'] with provenanceJson missing")
    else:
        try:
            json.loads(layer_data["provenanceJson"])
        except (TypeError, ValueError) as exc:
            c.error("provenance", f"provenanceJson is not valid JSON: {exc}")

    mesh_prim = stage.GetPrimAtPath(MESH_PATH)
    gs_prim = stage.GetPrimAtPath(GAUSSIANS_PATH)
    if not mesh_prim or not mesh_prim.IsA(UsdGeom.Mesh):
        c.error("mesh", f"{MESH_PATH} must be a Mesh")
        return
    if not gs_prim or not gs_prim.IsA(UsdVol.ParticleField3DGaussianSplat):
        c.error("gaussians", f"{GAUSSIANS_PATH} must be a ParticleField3DGaussianSplat")
        return
    mesh = UsdGeom.Mesh(mesh_prim)
    gs = UsdVol.ParticleField3DGaussianSplat(gs_prim)

    # --- topology and static arrays
    if mesh.GetSubdivisionSchemeAttr().Get() != UsdGeom.Tokens.none:
        c.error("subdivisionScheme", "Mesh subdivisionScheme must be 'none'", MESH_PATH)
    counts = _get_array(mesh.GetFaceVertexCountsAttr())
    idx = _get_array(mesh.GetFaceVertexIndicesAttr())
    if counts is None or idx is None:
        c.error("topology", "faceVertexCounts/faceVertexIndices missing", MESH_PATH)
        return
    if counts.size and (counts != 3).any():
        c.error("faceVertexCounts", "every face must be a triangle (count 3)", MESH_PATH)
        return
    F = len(counts)
    if len(idx) != 3 * F:
        c.error("faceVertexIndices", f"{len(idx)} indices for {F} triangles", MESH_PATH)
        return
    faces = idx.reshape(F, 3).astype(np.int64)
    colors = _get_array(mesh.GetDisplayColorPrimvar().GetAttr())
    if colors is None:
        c.error("displayColor", "primvars:displayColor missing", MESH_PATH)
        return
    V = len(colors)
    if mesh.GetDisplayColorPrimvar().GetInterpolation() != UsdGeom.Tokens.vertex:
        c.error("displayColor", "displayColor interpolation must be 'vertex'", MESH_PATH)
    if not np.isfinite(colors).all() or colors.min() < 0 or colors.max() > 1:
        c.error("displayColor", "displayColor must be finite and in [0, 1]", MESH_PATH)
    if faces.size and (faces.min() < 0 or faces.max() >= V):
        c.error(
            "faceVertexIndices", f"indices must lie in [0, {V}) (V from displayColor)", MESH_PATH
        )
        return

    fi = _get_array(gs_prim.GetAttribute(ATTR_FACE_INDEX))
    if fi is None:
        c.error("binding", f"{ATTR_FACE_INDEX} missing", GAUSSIANS_PATH)
        return
    N = len(fi)
    fi = fi.astype(np.int64)
    if N and (fi.min() < 0 or fi.max() >= F):
        c.error("binding", f"{ATTR_FACE_INDEX} must lie in [0, {F})", GAUSSIANS_PATH)
        return
    if N > 1 and (np.diff(fi) < 0).any():
        c.error("binding", f"{ATTR_FACE_INDEX} must be non-decreasing", GAUSSIANS_PATH)
    pv = UsdGeom.PrimvarsAPI(mesh_prim)
    off = _get_array(pv.GetPrimvar(PRIMVAR_OFFSET).GetAttr())
    cnt = _get_array(pv.GetPrimvar(PRIMVAR_COUNT).GetAttr())
    if off is None or cnt is None or len(off) != F or len(cnt) != F:
        c.error("gaussianRuns", f"{PRIMVAR_OFFSET}/{PRIMVAR_COUNT} must hold F={F} ints", MESH_PATH)
    else:
        for name in (PRIMVAR_OFFSET, PRIMVAR_COUNT):
            if pv.GetPrimvar(name).GetInterpolation() != UsdGeom.Tokens.uniform:
                c.error("gaussianRuns", f"{name} interpolation must be 'uniform'", MESH_PATH)
        want_cnt = np.bincount(fi, minlength=F)
        want_off = np.concatenate([[0], np.cumsum(want_cnt)[:-1]]) if F else want_cnt
        if not (np.array_equal(cnt, want_cnt) and np.array_equal(off, want_off)):
            c.error(
                "gaussianRuns",
                f"{PRIMVAR_OFFSET}/{PRIMVAR_COUNT} disagree with {ATTR_FACE_INDEX}",
                MESH_PATH,
            )

    bary = _get_array(gs_prim.GetAttribute(ATTR_BARYCENTRICS))
    if bary is None or bary.shape != (N, 3):
        c.error("binding", f"{ATTR_BARYCENTRICS} must hold N={N} float3", GAUSSIANS_PATH)
        bary = None
    elif not np.isfinite(bary).all() or (N and np.abs(bary.sum(1) - 1).max() > 1e-4):
        c.error("binding", f"{ATTR_BARYCENTRICS} must be finite and sum to 1", GAUSSIANS_PATH)
        bary = None
    lq = _get_array(gs_prim.GetAttribute(ATTR_LOCAL_QUATS))
    if lq is None or lq.reshape(-1, 4).shape != (N, 4):
        c.error("binding", f"{ATTR_LOCAL_QUATS} must hold N={N} quatf", GAUSSIANS_PATH)
    else:
        _unit(c, lq.reshape(-1, 4), ATTR_LOCAL_QUATS)
    ls = _get_array(gs_prim.GetAttribute(ATTR_LOCAL_SCALES))
    if ls is None or ls.shape != (N, 3) or not np.isfinite(ls).all() or (N and ls.min() <= 0):
        c.error("binding", f"{ATTR_LOCAL_SCALES} must hold N={N} positive float3", GAUSSIANS_PATH)
    targets = (
        gs_prim.GetRelationship(REL_MESH).GetTargets() if gs_prim.GetRelationship(REL_MESH) else []
    )
    if [str(t) for t in targets] != [MESH_PATH]:
        c.error(
            "binding",
            f"{REL_MESH} must target {MESH_PATH}, got {list(map(str, targets))}",
            GAUSSIANS_PATH,
        )

    op = _get_array(gs.GetOpacitiesAttr())
    if (
        op is None
        or op.shape != (N,)
        or not np.isfinite(op).all()
        or (N and (op.min() < 0 or op.max() > 1))
    ):
        c.error("opacities", f"opacities must hold N={N} values in [0, 1]", GAUSSIANS_PATH)
    deg = gs.GetRadianceSphericalHarmonicsDegreeAttr().Get()
    sh = _get_array(gs.GetRadianceSphericalHarmonicsCoefficientsAttr())
    if deg is None or not 0 <= int(deg) <= 3:
        c.error("sh", f"radiance:sphericalHarmonicsDegree must be 0..3, got {deg}", GAUSSIANS_PATH)
    elif sh is None or sh.shape != (N * (int(deg) + 1) ** 2, 3) or not np.isfinite(sh).all():
        c.error(
            "sh",
            f"SH coefficients must hold N*(deg+1)^2 = {N * (int(deg) + 1) ** 2} finite float3",
            GAUSSIANS_PATH,
        )

    # --- time samples
    points_attr = mesh.GetPointsAttr()
    times = points_attr.GetTimeSamples()
    T = len(times)
    if T == 0:
        c.error("timeSamples", "points have no time samples", MESH_PATH)
        return
    if list(times) != [float(i) for i in range(T)]:
        c.error(
            "timeSamples",
            f"points time samples must be 0..{T - 1}, got {list(times)[:8]}...",
            MESH_PATH,
        )
    if stage.GetStartTimeCode() != 0 or stage.GetEndTimeCode() != T - 1:
        c.error(
            "timeRange",
            f"start/end time codes must be 0/{T - 1}, got "
            f"{stage.GetStartTimeCode()}/{stage.GetEndTimeCode()}",
        )
    timed = [
        (mesh.GetNormalsAttr(), MESH_PATH, "normals"),
        (mesh.GetExtentAttr(), MESH_PATH, "extent"),
        (gs.GetPositionsAttr(), GAUSSIANS_PATH, "positions"),
        (gs.GetOrientationsAttr(), GAUSSIANS_PATH, "orientations"),
        (gs.GetScalesAttr(), GAUSSIANS_PATH, "scales"),
        (gs.GetExtentAttr(), GAUSSIANS_PATH, "extent"),
    ]
    for attr, site, name in timed:
        ts = attr.GetTimeSamples() if attr else []
        if list(ts) != list(times):
            c.error("timeSamples", f"{name} has {len(ts)} time samples, points have {T}", site)
    if mesh.GetNormalsInterpolation() != UsdGeom.Tokens.vertex:
        c.error("normals", "normals interpolation must be 'vertex'", MESH_PATH)

    bad_frames: dict[str, list[int]] = {}

    def bad(code: str, t: int) -> None:
        bad_frames.setdefault(code, []).append(t)

    max_dev = 0.0
    tol = 0.0
    for t in times:
        k = int(t)
        pts = _get_array(points_attr, t)
        if pts is None or pts.shape != (V, 3):
            bad(f"points length != V={V}", k)
            continue
        if not np.isfinite(pts).all():
            bad("points not finite", k)
            continue
        nrm = _get_array(mesh.GetNormalsAttr(), t)
        if nrm is None or nrm.shape != (V, 3) or not np.isfinite(nrm).all():
            bad(f"normals not V={V} finite vectors", k)
        ext = _get_array(mesh.GetExtentAttr(), t)
        if ext is None or ext.shape != (2, 3) or not _holds(ext, pts):
            bad("mesh extent does not hold the points", k)
        pos = _get_array(gs.GetPositionsAttr(), t)
        q = _get_array(gs.GetOrientationsAttr(), t)
        s = _get_array(gs.GetScalesAttr(), t)
        if pos is None or pos.shape != (N, 3) or not np.isfinite(pos).all():
            bad(f"positions not N={N} finite points", k)
            continue
        if q is None or q.reshape(-1, 4).shape != (N, 4) or not np.isfinite(q).all():
            bad(f"orientations not N={N} finite quats", k)
        elif N and np.abs(np.linalg.norm(q.reshape(-1, 4), axis=1) - 1).max() > 1e-3:
            bad("orientations not unit", k)
        if s is None or s.shape != (N, 3) or not np.isfinite(s).all() or (N and s.min() <= 0):
            bad(f"scales not N={N} positive float3", k)
        gext = _get_array(gs.GetExtentAttr(), t)
        if gext is None or gext.shape != (2, 3) or not _holds(gext, pos):
            bad("splat extent does not hold the positions", k)
        if check_binding and bary is not None and N:
            tri = faces[fi]
            rec = (
                pts[tri[:, 0]] * bary[:, 0:1]
                + pts[tri[:, 1]] * bary[:, 1:2]
                + pts[tri[:, 2]] * bary[:, 2:3]
            )
            box = bounds(pts)
            diag = float(np.linalg.norm(box[1] - box[0]))
            tol = 1e-5 * (1.0 + diag)
            dev = float(np.abs(rec - pos).max())
            max_dev = max(max_dev, dev)
            if dev > tol:
                bad("positions off the bound mesh", k)
    for code, frames in bad_frames.items():
        site = MESH_PATH if code.startswith(("points", "normals", "mesh")) else GAUSSIANS_PATH
        extra = f" (max deviation {max_dev:.3g}, tolerance {tol:.3g})" if "bound" in code else ""
        c.error(
            "frames",
            f"{code}{extra} at time codes {frames[:10]}" + ("..." if len(frames) > 10 else ""),
            site,
        )
    guide = stage.GetPrimAtPath(GUIDE_PATH)
    if guide:
        g = UsdGeom.Points(guide)
        if g.GetPurposeAttr().Get() != UsdGeom.Tokens.guide:
            c.error("guide", f"{GUIDE_PATH} must have purpose guide", GUIDE_PATH)
        if list(g.GetPointsAttr().GetTimeSamples()) != list(times):
            c.error("guide", f"{GUIDE_PATH} points must be sampled at the same times", GUIDE_PATH)


def _unit(c: _Checks, q: np.ndarray, name: str) -> None:
    if not np.isfinite(q).all() or (len(q) and np.abs(np.linalg.norm(q, axis=1) - 1).max() > 1e-3):
        c.error("binding", f"{name} must be finite unit quaternions", GAUSSIANS_PATH)


def _holds(ext: np.ndarray, pts: np.ndarray) -> bool:
    if not len(pts):
        return True
    eps = 1e-6 * (1.0 + float(np.abs(pts).max()))
    box = bounds(pts)
    return bool((box[0] >= ext[0] - eps).all() and (box[1] <= ext[1] + eps).all())


# --------------------------------------------------------------------------- reading


def _open_stage(path: Path) -> Any:
    from pxr import Tf, Usd

    if not path.is_file():
        raise ExportError(f"no USD file at {path}")
    try:
        stage = Usd.Stage.Open(str(path))
    except Tf.ErrorException as exc:
        raise ExportError(f"USD could not open {path}: {exc}") from exc
    if stage is None:
        raise ExportError(f"USD could not open {path}")
    return stage


def _read_static(stage: Any, path: Path) -> tuple[ResultStatic, int]:
    from pxr import UsdGeom, UsdVol

    mesh_prim, gs_prim = stage.GetPrimAtPath(MESH_PATH), stage.GetPrimAtPath(GAUSSIANS_PATH)
    if not mesh_prim or not gs_prim:
        raise ExportError(f"{path} is not a dm4d result: {MESH_PATH} or {GAUSSIANS_PATH} missing")
    mesh = UsdGeom.Mesh(mesh_prim)
    gs = UsdVol.ParticleField3DGaussianSplat(gs_prim)

    def need(attr: Any, what: str) -> np.ndarray:
        a = _get_array(attr)
        if a is None:
            raise ExportError(f"{path}: {what} missing")
        return a

    faces = need(mesh.GetFaceVertexIndicesAttr(), "faceVertexIndices").reshape(-1, 3)
    data = stage.GetRootLayer().customLayerData.get(LAYER_DATA_KEY, {})
    try:
        provenance = json.loads(data.get("provenanceJson", "{}"))
    except ValueError as exc:
        raise ExportError(f"{path}: provenanceJson is not valid JSON: {exc}") from exc
    static = ResultStatic(
        faces=faces.astype(np.int64),
        vert_colors=linear_to_srgb(need(mesh.GetDisplayColorPrimvar().GetAttr(), "displayColor")),
        gs_face_index=need(gs_prim.GetAttribute(ATTR_FACE_INDEX), ATTR_FACE_INDEX),
        gs_barycentrics=need(gs_prim.GetAttribute(ATTR_BARYCENTRICS), ATTR_BARYCENTRICS),
        gs_local_quat_wxyz=quats_from_vt(
            gs_prim.GetAttribute(ATTR_LOCAL_QUATS).Get()
            if gs_prim.GetAttribute(ATTR_LOCAL_QUATS)
            else []
        ),
        gs_local_scales=need(gs_prim.GetAttribute(ATTR_LOCAL_SCALES), ATTR_LOCAL_SCALES),
        gs_opacities=need(gs.GetOpacitiesAttr(), "opacities"),
        gs_sh0=need(gs.GetRadianceSphericalHarmonicsCoefficientsAttr(), "SH coefficients"),
        fps=float(stage.GetTimeCodesPerSecond()),
        provenance=provenance,
    )
    return static, len(mesh.GetPointsAttr().GetTimeSamples())


def _read_frames(stage: Any, path: Path, times: list[int]):
    from pxr import UsdGeom, UsdVol

    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(MESH_PATH))
    gs = UsdVol.ParticleField3DGaussianSplat(stage.GetPrimAtPath(GAUSSIANS_PATH))
    for t in times:
        try:
            # copies: numpy views of Vt arrays are read-only and borrow USD's memory
            yield ResultFrame(
                verts=np.array(mesh.GetPointsAttr().Get(t), dtype=np.float32),
                gs_positions=np.array(gs.GetPositionsAttr().Get(t), dtype=np.float32),
                gs_quats_wxyz=quats_from_vt(gs.GetOrientationsAttr().Get(t)),
                gs_scales=np.array(gs.GetScalesAttr().Get(t), dtype=np.float32),
            )
        except ExportError as exc:
            raise ExportError(f"{path}, time code {t}: {exc}") from exc


def open_usd(path: str | Path, frames: Sequence[int] | None = None) -> FrameStream:
    """A result file as a :class:`FrameStream`: static part now, frames read lazily.

    ``frames`` picks time codes to read (in that order; default all, 0 .. T-1); each must
    lie in [0, T)."""
    path = Path(path)
    stage = _open_stage(path)
    static, n = _read_static(stage, path)
    if n < 1:
        raise ExportError(f"{path}: {MESH_PATH}.points has no time samples")
    if frames is None:
        times = list(range(n))
    else:
        times = [int(t) for t in frames]
        bad = [t for t in times if not 0 <= t < n]
        if not times or bad:
            raise ExportError(
                f"frames must be time codes in [0, {n}) of {path}, got {list(frames)[:10]}"
            )
    return FrameStream(static, _read_frames(stage, path, times), len(times))


def usd_frame_count(path: str | Path) -> int:
    """Number of frames (time samples of the mesh points) of a result file."""
    from pxr import UsdGeom

    path = Path(path)
    prim = _open_stage(path).GetPrimAtPath(MESH_PATH)
    if not prim:
        raise ExportError(f"{path} is not a dm4d result: {MESH_PATH} missing")
    return len(UsdGeom.Mesh(prim).GetPointsAttr().GetTimeSamples())


def read_usd(path: str | Path) -> AnimatedResult:
    """Read a whole result file back into memory."""
    stream = open_usd(path)
    return AnimatedResult.from_frames(stream.static, stream.checked())


def describe_usd(path: str | Path) -> dict[str, Any]:
    """A summary of a result file that reads no per-frame splat arrays: frame count, fps,
    time range, vertex/face/Gaussian counts, bounds over all frames (from the time-sampled
    extents), provenance and layout metadata. Raises :class:`ExportError` if the file is not
    readable or not a dm4d result."""
    from pxr import Tf, UsdGeom, UsdVol

    path = Path(path)
    stage = _open_stage(path)
    mesh_prim, gs_prim = stage.GetPrimAtPath(MESH_PATH), stage.GetPrimAtPath(GAUSSIANS_PATH)
    if not mesh_prim or not mesh_prim.IsA(UsdGeom.Mesh):
        raise ExportError(f"{path} is not a dm4d result: no Mesh at {MESH_PATH}")
    if not gs_prim or not gs_prim.IsA(UsdVol.ParticleField3DGaussianSplat):
        raise ExportError(f"{path} is not a dm4d result: no Gaussian splats at {GAUSSIANS_PATH}")
    mesh = UsdGeom.Mesh(mesh_prim)
    gs = UsdVol.ParticleField3DGaussianSplat(gs_prim)
    try:
        times = [float(t) for t in mesh.GetPointsAttr().GetTimeSamples()]
        counts = _get_array(mesh.GetFaceVertexCountsAttr())
        colors = _get_array(mesh.GetDisplayColorPrimvar().GetAttr())
        fi = _get_array(gs_prim.GetAttribute(ATTR_FACE_INDEX))

        def union(attr: Any) -> list[list[float]] | None:
            got = [_get_array(attr, t) for t in attr.GetTimeSamples()] if attr else []
            boxes = [b for b in got if b is not None and b.shape == (2, 3)]
            if not boxes:
                return None
            lo = np.min([b[0] for b in boxes], axis=0)
            hi = np.max([b[1] for b in boxes], axis=0)
            return [[float(x) for x in lo], [float(x) for x in hi]]

        mesh_bounds = union(mesh.GetExtentAttr())
        splat_bounds = union(gs.GetExtentAttr())
        deg = gs.GetRadianceSphericalHarmonicsDegreeAttr().Get()
    except Tf.ErrorException as exc:
        raise ExportError(f"reading {path} failed: {str(exc).strip()[:300]}") from exc
    data = dict(stage.GetRootLayer().customLayerData.get(LAYER_DATA_KEY, {}) or {})
    try:
        prov = json.loads(data.get("provenanceJson", "{}"))
    except (TypeError, ValueError):
        prov = None
    fps = float(stage.GetTimeCodesPerSecond())
    T = len(times)
    root = stage.GetDefaultPrim()
    thumb = None
    if root:
        from pxr import UsdMedia

        api = UsdMedia.AssetPreviewsAPI(root)
        th = api.GetDefaultThumbnails() if api else None
        if th is not None and th.defaultImage.path:
            thumb = th.defaultImage.path
    return {
        "path": str(path),
        "size_bytes": path.stat().st_size,
        "frames": T,
        "fps": fps,
        "start_time_code": float(stage.GetStartTimeCode()),
        "end_time_code": float(stage.GetEndTimeCode()),
        "time_samples": [times[0], times[-1]] if times else None,
        "duration_s": (T - 1) / fps if T and fps > 0 else 0.0,
        "vertices": int(len(colors)) if colors is not None else None,
        "faces": int(len(counts)) if counts is not None else None,
        "gaussians": int(len(fi)) if fi is not None else None,
        "sh_degree": None if deg is None else int(deg),
        "bounds": mesh_bounds,
        "splat_bounds": splat_bounds,
        "up_axis": str(UsdGeom.GetStageUpAxis(stage)),
        "meters_per_unit": float(UsdGeom.GetStageMetersPerUnit(stage)),
        "format_version": data.get("formatVersion"),
        "face_frame": data.get("faceFrame"),
        "guide_points": bool(stage.GetPrimAtPath(GUIDE_PATH)),
        "thumbnail": thumb,
        "provenance": prov,
    }
