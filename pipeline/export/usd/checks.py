"""dm4d's own layout checks of a result stage, run by
:func:`~pipeline.export.usd.validate.validate_usd`.

:func:`_check_stage` runs one check per part of the layout (:mod:`pipeline.export.usd.layout`),
in this order: stage and root-layer metadata, the prim types, the mesh topology and colours,
the face index and the per-face runs into it, the rest of the binding, the static splat
arrays, the time samples, every frame's arrays, the guide points. A check that finds the
layout too broken for the ones after it stops there. Problems collect in a :class:`_Checks`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from pipeline.export.errors import Problem
from pipeline.export.result import bounds
from pipeline.export.usd import layout
from pipeline.export.usd.layout import _get_array


class _Checks:
    def __init__(self) -> None:
        self.problems: list[Problem] = []

    def error(self, code: str, message: str, site: str = "") -> None:
        self.problems.append(Problem("error", code, message, site))

    def warn(self, code: str, message: str, site: str = "") -> None:
        self.problems.append(Problem("warning", code, message, site))


@dataclass(frozen=True)
class _Topology:
    """What the static checks found, for the per-frame checks."""

    faces: np.ndarray  # [F, 3] int64
    V: int
    fi: np.ndarray  # [N] int64, the face of each Gaussian
    bary: np.ndarray | None  # [N, 3]; None when malformed (no on-mesh check then)

    @property
    def N(self) -> int:
        return len(self.fi)


def _check_stage(stage: Any, c: _Checks, check_binding: bool) -> None:
    """Every layout check, in order, into ``c`` (``check_binding``: see ``validate_usd``)."""
    from pxr import UsdGeom, UsdVol

    _check_root(stage, c)
    _check_camera(stage, c)
    mesh_prim = stage.GetPrimAtPath(layout.MESH_PATH)
    gs_prim = stage.GetPrimAtPath(layout.GAUSSIANS_PATH)
    if not mesh_prim or not mesh_prim.IsA(UsdGeom.Mesh):
        c.error("mesh", f"{layout.MESH_PATH} must be a Mesh")
        return
    if not gs_prim or not gs_prim.IsA(UsdVol.ParticleField3DGaussianSplat):
        c.error("gaussians", f"{layout.GAUSSIANS_PATH} must be a ParticleField3DGaussianSplat")
        return
    mesh = UsdGeom.Mesh(mesh_prim)
    gs = UsdVol.ParticleField3DGaussianSplat(gs_prim)

    topology = _check_mesh(mesh, c)
    if topology is None:
        return
    faces, V = topology
    fi = _check_face_index(mesh, gs, c, len(faces))
    if fi is None:
        return
    bary = _check_binding(gs, c, len(fi))
    _check_splat_statics(gs, c, len(fi))
    times = _check_time_samples(stage, mesh, gs, c)
    if times is None:
        return
    _check_frames(mesh, gs, c, times, _Topology(faces, V, fi, bary), check_binding)
    _check_guide(stage, c, times)


def _check_root(stage: Any, c: _Checks) -> None:
    """Default prim and its kind, up axis, units, time codes, the root layer's dm4d data."""
    from pxr import Usd, UsdGeom

    root = stage.GetDefaultPrim()
    if not root or str(root.GetPath()) != layout.ROOT_PATH:
        c.error(
            "defaultPrim", f"default prim must be {layout.ROOT_PATH}, got {root and root.GetPath()}"
        )
    elif Usd.ModelAPI(root).GetKind() != "component":
        c.error("kind", f"{layout.ROOT_PATH} must have kind 'component'", layout.ROOT_PATH)
    if UsdGeom.GetStageUpAxis(stage) != UsdGeom.Tokens.y:
        c.error("upAxis", f"upAxis must be Y, got {UsdGeom.GetStageUpAxis(stage)}")
    if not math.isclose(UsdGeom.GetStageMetersPerUnit(stage), 1.0):
        c.error(
            "metersPerUnit", f"metersPerUnit must be 1, got {UsdGeom.GetStageMetersPerUnit(stage)}"
        )
    fps = stage.GetTimeCodesPerSecond()
    if not (fps > 0 and math.isfinite(fps)):
        c.error("timeCodesPerSecond", f"timeCodesPerSecond must be positive, got {fps}")
    layer_data = stage.GetRootLayer().customLayerData.get(layout.LAYER_DATA_KEY)
    if not isinstance(layer_data, dict) or "provenanceJson" not in layer_data:
        c.error(
            "provenance", f"customLayerData['{layout.LAYER_DATA_KEY}'] with provenanceJson missing"
        )
    else:
        try:
            json.loads(layer_data["provenanceJson"])
        except (TypeError, ValueError) as exc:
            c.error("provenance", f"provenanceJson is not valid JSON: {exc}")


