"""Gaussian-splat files for splat viewers and editors: 3DGS PLY and SPZ, one per frame.

**PLY** (the INRIA 3D Gaussian Splatting layout that SuperSplat, Spark, gsplat,
nerfstudio and the Luma/Polycam/Postshot-style tools read): binary little-endian, one
``vertex`` element of N float32 records

    x y z  nx ny nz  f_dc_0 f_dc_1 f_dc_2  [f_rest_0 .. f_rest_44]  opacity
    scale_0 scale_1 scale_2  rot_0 rot_1 rot_2 rot_3

with positions in the result's world (Y up, metres), normals zero (as 3DGS writes them),
``f_dc`` = the SH degree-0 coefficients (colour = 0.5 + 0.28209479 f_dc), ``f_rest`` only
with ``sh_degree=3`` (zeros: the result has degree 0; some older loaders want 45 of them),
``opacity`` as a logit, ``scale_k`` as log standard deviations and ``rot`` a unit
quaternion **wxyz** (rot_0 = w). Written with numpy (no dependency); the tests read the
files back with ``plyfile`` and ``gsply``.

**SPZ** (Niantic's compressed splat format) through ``gsply.write_spz`` (version 3, gzip):
positions as 24-bit fixed point with ``fractional_bits`` (12: steps of 1/4096 m), alpha
8 bits, colour 8 bits per channel, log scales in steps of 1/16, rotations as
smallest-three 10-bit components. About 4.5x smaller than the PLY.

Opacities 0 and 1 have no finite logit; they are clipped to [OPACITY_EPS, 1 - OPACITY_EPS]
first.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Literal

import numpy as np

from pipeline import fileio
from pipeline.export.errors import ExportError
from pipeline.export.result import AnimatedResult, FrameStream, ResultFrame, ResultStatic
from pipeline.export.result import as_frame_stream as _as_stream

OPACITY_EPS = 1e-6
SPZ_FRACTIONAL_BITS = 12
SplatFormat = Literal["ply", "spz"]


def _logit(p: np.ndarray) -> np.ndarray:
    p = np.clip(np.asarray(p, dtype=np.float64), OPACITY_EPS, 1.0 - OPACITY_EPS)
    return np.log(p / (1.0 - p))


def ply_property_names(sh_degree: int = 0) -> list[str]:
    """The vertex properties of a splat PLY, in file order."""
    if sh_degree not in (0, 3):
        raise ExportError(f"sh_degree must be 0 or 3, got {sh_degree!r}")
    rest = [f"f_rest_{k}" for k in range(45)] if sh_degree == 3 else []
    return [
        *("x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2"),
        *rest,
        *("opacity", "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3"),
    ]


def splat_records(static: ResultStatic, frame: ResultFrame, sh_degree: int = 0) -> np.ndarray:
    """One frame's Gaussians as the float32 [N, P] table of a splat PLY."""
    names = ply_property_names(sh_degree)
    static.check_frame(frame, 0)
    N = static.n_gaussians
    q = frame.gs_quats_wxyz.astype(np.float64)
    q /= np.linalg.norm(q, axis=1, keepdims=True)
    cols = {
        "xyz": frame.gs_positions,
        "normals": np.zeros((N, 3)),
        "f_dc": static.gs_sh0,
        "rest": np.zeros((N, len(names) - 17)),
        "opacity": _logit(static.gs_opacities)[:, None],
        "scale": np.log(frame.gs_scales.astype(np.float64)),
        "rot": q,
    }
    return np.concatenate([np.asarray(c, dtype=np.float32) for c in cols.values()], axis=1)


def write_splat_ply(
    static: ResultStatic, frame: ResultFrame, path: str | Path, *, sh_degree: int = 0
) -> Path:
    """One frame as a binary 3DGS PLY (layout in the module docstring), written atomically."""
    path = Path(path)
    if path.suffix != ".ply":
        raise ExportError(f"path must end in .ply, got {path}")
    names = ply_property_names(sh_degree)
    table = splat_records(static, frame, sh_degree)
    header = "ply\nformat binary_little_endian 1.0\ncomment dm4d Gaussian splats (3DGS layout)\n"
    header += f"element vertex {len(table)}\n"
    header += "".join(f"property float {n}\n" for n in names) + "end_header\n"
    data = header.encode("ascii") + np.ascontiguousarray(table, dtype="<f4").tobytes()
    path.parent.mkdir(parents=True, exist_ok=True)
    fileio.atomic_write_bytes(path, data)
    return path


def write_splat_spz(static: ResultStatic, frame: ResultFrame, path: str | Path) -> Path:
    """One frame as SPZ (version 3) through ``gsply``, written atomically."""
    import gsply

    path = Path(path)
    if path.suffix != ".spz":
        raise ExportError(f"path must end in .spz, got {path}")
    table = splat_records(static, frame, 0)
    col = {name: k for k, name in enumerate(ply_property_names(0))}

    def cols(*names: str) -> np.ndarray:
        return np.ascontiguousarray(table[:, [col[n] for n in names]])

    # gsply's GSData in "PLY format": log scales, logit opacities, wxyz quaternions
    data = gsply.GSData(
        means=cols("x", "y", "z"),
        scales=cols("scale_0", "scale_1", "scale_2"),
        quats=cols("rot_0", "rot_1", "rot_2", "rot_3"),
        opacities=cols("opacity")[:, 0].copy(),
        sh0=cols("f_dc_0", "f_dc_1", "f_dc_2"),
        shN=None,
    )
    path.parent.mkdir(parents=True, exist_ok=True)
    with fileio.atomic_path(path) as partial:
        gsply.write_spz(partial, data, version=3, fractional_bits=SPZ_FRACTIONAL_BITS)
    return path


def write_splat_sequence(
    source: AnimatedResult | FrameStream,
    directory: str | Path,
    fmt: SplatFormat = "ply",
    *,
    frames: Sequence[int] | None = None,
    stem: str = "splats",
    sh_degree: int = 0,
) -> list[Path]:
    """One splat file per frame, ``<directory>/<stem>_0000.<fmt>`` ... (the number is the
    time code). ``frames`` names the source's time codes in the order the stream yields
    them (default 0, 1, ...), e.g. those given to ``open_usd(path, frames)``."""
    if fmt not in ("ply", "spz"):
        raise ExportError(f"fmt must be 'ply' or 'spz', got {fmt!r}")
    if fmt == "spz" and sh_degree != 0:
        raise ExportError("SPZ files are written with SH degree 0 (the result's)")
    stream = _as_stream(source)
    if frames is not None and stream.n_frames is not None and len(frames) != stream.n_frames:
        raise ExportError(
            f"frames names {len(frames)} time codes, the source yields {stream.n_frames} frames"
        )
    out = Path(directory)
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for k, frame in enumerate(stream.checked()):
        t = frames[k] if frames is not None else k
        p = out / f"{stem}_{t:04d}.{fmt}"
        if fmt == "ply":
            paths.append(write_splat_ply(stream.static, frame, p, sh_degree=sh_degree))
        else:
            paths.append(write_splat_spz(stream.static, frame, p))
    return paths
