"""Reading OpenUSD result files back: lazily (:func:`open_usd`), whole (:func:`read_usd`),
the frame count alone (:func:`usd_frame_count`) or a summary (:func:`describe_usd`)."""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from pipeline.conventions.cameras import PinholeCamera
from pipeline.export.errors import ExportError
from pipeline.export.result import (
    AnimatedResult,
    FrameStream,
    ResultFrame,
    ResultStatic,
    linear_to_srgb,
)
from pipeline.export.usd import layout
from pipeline.export.usd.camera import read_input_camera
from pipeline.export.usd.layout import _get_array, quats_from_vt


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

    mesh_prim, gs_prim = (
        stage.GetPrimAtPath(layout.MESH_PATH),
        stage.GetPrimAtPath(layout.GAUSSIANS_PATH),
    )
    if not mesh_prim or not gs_prim:
        raise ExportError(
            f"{path} is not a dm4d result: {layout.MESH_PATH} or {layout.GAUSSIANS_PATH} missing"
        )
    mesh = UsdGeom.Mesh(mesh_prim)
    gs = UsdVol.ParticleField3DGaussianSplat(gs_prim)

    def need(attr: Any, what: str) -> np.ndarray:
        a = _get_array(attr)
        if a is None:
            raise ExportError(f"{path}: {what} missing")
        return a

    faces = need(mesh.GetFaceVertexIndicesAttr(), "faceVertexIndices").reshape(-1, 3)
    data = stage.GetRootLayer().customLayerData.get(layout.LAYER_DATA_KEY, {})
    try:
        provenance = json.loads(data.get("provenanceJson", "{}"))
    except ValueError as exc:
        raise ExportError(f"{path}: provenanceJson is not valid JSON: {exc}") from exc
    static = ResultStatic(
        faces=faces.astype(np.int64),
        vert_colors=linear_to_srgb(need(mesh.GetDisplayColorPrimvar().GetAttr(), "displayColor")),
        gs_face_index=need(gs_prim.GetAttribute(layout.ATTR_FACE_INDEX), layout.ATTR_FACE_INDEX),
        gs_barycentrics=need(
            gs_prim.GetAttribute(layout.ATTR_BARYCENTRICS), layout.ATTR_BARYCENTRICS
        ),
        gs_local_quat_wxyz=quats_from_vt(
            gs_prim.GetAttribute(layout.ATTR_LOCAL_QUATS).Get()
            if gs_prim.GetAttribute(layout.ATTR_LOCAL_QUATS)
            else []
        ),
        gs_local_scales=need(
            gs_prim.GetAttribute(layout.ATTR_LOCAL_SCALES), layout.ATTR_LOCAL_SCALES
        ),
        gs_opacities=need(gs.GetOpacitiesAttr(), "opacities"),
        gs_sh0=need(gs.GetRadianceSphericalHarmonicsCoefficientsAttr(), "SH coefficients"),
        fps=float(stage.GetTimeCodesPerSecond()),
        provenance=provenance,
        input_camera=read_input_camera(stage),
    )
    return static, len(mesh.GetPointsAttr().GetTimeSamples())


def _read_frames(stage: Any, path: Path, times: list[int]):
    from pxr import UsdGeom, UsdVol

    mesh = UsdGeom.Mesh(stage.GetPrimAtPath(layout.MESH_PATH))
    gs = UsdVol.ParticleField3DGaussianSplat(stage.GetPrimAtPath(layout.GAUSSIANS_PATH))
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
        raise ExportError(f"{path}: {layout.MESH_PATH}.points has no time samples")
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
    prim = _open_stage(path).GetPrimAtPath(layout.MESH_PATH)
    if not prim:
        raise ExportError(f"{path} is not a dm4d result: {layout.MESH_PATH} missing")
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
    mesh_prim, gs_prim = (
        stage.GetPrimAtPath(layout.MESH_PATH),
        stage.GetPrimAtPath(layout.GAUSSIANS_PATH),
    )
    if not mesh_prim or not mesh_prim.IsA(UsdGeom.Mesh):
        raise ExportError(f"{path} is not a dm4d result: no Mesh at {layout.MESH_PATH}")
    if not gs_prim or not gs_prim.IsA(UsdVol.ParticleField3DGaussianSplat):
        raise ExportError(
            f"{path} is not a dm4d result: no Gaussian splats at {layout.GAUSSIANS_PATH}"
        )
    mesh = UsdGeom.Mesh(mesh_prim)
    gs = UsdVol.ParticleField3DGaussianSplat(gs_prim)
    try:
        times = [float(t) for t in mesh.GetPointsAttr().GetTimeSamples()]
        counts = _get_array(mesh.GetFaceVertexCountsAttr())
        colors = _get_array(mesh.GetDisplayColorPrimvar().GetAttr())
        fi = _get_array(gs_prim.GetAttribute(layout.ATTR_FACE_INDEX))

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
        try:
            camera = read_input_camera(stage)
        except ExportError:  # validate_usd reports it; the summary goes on without it
            camera = None
    except Tf.ErrorException as exc:
        raise ExportError(f"reading {path} failed: {str(exc).strip()[:300]}") from exc
    data = dict(stage.GetRootLayer().customLayerData.get(layout.LAYER_DATA_KEY, {}) or {})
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
        "guide_points": bool(stage.GetPrimAtPath(layout.GUIDE_PATH)),
        "material": str(_bound_material(mesh_prim) or "") or None,
        "input_camera": None if camera is None else camera_summary(camera),
        "thumbnail": thumb,
        "provenance": prov,
    }


def _bound_material(prim: Any) -> Any:
    from pxr import UsdShade

    material, _ = UsdShade.MaterialBindingAPI(prim).ComputeBoundMaterial()
    return material.GetPath() if material else None


def camera_summary(cam: PinholeCamera) -> dict[str, Any]:
    """What ``dm4d inspect`` shows of a camera: size, intrinsics, fields of view, centre
    and viewing direction in world coordinates, and the full matrices."""
    fx, fy = float(cam.K[0, 0]), float(cam.K[1, 1])
    c2w = cam.c2w
    return {
        "width": cam.width,
        "height": cam.height,
        "fx": fx,
        "fy": fy,
        "cx": float(cam.K[0, 2]),
        "cy": float(cam.K[1, 2]),
        "fov_x_deg": float(np.degrees(2 * np.arctan(0.5 * cam.width / fx))),
        "fov_y_deg": float(np.degrees(2 * np.arctan(0.5 * cam.height / fy))),
        "position": [float(x) for x in c2w[:3, 3]],
        "forward": [float(x) for x in c2w[:3, 2]],
        "K": cam.K.tolist(),
        "viewmat": cam.viewmat.tolist(),
    }