def _check_camera(stage: Any, c: _Checks) -> None:
    """The optional input camera must be a readable pinhole camera with an image size."""
    from pipeline.export.errors import ExportError
    from pipeline.export.usd.camera import read_input_camera

    try:
        read_input_camera(stage)
    except ExportError as exc:
        c.error("inputCamera", str(exc), layout.INPUT_CAMERA_PATH)


def _check_mesh(mesh: Any, c: _Checks) -> tuple[np.ndarray, int] | None:
    """Triangle topology and vertex colours of the mesh: ``(faces [F, 3], V)``, or None
    when they are too broken to check further."""
    from pxr import UsdGeom

    if mesh.GetSubdivisionSchemeAttr().Get() != UsdGeom.Tokens.none:
        c.error("subdivisionScheme", "Mesh subdivisionScheme must be 'none'", layout.MESH_PATH)
    counts = _get_array(mesh.GetFaceVertexCountsAttr())
    idx = _get_array(mesh.GetFaceVertexIndicesAttr())
    if counts is None or idx is None:
        c.error("topology", "faceVertexCounts/faceVertexIndices missing", layout.MESH_PATH)
        return None
    if counts.size and (counts != 3).any():
        c.error("faceVertexCounts", "every face must be a triangle (count 3)", layout.MESH_PATH)
        return None
    F = len(counts)
    if len(idx) != 3 * F:
        c.error("faceVertexIndices", f"{len(idx)} indices for {F} triangles", layout.MESH_PATH)
        return None
    faces = idx.reshape(F, 3).astype(np.int64)
    colors = _get_array(mesh.GetDisplayColorPrimvar().GetAttr())
    if colors is None:
        c.error("displayColor", "primvars:displayColor missing", layout.MESH_PATH)
        return None
    V = len(colors)
    if mesh.GetDisplayColorPrimvar().GetInterpolation() != UsdGeom.Tokens.vertex:
        c.error("displayColor", "displayColor interpolation must be 'vertex'", layout.MESH_PATH)
    if not np.isfinite(colors).all() or colors.min() < 0 or colors.max() > 1:
        c.error("displayColor", "displayColor must be finite and in [0, 1]", layout.MESH_PATH)
    if faces.size and (faces.min() < 0 or faces.max() >= V):
        c.error(
            "faceVertexIndices",
            f"indices must lie in [0, {V}) (V from displayColor)",
            layout.MESH_PATH,
        )
        return None
    return faces, V


