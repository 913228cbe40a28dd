"""Test-only: a Consistent4D-layout dataset rendered from a known mesh.

The cameras are built here from (azimuth, elevation, distance, fov) by a look-at
construction of our own, independent of ``pipeline.conventions.OrbitCamera``: the eye is
the point (0, 0, distance) turned up by the elevation about X and then by the azimuth
about Y (so azimuth 0 is on +Z, 90 on +X, elevation towards +Y, as docs/datasets.md says),
the view is gluLookAt's (forward, side = forward x up, true up) with its y and z axes
flipped into OpenCV's (x right, y down, z forward), and the intrinsics come from the
vertical field of view. Frames are drawn by ``pipeline.synthetic``'s rasteriser through a
plain ``PinholeCamera(viewmat, K)``, so a test that renders the same mesh through the
cameras ``load_truth`` builds compares the two camera conventions and nothing else.

Layout written (one object folder per name)::

    root/<name>/input/0.png ...       RGBA, the reference view (azimuth 0, elevation 0)
    root/<name>/input.mp4             instead, with ``input_video=True`` (on white)
    root/<name>/eval_0 .. eval_3/0.png ...
    root/<name>/cameras.json          with ``cameras="object"`` (``"root"``: root/cameras.json)
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

REF_DISTANCE = 3.8
REF_FOV = 20.0
# angles that are not the defaults, so a wrong sign or origin shows in every view
FIXTURE_CAMERAS: dict[str, dict[str, float]] = {
    "eval_0": {"azimuth": 30.0, "elevation": 15.0, "distance": 3.8, "fov": 20.0},
    "eval_1": {"azimuth": 115.0, "elevation": -10.0, "distance": 4.2, "fov": 22.0},
    "eval_2": {"azimuth": 200.0, "elevation": 25.0, "distance": 3.8, "fov": 20.0},
    "eval_3": {"azimuth": -70.0, "elevation": 5.0, "distance": 3.5, "fov": 24.0},
}
DEFAULT_CAMERAS: dict[str, dict[str, float]] = {
    f"eval_{k}": {"azimuth": 90.0 * k, "elevation": 0.0, "distance": REF_DISTANCE, "fov": REF_FOV}
    for k in range(4)
}


def look_at(
    azimuth_deg: float,
    elevation_deg: float,
    distance: float,
    fov_deg: float,
    width: int,
    height: int,
) -> tuple[np.ndarray, np.ndarray]:
    """(4x4 world-to-camera in OpenCV axes, 3x3 intrinsics) of a camera on the orbit."""
    a, e = math.radians(azimuth_deg), math.radians(elevation_deg)
    turn_y = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    tilt_up = np.array([[1, 0, 0], [0, math.cos(e), math.sin(e)], [0, -math.sin(e), math.cos(e)]])
    eye = turn_y @ tilt_up @ np.array([0.0, 0.0, distance])
    forward = -eye / np.linalg.norm(eye)
    side = np.cross(forward, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    up = np.cross(side, forward)
    gl_rows = np.stack([side, up, -forward])  # gluLookAt: x side, y up, looking down -z
    rot = np.diag([1.0, -1.0, -1.0]) @ gl_rows  # OpenCV: y down, z forward
    view = np.eye(4)
    view[:3, :3] = rot
    view[:3, 3] = -rot @ eye
    f = 0.5 * height / math.tan(math.radians(fov_deg) / 2)
    K = np.array([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]])
    return view, K


def known_mesh(n_frames: int, scene: str = "turn") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(verts [T, V, 3], faces [F, 3], vertex colours [V, 3]) of a synthetic scene: "turn"
    is an asymmetric bent tube (a mirrored or turned view does not match it)."""
    from pipeline.synthetic import get_scene

    s = get_scene(scene)
    verts = s.frames(n_frames).numpy().astype(np.float64)
    return verts, s.rest_mesh.faces.numpy(), s.rest_mesh.vert_colors.numpy().astype(np.float64)


def render(verts, faces, colors, camera, supersample: int = 3) -> np.ndarray:
    """float32 RGBA [H, W, 4] of the mesh through ``camera`` (an OrbitCamera or
    PinholeCamera) with the synthetic rasteriser."""
    from pipeline.synthetic import render_mesh

    return render_mesh(verts, faces, colors, camera, supersample=supersample)


def fixture_camera(cam: dict[str, float], resolution: int):
    from pipeline.conventions import PinholeCamera

    view, K = look_at(
        cam["azimuth"], cam["elevation"], cam["distance"], cam["fov"], resolution, resolution
    )
    return PinholeCamera(view, K, resolution, resolution)


def write_consistent4d(
    root: Path,
    names: tuple[str, ...] = ("tube",),
    *,
    n_frames: int = 3,
    resolution: int = 64,
    cameras: dict[str, dict[str, float]] | None = None,
    camera_file: str | None = "object",
    input_video: bool = False,
    supersample: int = 3,
) -> dict[str, dict[str, float]]:
    """Write the dataset; returns the cameras the test views were rendered with
    (``cameras``, or the defaults when None). ``camera_file``: "object" writes
    ``<name>/cameras.json``, "root" one ``root/cameras.json``, None none (the defaults
    must then be what the reader assumes)."""
    from pipeline.synthetic.files import write_json, write_mp4, write_png_rgba

    cams = cameras if cameras is not None else DEFAULT_CAMERAS
    verts, faces, colors = known_mesh(n_frames)
    root = Path(root)
    ref = fixture_camera(
        {"azimuth": 0, "elevation": 0, "distance": REF_DISTANCE, "fov": REF_FOV}, resolution
    )
    for name in names:
        obj = root / name
        ref_frames = []
        for i in range(n_frames):
            rgba = render(verts[i], faces, colors, ref, supersample)
            if input_video:
                a = rgba[..., 3:]
                ref_frames.append(rgba[..., :3] * a + (1 - a))
            else:
                write_png_rgba(obj / "input" / f"{i}.png", rgba)
            for view, cam in cams.items():
                rgba = render(verts[i], faces, colors, fixture_camera(cam, resolution), supersample)
                write_png_rgba(obj / view / f"{i}.png", rgba)
        if input_video:
            write_mp4(obj / "input.mp4", ref_frames, 12.0)
        if camera_file == "object":
            write_json(obj / "cameras.json", cams)
    if camera_file == "root":
        (root / "cameras.json").write_text(json.dumps(cams))
    return cams
