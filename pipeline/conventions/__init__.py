"""Conventions, once, as code (docs/conventions.md).

- World: right-handed, Y up, metres; object inside a sphere of radius ~0.5 at frame 0.
- Cameras orbit the origin (distance 3.8, vertical fov 20°). Azimuth 0 puts the camera
  on +Z looking at the origin, azimuth grows towards +X, elevation towards +Y.
  Camera space is OpenCV-like: x right, y down, z forward (depth > 0 in front).
- Quaternions are wxyz everywhere; so(3) vectors are axis * angle.
- Frame i of T has time tau = i / (T - 1) (0 for a single frame).
- Images are float32 RGB in [0, 1] with straight alpha.

This layer imports nothing of ours.
"""

from pipeline.conventions.cameras import (
    DEFAULT_DISTANCE,
    DEFAULT_FOV_Y_DEG,
    OrbitCamera,
    PinholeCamera,
    crop_camera,
    orbit_camera,
    reference_camera,
    sample_orbit_cameras,
)
from pipeline.conventions.time import frame_times

__all__ = [
    "DEFAULT_DISTANCE",
    "DEFAULT_FOV_Y_DEG",
    "OrbitCamera",
    "PinholeCamera",
    "crop_camera",
    "frame_times",
    "orbit_camera",
    "reference_camera",
    "sample_orbit_cameras",
]
