"""The ground truth of a batch item, as ``api_schema.datasets.place_truth`` normalized it.

A job's ``truth/`` folder (docs/datasets.md)::

    truth.json                  {"version": 1, "layout", "item", "fps", "views": {name: {
                                  "folder", "azimuth", "elevation", "distance", "fov",
                                  "width", "height", "frames": [...]}}, "ref": {...} | null,
                                  "meshes": "gt_meshes.npz" | null}
    views/<view>/frame_%04d.png the test views (RGBA, or RGB already on white)
    ref/frame_%04d.png          the reference view with alpha, when the dataset has one
    gt_meshes.npz, cameras.json synth only: read by :class:`GroundTruth`

:func:`load_truth` validates the folder and returns :class:`Truth`; frames are decoded on
demand. A view's camera is an :class:`OrbitCamera` (azimuth 0 on +Z, growing towards +X,
elevation towards +Y; docs/conventions.md). Frame i of every view is source frame i of the
input video. A broken folder is :class:`TruthError` (code ``invalid_truth``).

Not a stage: the runner discovers ``pipeline.stages.<stage name>`` for the names of
``pipeline.config.StageName`` only, and "truth" is none of them.
"""

from __future__ import annotations

import json
import math
import re
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath

import numpy as np
from jaxtyping import Float

from pipeline.conventions.cameras import OrbitCamera
from pipeline.stages.dynamic_eval import EvaluationError, GroundTruth

TRUTH_FILE = "truth.json"
LAYOUTS = ("consistent4d", "synth")
# RGB truth frames are taken as composited on white already; their alpha is estimated as
# the pixels darker than this in some channel (mask metrics on them are approximate)
WHITE_THRESHOLD = 250.0 / 255.0
_VIEW_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


class TruthError(EvaluationError):
    """The truth folder is missing, malformed or disagrees with itself."""

    code = "invalid_truth"


@dataclass(frozen=True)
class TruthView:
    """One ground-truth view: its camera and its frames (decoded on demand)."""

    name: str
    camera: OrbitCamera
    folder: Path
    frames: tuple[str, ...]
    has_alpha: bool  # False: RGB frames, alpha estimated from the white background
    _cache: dict = field(default_factory=dict, repr=False, compare=False)

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    def rgba(self, i: int) -> Float[np.ndarray, "H W 4"]:
        """Frame ``i`` as float32 RGBA in [0, 1], straight alpha."""
        if not (isinstance(i, int | np.integer) and 0 <= i < self.n_frames):
            raise TruthError(f"view {self.name}: no frame {i} (it has {self.n_frames})")
        if i not in self._cache:
            if len(self._cache) >= 4:  # a few frames only: views are read frame by frame
                self._cache.pop(next(iter(self._cache)))
            self._cache[int(i)] = _read_rgba(self.folder / self.frames[i], self)
        return self._cache[int(i)]

    def alpha(self, i: int) -> Float[np.ndarray, "H W"]:
        return self.rgba(i)[..., 3]

    def rgb_on_white(self, i: int) -> Float[np.ndarray, "H W 3"]:
        """Frame ``i`` composited on a white background (RGB frames as they are)."""
        rgba = self.rgba(i)
        if not self.has_alpha:
            return rgba[..., :3]
        a = rgba[..., 3:]
        return (rgba[..., :3] * a + (1.0 - a)).astype(np.float32)


@dataclass(frozen=True)
class Truth:
    folder: Path
    layout: str  # "consistent4d" | "synth"
    item: str
    fps: float | None
    views: dict[str, TruthView]  # the test views
    ref: TruthView | None  # the reference view with alpha, when the dataset has one
    meshes: GroundTruth | None  # synth: per-frame meshes and the dm4d synth cameras

    @property
    def n_frames(self) -> int:
        return next(iter(self.views.values())).n_frames


