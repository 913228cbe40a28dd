"""Write a synthetic scene as a test dataset: reference video, test views, GT meshes, cameras.

Layout of ``out_dir`` (docs/synthetic.md)::

    ref.mp4                      reference view (azimuth 0, elevation 0) on white, H.264
    ref_rgba/frame_0000.png ...  the same frames as RGBA PNGs (straight alpha)
    views/az090_el00/frame_*.png test views, RGBA PNGs
    views/az180_el00/...
    views/az270_el00/...
    views/az045_el30/...
    gt_meshes.npz                verts [T, V, 3] f32, faces [F, 3] i64, vert_colors [V, 3] f32,
                                 times [T] f32
    cameras.json                 scene, seed, frames, fps, times and every view's camera

Every file is byte-identical for the same (scene, seed, frames, resolution, fps).
"""

from __future__ import annotations

import logging
import re
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.conventions import OrbitCamera, frame_times, orbit_camera, reference_camera
from pipeline.synthetic.errors import SyntheticError
from pipeline.synthetic.files import write_json, write_mp4, write_npz, write_png_rgba
from pipeline.synthetic.raster import DEFAULT_SUPERSAMPLE, composite_on_white, render_mesh
from pipeline.synthetic.scenes import SyntheticScene

log = logging.getLogger(__name__)

REF_FOLDER = "ref_rgba"
REF_VIDEO = "ref.mp4"
# Test views: name -> (azimuth, elevation) in degrees.
TEST_VIEWS: dict[str, tuple[float, float]] = {
    "az090_el00": (90.0, 0.0),
    "az180_el00": (180.0, 0.0),
    "az270_el00": (270.0, 0.0),
    "az045_el30": (45.0, 30.0),
}
_FRAME_RE = re.compile(r"frame_\d{4}\.png")


@dataclass(frozen=True)
class DatasetResult:
    """What ``write_dataset`` wrote."""

    out_dir: Path
    files: tuple[Path, ...]  # relative to out_dir, sorted
    n_frames: int
    resolution: int
    seconds: float


def view_cameras(resolution: int) -> dict[str, tuple[str, OrbitCamera]]:
    """View name -> (folder relative to the dataset root, camera); "ref" first."""
    views = {"ref": (REF_FOLDER, reference_camera(resolution))}
    for name, (az, el) in TEST_VIEWS.items():
        views[name] = (f"views/{name}", orbit_camera(az, el, resolution=resolution))
    return views


def _clear_frames(folder: Path) -> None:
    """Remove frame PNGs of an earlier run (e.g. one with more frames)."""
    if folder.is_dir():
        for p in folder.iterdir():
            if _FRAME_RE.fullmatch(p.name):
                p.unlink()


def write_dataset(
    scene: SyntheticScene,
    out_dir: str | Path,
    *,
    n_frames: int = 16,
    resolution: int = 256,
    fps: float = 12.0,
    supersample: int = DEFAULT_SUPERSAMPLE,
) -> DatasetResult:
    """Render ``scene`` from the reference and test views and write the dataset folder."""
    if not isinstance(scene, SyntheticScene):
        raise SyntheticError(f"scene must be a SyntheticScene, got {type(scene).__name__}")
    if isinstance(n_frames, bool) or not isinstance(n_frames, int) or n_frames < 1:
        raise SyntheticError(f"n_frames must be a positive integer, got {n_frames!r}")
    if (
        isinstance(resolution, bool)
        or not isinstance(resolution, int)
        or not 16 <= resolution <= 4096
        or resolution % 2
    ):
        raise SyntheticError(
            f"resolution must be an even integer in [16, 4096], got {resolution!r}"
        )
    if not (isinstance(fps, int | float) and 0 < fps <= 1000 and np.isfinite(fps)):
        raise SyntheticError(f"fps must be a number in (0, 1000], got {fps!r}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    start = time.perf_counter()

    views = view_cameras(resolution)
    for folder, _ in views.values():
        _clear_frames(out / folder)
    times = frame_times(n_frames)
    verts = scene.frames(n_frames).numpy()
    mesh = scene.rest_mesh
    faces = mesh.faces.numpy()
    colors = mesh.vert_colors.numpy()
    written: list[Path] = []
    ref_frames: list[np.ndarray] = []
    for i in range(n_frames):
        for name, (folder, cam) in views.items():
            rgba = render_mesh(verts[i], faces, colors, cam, supersample=supersample)
            rel = Path(folder) / f"frame_{i:04d}.png"
            write_png_rgba(out / rel, rgba)
            written.append(rel)
            if name == "ref":
                ref_frames.append(composite_on_white(rgba))
        log.debug("frame %d/%d rendered", i + 1, n_frames)

    write_mp4(out / REF_VIDEO, ref_frames, float(fps))
    written.append(Path(REF_VIDEO))
    write_npz(
        out / "gt_meshes.npz",
        {
            "verts": verts.astype(np.float32),
            "faces": faces.astype(np.int64),
            "vert_colors": colors.astype(np.float32),
            "times": times.astype(np.float32),
        },
    )
    written.append(Path("gt_meshes.npz"))
    cams = {name: {"folder": folder, **cam.to_dict()} for name, (folder, cam) in views.items()}
    cams["ref"]["video"] = REF_VIDEO
    write_json(
        out / "cameras.json",
        {
            "scene": scene.name,
            "seed": scene.seed,
            "n_frames": n_frames,
            "fps": float(fps),
            "times": [float(t) for t in times],
            "n_verts": mesh.n_verts,
            "n_faces": mesh.n_faces,
            "views": cams,
        },
    )
    written.append(Path("cameras.json"))
    seconds = time.perf_counter() - start
    log.info(
        "wrote %s: scene %s seed %d, %d frames x %d views at %dx%d in %.1f s",
        out,
        scene.name,
        scene.seed,
        n_frames,
        len(views),
        resolution,
        resolution,
        seconds,
    )
    return DatasetResult(out, tuple(sorted(written)), n_frames, resolution, seconds)