def _check_face_index(mesh: Any, gs: Any, c: _Checks, F: int) -> np.ndarray | None:
    """The splats' face index and the mesh's per-face runs into it: the face index
    (int64, [N]), or None when it is missing or out of range."""
    from pxr import UsdGeom

    fi = _get_array(gs.GetPrim().GetAttribute(layout.ATTR_FACE_INDEX))
    if fi is None:
        c.error("binding", f"{layout.ATTR_FACE_INDEX} missing", layout.GAUSSIANS_PATH)
        return None
    N = len(fi)
    fi = fi.astype(np.int64)
    if N and (fi.min() < 0 or fi.max() >= F):
        c.error("binding", f"{layout.ATTR_FACE_INDEX} must lie in [0, {F})", layout.GAUSSIANS_PATH)
        return None
    if N > 1 and (np.diff(fi) < 0).any():
        c.error(
            "binding", f"{layout.ATTR_FACE_INDEX} must be non-decreasing", layout.GAUSSIANS_PATH
        )
    pv = UsdGeom.PrimvarsAPI(mesh.GetPrim())
    off = _get_array(pv.GetPrimvar(layout.PRIMVAR_OFFSET).GetAttr())
    cnt = _get_array(pv.GetPrimvar(layout.PRIMVAR_COUNT).GetAttr())
    if off is None or cnt is None or len(off) != F or len(cnt) != F:
        c.error(
            "gaussianRuns",
            f"{layout.PRIMVAR_OFFSET}/{layout.PRIMVAR_COUNT} must hold F={F} ints",
            layout.MESH_PATH,
        )
    else:
        for name in (layout.PRIMVAR_OFFSET, layout.PRIMVAR_COUNT):
            if pv.GetPrimvar(name).GetInterpolation() != UsdGeom.Tokens.uniform:
                c.error("gaussianRuns", f"{name} interpolation must be 'uniform'", layout.MESH_PATH)
        want_cnt = np.bincount(fi, minlength=F)
        want_off = np.concatenate([[0], np.cumsum(want_cnt)[:-1]]) if F else want_cnt
        if not (np.array_equal(cnt, want_cnt) and np.array_equal(off, want_off)):
            c.error(
                "gaussianRuns",
                f"{layout.PRIMVAR_OFFSET}/{layout.PRIMVAR_COUNT} disagree with "
                f"{layout.ATTR_FACE_INDEX}",
                layout.MESH_PATH,
            )
    return fi


def _check_binding(gs: Any, c: _Checks, N: int) -> np.ndarray | None:
    """The rest of the binding: barycentrics, local orientations and scales, the mesh
    relationship. Returns the barycentrics, or None when they are malformed."""
    gs_prim = gs.GetPrim()
    bary = _get_array(gs_prim.GetAttribute(layout.ATTR_BARYCENTRICS))
    if bary is None or bary.shape != (N, 3):
        c.error(
            "binding", f"{layout.ATTR_BARYCENTRICS} must hold N={N} float3", layout.GAUSSIANS_PATH
        )
        bary = None
    elif not np.isfinite(bary).all() or (N and np.abs(bary.sum(1) - 1).max() > 1e-4):
        c.error(
            "binding",
            f"{layout.ATTR_BARYCENTRICS} must be finite and sum to 1",
            layout.GAUSSIANS_PATH,
        )
        bary = None
    lq = _get_array(gs_prim.GetAttribute(layout.ATTR_LOCAL_QUATS))
    if lq is None or lq.reshape(-1, 4).shape != (N, 4):
        c.error(
            "binding", f"{layout.ATTR_LOCAL_QUATS} must hold N={N} quatf", layout.GAUSSIANS_PATH
        )
    else:
        _unit(c, lq.reshape(-1, 4), layout.ATTR_LOCAL_QUATS)
    ls = _get_array(gs_prim.GetAttribute(layout.ATTR_LOCAL_SCALES))
    if ls is None or ls.shape != (N, 3) or not np.isfinite(ls).all() or (N and ls.min() <= 0):
        c.error(
            "binding",
            f"{layout.ATTR_LOCAL_SCALES} must hold N={N} positive float3",
            layout.GAUSSIANS_PATH,
        )
    targets = (
        gs_prim.GetRelationship(layout.REL_MESH).GetTargets()
        if gs_prim.GetRelationship(layout.REL_MESH)
        else []
    )
    if [str(t) for t in targets] != [layout.MESH_PATH]:
        c.error(
            "binding",
            f"{layout.REL_MESH} must target {layout.MESH_PATH}, got {list(map(str, targets))}",
            layout.GAUSSIANS_PATH,
        )
    return bary