def load_truth(folder: Path) -> Truth:
    """Read and validate ``folder/truth.json`` (module docstring)."""
    folder = Path(folder)
    path = folder / TRUTH_FILE
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise TruthError(f"no {TRUTH_FILE} in the truth folder {folder.name}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise TruthError(f"{TRUTH_FILE} is not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise TruthError(f"{TRUTH_FILE} must be an object")
    layout = data.get("layout")
    if layout not in LAYOUTS:
        raise TruthError(f"{TRUTH_FILE}: layout must be one of {LAYOUTS}, got {layout!r}")
    item = data.get("item")
    if not isinstance(item, str):
        raise TruthError(f"{TRUTH_FILE}: item must be a string")
    fps = data.get("fps")
    if fps is not None and not (_is_number(fps) and fps > 0):
        raise TruthError(f"{TRUTH_FILE}: fps must be a positive number or null, got {fps!r}")
    views_in = data.get("views")
    if not isinstance(views_in, dict) or not views_in:
        raise TruthError(f"{TRUTH_FILE}: views must be a non-empty object")
    views = {name: _view(folder, name, entry) for name, entry in views_in.items()}
    counts = {v.n_frames for v in views.values()}
    if len(counts) != 1:
        per = ", ".join(f"{v.name} {v.n_frames}" for v in views.values())
        raise TruthError(f"{TRUTH_FILE}: the views differ in frame count ({per})")
    ref = None
    if data.get("ref") is not None:
        ref = _view(folder, "ref", data["ref"])
        if ref.n_frames not in counts:
            raise TruthError(
                f"{TRUTH_FILE}: ref has {ref.n_frames} frames, the views {counts.pop()}"
            )
    meshes = None
    if data.get("meshes") is not None:
        name = data["meshes"]
        if not isinstance(name, str) or not (folder / _relative(name, "meshes")).is_file():
            raise TruthError(f"{TRUTH_FILE}: meshes {name!r} is not a file in the truth folder")
        try:
            meshes = GroundTruth.load(folder)
        except EvaluationError as exc:
            raise TruthError(exc.message) from None
        if meshes.verts.ndim != 3 or len(meshes.verts) not in counts:
            raise TruthError(
                f"gt_meshes.npz has verts {meshes.verts.shape}; expected [{counts.pop()}, V, 3]"
            )
    return Truth(folder, layout, item, float(fps) if fps is not None else None, views, ref, meshes)


def _is_number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)


def _relative(text: str, what: str) -> Path:
    parts = PurePosixPath(text).parts
    if not parts or text.startswith("/") or "\\" in text or ".." in parts:
        raise TruthError(f"{TRUTH_FILE}: {what} must be a relative path inside the folder")
    return Path(*parts)


def _view(folder: Path, name: object, entry: object) -> TruthView:
    if not isinstance(name, str) or not _VIEW_RE.fullmatch(name):
        raise TruthError(f"{TRUTH_FILE}: bad view name {str(name)[:64]!r}")
    if not isinstance(entry, dict):
        raise TruthError(f"{TRUTH_FILE}: view {name} must be an object")
    where = f"{TRUTH_FILE}: view {name}"
    for key in ("azimuth", "elevation", "distance", "fov"):
        if not _is_number(entry.get(key)):
            raise TruthError(f"{where}: {key} must be a number")
    for key in ("width", "height"):
        v = entry.get(key)
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise TruthError(f"{where}: {key} must be a positive integer")
    try:
        camera = OrbitCamera(
            float(entry["azimuth"]),
            float(entry["elevation"]),
            float(entry["distance"]),
            float(entry["fov"]),
            entry["width"],
            entry["height"],
        )
    except (ValueError, TypeError) as exc:
        raise TruthError(f"{where}: {exc}") from None
    sub = entry.get("folder")
    if not isinstance(sub, str):
        raise TruthError(f"{where}: folder must be a string")
    vdir = folder / _relative(sub, f"view {name} folder")
    frames = entry.get("frames")
    if not isinstance(frames, list) or not frames or not all(isinstance(f, str) for f in frames):
        raise TruthError(f"{where}: frames must be a non-empty list of file names")
    for f in frames:
        if "/" in f or "\\" in f or f in (".", ".."):
            raise TruthError(f"{where}: frame {f!r} must be a file name")
        if not (vdir / f).is_file():
            raise TruthError(f"{where}: frame {sub}/{f} is missing")
    has_alpha = _png_has_alpha(vdir / frames[0])
    return TruthView(name, camera, vdir, tuple(frames), has_alpha)


def _png_has_alpha(path: Path) -> bool:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            return im.mode in ("RGBA", "LA", "PA") or "transparency" in im.info
    except (UnidentifiedImageError, OSError) as exc:
        raise TruthError(
            f"truth frame {path.parent.name}/{path.name} does not decode: {exc}"
        ) from None


def _read_rgba(path: Path, view: TruthView) -> np.ndarray:
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            im.load()
            rgba = im.convert("RGBA") if view.has_alpha else im.convert("RGB")
    except (UnidentifiedImageError, OSError, ValueError) as exc:
        raise TruthError(
            f"truth frame {path.parent.name}/{path.name} does not decode: {exc}"
        ) from None
    img = np.asarray(rgba, dtype=np.float32) / 255.0
    cam = view.camera
    if img.shape[:2] != (cam.height, cam.width):
        raise TruthError(
            f"truth frame {path.parent.name}/{path.name} is {img.shape[1]}x{img.shape[0]}, "
            f"truth.json says {cam.width}x{cam.height}"
        )
    if not view.has_alpha:
        a = (img.min(axis=-1) < WHITE_THRESHOLD).astype(np.float32)
        img = np.concatenate([img, a[..., None]], axis=-1)
    return img
