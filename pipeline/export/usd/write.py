"""Writing OpenUSD result files: stream a result into ``.usdc``, package it as ``.usdz``.

Frames are written into ``<stem>.partial<suffix>`` and saved every ``save_every`` frames
(usdc saves incrementally, so memory stays bounded), checked with
:func:`~pipeline.export.usd.validate.validate_usd`, then renamed onto the final name. The
layout written is described in :mod:`pipeline.export.usd.layout`.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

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
    srgb_to_linear,
)
from pipeline.export.usd import layout
from pipeline.export.usd.camera import write_input_camera
from pipeline.export.usd.layout import (
    _float_array,
    _ints,
    _to_layer_data,
    _vec3,
    quats_to_vt,
    splat_extent,
)
from pipeline.export.usd.validate import _usd_validators, validate_usd
from pipeline.geometry.mesh_ops import vertex_normals

log = logging.getLogger("pipeline.export.usd")  # the package's logger, as before the split


@dataclass(frozen=True)
class WrittenUsd:
    """What :func:`write_usd` produced."""

    path: Path
    n_frames: int
    size_bytes: int
    seconds: float
    thumbnail: Path | None
    warnings: tuple[Problem, ...]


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

        root = UsdGeom.Xform.Define(stage, layout.ROOT_PATH)
        stage.SetDefaultPrim(root.GetPrim())
        Usd.ModelAPI(root.GetPrim()).SetKind(Kind.Tokens.component)
        if thumb is not None:
            previews = UsdMedia.AssetPreviewsAPI.Apply(root.GetPrim())
            previews.SetDefaultThumbnails(
                UsdMedia.AssetPreviewsAPI.Thumbnails(Sdf.AssetPath(thumb))
            )

        # mesh
        mesh = UsdGeom.Mesh.Define(stage, layout.MESH_PATH)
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
            (
                layout.PRIMVAR_OFFSET,
                offsets,
                "index of the face's first Gaussian in /Result/Gaussians",
            ),
            (layout.PRIMVAR_COUNT, counts, "number of Gaussians bound to the face"),
        ):
            var = pv.CreatePrimvar(name, Sdf.ValueTypeNames.IntArray, UsdGeom.Tokens.uniform)
            var.Set(_ints(arr))
            var.GetAttr().SetDocumentation(doc)
        self.points = mesh.CreatePointsAttr()
        self.normals = mesh.CreateNormalsAttr()
        self.mesh_extent = mesh.CreateExtentAttr()
        _vertex_color_material(stage, mesh)
        if static.input_camera is not None:
            write_input_camera(stage, static.input_camera)

        # Gaussians
        gs = UsdVol.ParticleField3DGaussianSplat.Define(stage, layout.GAUSSIANS_PATH)
        gs.CreateOpacitiesAttr().Set(
            _float_array(static.gs_opacities),
        )
        gs.CreateRadianceSphericalHarmonicsDegreeAttr().Set(0)
        gs.CreateRadianceSphericalHarmonicsCoefficientsAttr().Set(_vec3(static.gs_sh0))
        prim = gs.GetPrim()
        for name, type_name, value, doc in (
            (
                layout.ATTR_FACE_INDEX,
                Sdf.ValueTypeNames.IntArray,
                _ints(static.gs_face_index),
                "face of /Result/Mesh each Gaussian is bound to (sorted, non-decreasing)",
            ),
            (
                layout.ATTR_BARYCENTRICS,
                Sdf.ValueTypeNames.Float3Array,
                _vec3(static.gs_barycentrics),
                "barycentric coordinates of each centre in its face: position(t) = "
                "sum_k b_k * points(t)[faceVertexIndices[3 f + k]]",
            ),
            (
                layout.ATTR_LOCAL_QUATS,
                Sdf.ValueTypeNames.QuatfArray,
                quats_to_vt(static.gs_local_quat_wxyz),
                "rotation relative to the face frame (" + FACE_FRAME_CONVENTION + ")",
            ),
            (
                layout.ATTR_LOCAL_SCALES,
                Sdf.ValueTypeNames.Float3Array,
                _vec3(static.gs_local_scales),
                "standard deviations at rest along the local axes (normal, e1, e2): "
                "thickness, in-plane s1, in-plane s2",
            ),
        ):
            attr = prim.CreateAttribute(name, type_name, True, Sdf.VariabilityUniform)
            attr.Set(value)
            attr.SetDocumentation(doc)
        rel = prim.CreateRelationship(layout.REL_MESH, True)
        rel.SetTargets([Sdf.Path(layout.MESH_PATH)])
        self.gs_positions = gs.CreatePositionsAttr()
        self.gs_orientations = gs.CreateOrientationsAttr()
        self.gs_scales = gs.CreateScalesAttr()
        self.gs_extent = gs.CreateExtentAttr()

        self.guide = None
        if guide_points:
            pts = UsdGeom.Points.Define(stage, layout.GUIDE_PATH)
            pts.CreatePurposeAttr(UsdGeom.Tokens.guide)
            pts.CreateWidthsAttr().Set(_float_array(np.array([0.004])))
            pts.SetWidthsInterpolation(UsdGeom.Tokens.constant)
            self.guide = (pts.CreatePointsAttr(), pts.CreateExtentAttr())

        data: dict[str, Any] = {
            "formatVersion": layout.FORMAT_VERSION,
            "faceFrame": FACE_FRAME_CONVENTION,
            "provenanceJson": json.dumps(static.provenance, sort_keys=True),
        }
        if static.provenance:
            data["provenance"] = _to_layer_data(static.provenance)
        stage.GetRootLayer().customLayerData = {layout.LAYER_DATA_KEY: data}
        stage.Save()

    def add(self, t: int, frame: ResultFrame) -> None:
        v = frame.verts
        n = vertex_normals(torch.from_numpy(v), self.faces_t).numpy()
        p = frame.gs_positions
        values = [
            (self.points, _vec3(v)),
            (self.normals, _vec3(n)),
            (self.mesh_extent, _vec3(bounds(v))),
            (self.gs_positions, _vec3(p)),
            (self.gs_orientations, quats_to_vt(frame.gs_quats_wxyz)),
            (self.gs_scales, _vec3(frame.gs_scales)),
            (self.gs_extent, _vec3(splat_extent(p, frame.gs_scales))),
        ]
        if self.guide is not None:
            values += [(self.guide[0], _vec3(p)), (self.guide[1], _vec3(bounds(p)))]
        for attr, value in values:
            attr.Set(value, t)
            if t == 0:  # frame 0 is also the default value (Get() without a time code)
                attr.Set(value)

    def finish(self, n_frames: int) -> None:
        self.stage.SetEndTimeCode(n_frames - 1)
        self.stage.Save()


def _vertex_color_material(stage: Any, mesh: Any) -> None:
    """A UsdPreviewSurface reading the ``displayColor`` primvar, bound to ``mesh``:
    renderers that ignore displayColor (most path tracers, Quick Look) still show the
    baked colours."""
    from pxr import Sdf, UsdGeom, UsdShade

    UsdGeom.Scope.Define(stage, layout.MATERIALS_PATH)
    material = UsdShade.Material.Define(stage, layout.MATERIAL_PATH)
    reader = UsdShade.Shader.Define(stage, layout.COLOR_READER_PATH)
    reader.CreateIdAttr("UsdPrimvarReader_float3")
    reader.CreateInput("varname", Sdf.ValueTypeNames.String).Set("displayColor")
    reader.CreateInput("fallback", Sdf.ValueTypeNames.Float3).Set((0.18, 0.18, 0.18))
    color = reader.CreateOutput("result", Sdf.ValueTypeNames.Float3)
    surface = UsdShade.Shader.Define(stage, layout.SURFACE_SHADER_PATH)
    surface.CreateIdAttr("UsdPreviewSurface")
    surface.CreateInput("diffuseColor", Sdf.ValueTypeNames.Color3f).ConnectToSource(color)
    surface.CreateInput("roughness", Sdf.ValueTypeNames.Float).Set(1.0)
    surface.CreateInput("metallic", Sdf.ValueTypeNames.Float).Set(0.0)
    out = surface.CreateOutput("surface", Sdf.ValueTypeNames.Token)
    material.CreateSurfaceOutput().ConnectToSource(out)
    UsdShade.MaterialBindingAPI.Apply(mesh.GetPrim()).Bind(material)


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
    """Stream ``source`` into a ``.usdc`` file at ``path`` (layout: :mod:`.layout`).

    ``thumbnail`` (PNG bytes or file) is written beside the file as
    ``<stem>_thumbnail.png`` and referenced through ``UsdMedia.AssetPreviewsAPI`` so that
    :func:`write_usdz` packages it. ``guide_points`` adds a guide-purpose Points copy of the
    splat centres. Raises :class:`ExportError` (leaving only the ``.partial`` file) if the
    input is malformed or :func:`validate_usd` finds an error (``check_binding=False``
    skips its "centres lie on the bound mesh" check, for results built another way).
    """
    stream = as_frame_stream(source)
    path = Path(path)
    if path.suffix not in layout.USD_SUFFIXES:
        raise ExportError(
            f"path must end in one of {layout.USD_SUFFIXES} (crate files), got {path}"
        )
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


ARKIT_DROPPED = (layout.GAUSSIANS_PATH, layout.GUIDE_PATH)  # prim types ARKit refuses


def write_usdz_arkit(usdc_path: str | Path, usdz_path: str | Path | None = None) -> Path:
    """An ARKit-safe package of a written ``.usdc`` (Apple Quick Look, RealityKit): the
    mesh animation, its material, the input camera and the thumbnail, without the splat
    prim (``ParticleField3DGaussianSplat`` is no ARKit type) and without the guide points
    and per-face splat runs that would point into it.

    Default path ``<stem>_arkit.usdz``. The stage is flattened into one crate layer,
    packaged with ``UsdUtils.CreateNewARKitUsdzPackage``, checked with the usdz validators
    of UsdValidation (and with ``UsdUtils.ComplianceChecker(arkit=True)`` where the installed
    usd-core still has it: see :func:`arkit_problems`), then renamed into place.
    """
    from pxr import Sdf, Usd, UsdUtils

    src = Path(usdc_path)
    if not src.is_file():
        raise ExportError(f"usdc_path must be an existing file, got {src}")
    dst = Path(usdz_path) if usdz_path is not None else src.with_name(f"{src.stem}_arkit.usdz")
    if dst.suffix != ".usdz":
        raise ExportError(f"usdz_path must end in .usdz, got {dst}")
    # the flattened copy sits beside the source so the thumbnail's relative path still
    # resolves; a .partial name keeps it out of artifact listings
    flat = src.with_name(f"{dst.stem}.partial.usdc")
    stage = Usd.Stage.Open(str(src))
    if stage is None:
        raise ExportError(f"USD could not open {src}")
    layer = stage.Flatten(addSourceFileComment=False)
    flat_stage = Usd.Stage.Open(layer)
    for path in ARKIT_DROPPED:
        if flat_stage.GetPrimAtPath(path):
            flat_stage.RemovePrim(path)
    mesh = flat_stage.GetPrimAtPath(layout.MESH_PATH)
    for name in (layout.PRIMVAR_OFFSET, layout.PRIMVAR_COUNT):
        mesh.RemoveProperty(f"primvars:{name}")
    _relative_thumbnail(flat_stage, src)
    try:
        if not layer.Export(str(flat)):
            raise ExportError(f"could not write {flat}")
        with fileio.atomic_path(dst, keep_on_error=True) as partial:
            if not UsdUtils.CreateNewARKitUsdzPackage(Sdf.AssetPath(str(flat)), str(partial)):
                raise ExportError(f"UsdUtils.CreateNewARKitUsdzPackage failed for {src}")
            problems = [p for p in _usd_validators(partial, package=True) if p.severity == "error"]
            arkit = arkit_problems(partial)
            if problems or arkit:
                found = [str(p) for p in problems] + list(arkit or [])
                raise ExportError(f"{partial} failed validation: " + "; ".join(found))
    finally:
        flat.unlink(missing_ok=True)
    _reload_if_open(dst)
    return dst


def _relative_thumbnail(stage: Any, src: Path) -> None:
    """Flattening anchors asset paths to absolute ones; the package needs the relative."""
    from pxr import Sdf, UsdMedia

    root = stage.GetPrimAtPath(layout.ROOT_PATH)
    api = UsdMedia.AssetPreviewsAPI(root)
    thumbs = api.GetDefaultThumbnails() if api else None
    if thumbs is not None and thumbs.defaultImage.path:
        name = Path(thumbs.defaultImage.path).name
        if (src.parent / name).is_file():
            api.SetDefaultThumbnails(
                UsdMedia.AssetPreviewsAPI.Thumbnails(Sdf.AssetPath(f"./{name}"))
            )


def arkit_problems(path: str | Path) -> list[str] | None:
    """Errors and failed checks of ``UsdUtils.ComplianceChecker(arkit=True)`` on ``path``,
    or None when the installed usd-core no longer ships the checker (it is gone in 26.x;
    24.11 has it: docs/results.md says how to run it there)."""
    from pxr import UsdUtils

    checker_cls = getattr(UsdUtils, "ComplianceChecker", None)
    if checker_cls is None:
        return None
    checker = checker_cls(arkit=True, skipARKitRootLayerCheck=False, rootPackageOnly=False)
    checker.CheckCompliance(str(path))
    return [str(e) for e in checker.GetErrors()] + [str(e) for e in checker.GetFailedChecks()]