def _check_splat_statics(gs: Any, c: _Checks, N: int) -> None:
    """Opacities and spherical-harmonics coefficients of the N splats."""
    op = _get_array(gs.GetOpacitiesAttr())
    if (
        op is None
        or op.shape != (N,)
        or not np.isfinite(op).all()
        or (N and (op.min() < 0 or op.max() > 1))
    ):
        c.error("opacities", f"opacities must hold N={N} values in [0, 1]", layout.GAUSSIANS_PATH)
    deg = gs.GetRadianceSphericalHarmonicsDegreeAttr().Get()
    sh = _get_array(gs.GetRadianceSphericalHarmonicsCoefficientsAttr())
    if deg is None or not 0 <= int(deg) <= 3:
        c.error(
            "sh",
            f"radiance:sphericalHarmonicsDegree must be 0..3, got {deg}",
            layout.GAUSSIANS_PATH,
        )
    elif sh is None or sh.shape != (N * (int(deg) + 1) ** 2, 3) or not np.isfinite(sh).all():
        c.error(
            "sh",
            f"SH coefficients must hold N*(deg+1)^2 = {N * (int(deg) + 1) ** 2} finite float3",
            layout.GAUSSIANS_PATH,
        )


def _check_time_samples(stage: Any, mesh: Any, gs: Any, c: _Checks) -> list[float] | None:
    """Time codes 0 .. T-1 on the mesh points, the same on every time-sampled attribute, and
    the stage's time range. Returns the points' time samples, or None when there are none."""
    from pxr import UsdGeom

    times = mesh.GetPointsAttr().GetTimeSamples()
    T = len(times)
    if T == 0:
        c.error("timeSamples", "points have no time samples", layout.MESH_PATH)
        return None
    if list(times) != [float(i) for i in range(T)]:
        c.error(
            "timeSamples",
            f"points time samples must be 0..{T - 1}, got {list(times)[:8]}...",
            layout.MESH_PATH,
        )
    if stage.GetStartTimeCode() != 0 or stage.GetEndTimeCode() != T - 1:
        c.error(
            "timeRange",
            f"start/end time codes must be 0/{T - 1}, got "
            f"{stage.GetStartTimeCode()}/{stage.GetEndTimeCode()}",
        )
    timed = [
        (mesh.GetNormalsAttr(), layout.MESH_PATH, "normals"),
        (mesh.GetExtentAttr(), layout.MESH_PATH, "extent"),
        (gs.GetPositionsAttr(), layout.GAUSSIANS_PATH, "positions"),
        (gs.GetOrientationsAttr(), layout.GAUSSIANS_PATH, "orientations"),
        (gs.GetScalesAttr(), layout.GAUSSIANS_PATH, "scales"),
        (gs.GetExtentAttr(), layout.GAUSSIANS_PATH, "extent"),
    ]
    for attr, site, name in timed:
        ts = attr.GetTimeSamples() if attr else []
        if list(ts) != list(times):
            c.error("timeSamples", f"{name} has {len(ts)} time samples, points have {T}", site)
    if mesh.GetNormalsInterpolation() != UsdGeom.Tokens.vertex:
        c.error("normals", "normals interpolation must be 'vertex'", layout.MESH_PATH)
    return times


def _check_frames(
    mesh: Any, gs: Any, c: _Checks, times: list[float], topo: _Topology, check_binding: bool
) -> None:
    """Every frame's arrays; one problem per kind of fault, naming the frames it hit."""
    bad_frames: dict[str, list[int]] = {}
    max_dev = 0.0
    tol = 0.0
    for t in times:
        codes, deviation = _frame_faults(mesh, gs, t, topo, check_binding)
        if deviation is not None:
            dev, tol = deviation
            max_dev = max(max_dev, dev)
        for code in codes:
            bad_frames.setdefault(code, []).append(int(t))
    for code, frames in bad_frames.items():
        site = (
            layout.MESH_PATH
            if code.startswith(("points", "normals", "mesh"))
            else layout.GAUSSIANS_PATH
        )
        extra = f" (max deviation {max_dev:.3g}, tolerance {tol:.3g})" if "bound" in code else ""
        c.error(
            "frames",
            f"{code}{extra} at time codes {frames[:10]}" + ("..." if len(frames) > 10 else ""),
            site,
        )


def _frame_faults(
    mesh: Any, gs: Any, t: float, topo: _Topology, check_binding: bool
) -> tuple[list[str], tuple[float, float] | None]:
    """The faults of the frame at time code ``t``, and (when the binding was checked) the
    largest distance of a centre from its bound mesh point with the tolerance used."""
    V, N = topo.V, topo.N
    faults: list[str] = []
    pts = _get_array(mesh.GetPointsAttr(), t)
    if pts is None or pts.shape != (V, 3):
        return [f"points length != V={V}"], None
    if not np.isfinite(pts).all():
        return ["points not finite"], None
    nrm = _get_array(mesh.GetNormalsAttr(), t)
    if nrm is None or nrm.shape != (V, 3) or not np.isfinite(nrm).all():
        faults.append(f"normals not V={V} finite vectors")
    ext = _get_array(mesh.GetExtentAttr(), t)
    if ext is None or ext.shape != (2, 3) or not _holds(ext, pts):
        faults.append("mesh extent does not hold the points")
    pos = _get_array(gs.GetPositionsAttr(), t)
    q = _get_array(gs.GetOrientationsAttr(), t)
    s = _get_array(gs.GetScalesAttr(), t)
    if pos is None or pos.shape != (N, 3) or not np.isfinite(pos).all():
        faults.append(f"positions not N={N} finite points")
        return faults, None
    if q is None or q.reshape(-1, 4).shape != (N, 4) or not np.isfinite(q).all():
        faults.append(f"orientations not N={N} finite quats")
    elif N and np.abs(np.linalg.norm(q.reshape(-1, 4), axis=1) - 1).max() > 1e-3:
        faults.append("orientations not unit")
    if s is None or s.shape != (N, 3) or not np.isfinite(s).all() or (N and s.min() <= 0):
        faults.append(f"scales not N={N} positive float3")
    gext = _get_array(gs.GetExtentAttr(), t)
    if gext is None or gext.shape != (2, 3) or not _holds(gext, pos):
        faults.append("splat extent does not hold the positions")
    if not (check_binding and topo.bary is not None and N):
        return faults, None
    bary, tri = topo.bary, topo.faces[topo.fi]
    rec = (
        pts[tri[:, 0]] * bary[:, 0:1]
        + pts[tri[:, 1]] * bary[:, 1:2]
        + pts[tri[:, 2]] * bary[:, 2:3]
    )
    box = bounds(pts)
    diag = float(np.linalg.norm(box[1] - box[0]))
    tol = 1e-5 * (1.0 + diag)
    dev = float(np.abs(rec - pos).max())
    if dev > tol:
        faults.append("positions off the bound mesh")
    return faults, (dev, tol)


def _check_guide(stage: Any, c: _Checks, times: list[float]) -> None:
    """The optional guide points: purpose guide, sampled at the mesh points' times."""
    from pxr import UsdGeom

    guide = stage.GetPrimAtPath(layout.GUIDE_PATH)
    if guide:
        g = UsdGeom.Points(guide)
        if g.GetPurposeAttr().Get() != UsdGeom.Tokens.guide:
            c.error("guide", f"{layout.GUIDE_PATH} must have purpose guide", layout.GUIDE_PATH)
        if list(g.GetPointsAttr().GetTimeSamples()) != list(times):
            c.error(
                "guide",
                f"{layout.GUIDE_PATH} points must be sampled at the same times",
                layout.GUIDE_PATH,
            )


def _unit(c: _Checks, q: np.ndarray, name: str) -> None:
    if not np.isfinite(q).all() or (len(q) and np.abs(np.linalg.norm(q, axis=1) - 1).max() > 1e-3):
        c.error("binding", f"{name} must be finite unit quaternions", layout.GAUSSIANS_PATH)


def _holds(ext: np.ndarray, pts: np.ndarray) -> bool:
    if not len(pts):
        return True
    eps = 1e-6 * (1.0 + float(np.abs(pts).max()))
    box = bounds(pts)
    return bool((box[0] >= ext[0] - eps).all() and (box[1] <= ext[1] + eps).all())
