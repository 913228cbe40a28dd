"""Orbit cameras: world-to-camera matrices, pinhole intrinsics, projection.

Camera space is x right, y down, z forward (OpenCV), so a pixel (u, v) has u growing to
the right and v growing downwards, and depth is the camera-space z. Pixel centres sit at
integer + 0.5 coordinates: pixel (0, 0) covers [0, 1) x [0, 1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from jaxtyping import Float
from torch import Tensor

DEFAULT_DISTANCE = 3.8
DEFAULT_FOV_Y_DEG = 20.0


@dataclass(frozen=True)
class OrbitCamera:
    """A pinhole camera on a sphere around the origin, looking at the origin.

    ``viewmat`` maps homogeneous world points to camera space (x right, y down, z forward).
    """

    azimuth_deg: float
    elevation_deg: float
    distance: float
    fov_y_deg: float
    width: int
    height: int

    def __post_init__(self) -> None:
        if not (self.distance > 0 and math.isfinite(self.distance)):
            raise ValueError(f"distance must be positive and finite, got {self.distance!r}")
        if not (0.0 < self.fov_y_deg < 180.0):
            raise ValueError(f"fov_y_deg must be in (0, 180), got {self.fov_y_deg!r}")
        if not (isinstance(self.width, int) and isinstance(self.height, int)):
            raise TypeError(f"width/height must be int, got {self.width!r}, {self.height!r}")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"width/height must be >= 1, got {self.width}x{self.height}")
        if abs(self.elevation_deg) >= 90.0:
            raise ValueError(f"elevation_deg must be in (-90, 90), got {self.elevation_deg!r}")

    @property
    def position(self) -> np.ndarray:
        """Camera centre in world coordinates, float64 (3,)."""
        az, el = math.radians(self.azimuth_deg), math.radians(self.elevation_deg)
        return self.distance * np.array(
            [math.cos(el) * math.sin(az), math.sin(el), math.cos(el) * math.cos(az)]
        )

    @property
    def focal(self) -> float:
        """Focal length in pixels from the vertical field of view (square pixels)."""
        return 0.5 * self.height / math.tan(0.5 * math.radians(self.fov_y_deg))

    @property
    def K(self) -> np.ndarray:  # noqa: N802 - the conventional name
        """3x3 intrinsics, principal point at the image centre, float64."""
        f = self.focal
        return np.array([[f, 0.0, self.width / 2], [0.0, f, self.height / 2], [0.0, 0.0, 1.0]])

    @property
    def viewmat(self) -> np.ndarray:
        """4x4 world-to-camera matrix, float64."""
        eye = self.position
        forward = -eye / np.linalg.norm(eye)  # camera +z points at the origin
        world_up = np.array([0.0, 1.0, 0.0])
        right = np.cross(forward, world_up)  # x: right in the image
        right /= np.linalg.norm(right)
        down = np.cross(forward, right)  # y: down in the image (right-handed x,y,z)
        R = np.stack([right, down, forward])  # rows: camera axes in world coords
        M = np.eye(4)
        M[:3, :3] = R
        M[:3, 3] = -R @ eye
        return M

    @property
    def c2w(self) -> np.ndarray:
        """4x4 camera-to-world matrix, float64."""
        return np.linalg.inv(self.viewmat)

    def with_resolution(self, width: int, height: int | None = None) -> OrbitCamera:
        return OrbitCamera(
            self.azimuth_deg,
            self.elevation_deg,
            self.distance,
            self.fov_y_deg,
            int(width),
            int(height if height is not None else width),
        )

    def to_dict(self) -> dict:
        return {
            "azimuth_deg": self.azimuth_deg,
            "elevation_deg": self.elevation_deg,
            "distance": self.distance,
            "fov_y_deg": self.fov_y_deg,
            "width": self.width,
            "height": self.height,
            "viewmat": self.viewmat.tolist(),
            "K": self.K.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> OrbitCamera:
        return cls(
            float(d["azimuth_deg"]),
            float(d["elevation_deg"]),
            float(d["distance"]),
            float(d["fov_y_deg"]),
            int(d["width"]),
            int(d["height"]),
        )

    def project(
        self, points: Float[Tensor, "*B 3"]
    ) -> tuple[Float[Tensor, "*B 2"], Float[Tensor, "*B"]]:
        """World points -> (pixel coordinates, camera-space depth). Differentiable."""
        return project_points(points, self.viewmat, self.K)


def project_points(
    points: Float[Tensor, "*B 3"], viewmat: np.ndarray | Tensor, K: np.ndarray | Tensor
) -> tuple[Float[Tensor, "*B 2"], Float[Tensor, "*B"]]:
    """Pinhole projection; depth is camera z (points behind the camera get depth <= 0)."""
    if not isinstance(points, Tensor):
        raise TypeError(f"points must be a torch.Tensor, got {type(points).__name__}")
    if points.shape[-1] != 3:
        raise ValueError(f"points must have last dimension 3, got shape {tuple(points.shape)}")
    V = torch.as_tensor(viewmat, dtype=points.dtype, device=points.device)
    Km = torch.as_tensor(K, dtype=points.dtype, device=points.device)
    cam = points @ V[:3, :3].T + V[:3, 3]
    z = cam[..., 2]
    safe_z = torch.where(z.abs() < 1e-12, torch.full_like(z, 1e-12), z)
    u = Km[0, 0] * cam[..., 0] / safe_z + Km[0, 2]
    v = Km[1, 1] * cam[..., 1] / safe_z + Km[1, 2]
    return torch.stack([u, v], dim=-1), z


def orbit_camera(
    azimuth_deg: float,
    elevation_deg: float = 0.0,
    *,
    resolution: int | tuple[int, int] = 256,
    distance: float = DEFAULT_DISTANCE,
    fov_y_deg: float = DEFAULT_FOV_Y_DEG,
) -> OrbitCamera:
    """Orbit camera; ``resolution`` is a side length or (width, height)."""
    w, h = (resolution, resolution) if isinstance(resolution, int) else resolution
    return OrbitCamera(
        float(azimuth_deg), float(elevation_deg), float(distance), float(fov_y_deg), w, h
    )


def reference_camera(
    resolution: int | tuple[int, int] = 256, elevation_deg: float = 0.0
) -> OrbitCamera:
    """The input video's view: azimuth 0 (on +Z), elevation 0 unless told otherwise."""
    return orbit_camera(0.0, elevation_deg, resolution=resolution)


def sample_orbit_cameras(
    n: int,
    rng: np.random.Generator,
    *,
    resolution: int | tuple[int, int] = 256,
    azimuth_range: tuple[float, float] = (-180.0, 180.0),
    elevation_range: tuple[float, float] = (-10.0, 45.0),
    distance: float = DEFAULT_DISTANCE,
    fov_y_deg: float = DEFAULT_FOV_Y_DEG,
) -> list[OrbitCamera]:
    """Random orbit views, uniform in azimuth and elevation within the given ranges."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    for name, (lo, hi) in (("azimuth_range", azimuth_range), ("elevation_range", elevation_range)):
        if not lo <= hi:
            raise ValueError(f"{name} must be (low, high) with low <= high, got {(lo, hi)}")
    if not (-90 < elevation_range[0] and elevation_range[1] < 90):
        raise ValueError(f"elevation_range must lie inside (-90, 90), got {elevation_range}")
    az = rng.uniform(*azimuth_range, size=n)
    el = rng.uniform(*elevation_range, size=n)
    return [
        orbit_camera(a, e, resolution=resolution, distance=distance, fov_y_deg=fov_y_deg)
        for a, e in zip(az, el)
    ]


_FLIP_YZ = np.diag([1.0, -1.0, -1.0, 1.0])  # OpenCV camera axes <-> OpenGL ones


@dataclass(frozen=True)
class PinholeCamera:
    """A general pinhole camera: ``viewmat`` (4x4 world -> camera, OpenCV axes), ``K``
    (3x3, no skew, principal point anywhere) and the image size in pixels.

    What the renderer takes (like :class:`OrbitCamera`), for views that are not an orbit
    camera with a centred principal point, e.g. the input video's camera
    (:func:`crop_camera`). Arrays are float64 copies.
    """

    viewmat: np.ndarray
    K: np.ndarray  # noqa: N815 - the conventional name
    width: int
    height: int

    def __post_init__(self) -> None:
        put = object.__setattr__
        for name, shape in (("viewmat", (4, 4)), ("K", (3, 3))):
            a = np.array(getattr(self, name), dtype=np.float64)
            if a.shape != shape:
                raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
            if not np.isfinite(a).all():
                raise ValueError(f"{name} must be finite, got {a.tolist()}")
            put(self, name, a)
        K = self.K
        if K[0, 1] != 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            raise ValueError(f"K must be [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], got {K.tolist()}")
        if not (K[0, 0] > 0 and K[1, 1] > 0):
            raise ValueError(f"K focal lengths must be positive, got {K[0, 0]}, {K[1, 1]}")
        R = self.viewmat[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6) or np.linalg.det(R) <= 0:
            raise ValueError("viewmat must hold a rotation (orthonormal, det +1) in [:3, :3]")
        if not np.allclose(self.viewmat[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
            raise ValueError(f"viewmat's last row must be [0, 0, 0, 1], got {self.viewmat[3]}")
        self.viewmat[3] = [0.0, 0.0, 0.0, 1.0]
        ints = (int, np.integer)
        if not (isinstance(self.width, ints) and isinstance(self.height, ints)):
            raise TypeError(f"width/height must be int, got {self.width!r}, {self.height!r}")
        if self.width < 1 or self.height < 1:
            raise ValueError(f"width/height must be >= 1, got {self.width}x{self.height}")
        put(self, "width", int(self.width))
        put(self, "height", int(self.height))

    @property
    def c2w(self) -> np.ndarray:
        """4x4 camera-to-world matrix (OpenCV axes), float64."""
        return np.linalg.inv(self.viewmat)

    @property
    def position(self) -> np.ndarray:
        """Camera centre in world coordinates, float64 (3,)."""
        return self.c2w[:3, 3]

    @property
    def c2w_gl(self) -> np.ndarray:
        """4x4 camera-to-world with the camera axes of OpenGL, USD and glTF (x right,
        y up, looking down -z): :attr:`c2w` with its y and z columns negated."""
        return self.c2w @ _FLIP_YZ

    @classmethod
    def from_c2w_gl(cls, c2w_gl: np.ndarray, K: np.ndarray, width: int, height: int):
        """Inverse of :attr:`c2w_gl`."""
        c2w = np.asarray(c2w_gl, dtype=np.float64) @ _FLIP_YZ
        return cls(np.linalg.inv(c2w), K, width, height)

    def to_dict(self) -> dict:
        return {
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "viewmat": self.viewmat.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> PinholeCamera:
        return cls(np.asarray(d["viewmat"]), np.asarray(d["K"]), int(d["width"]), int(d["height"]))

    def project(
        self, points: Float[Tensor, "*B 3"]
    ) -> tuple[Float[Tensor, "*B 2"], Float[Tensor, "*B"]]:
        """World points -> (pixel coordinates, camera-space depth). Differentiable."""
        return project_points(points, self.viewmat, self.K)


def crop_camera(
    working: OrbitCamera | PinholeCamera,
    crop_x0: float,
    crop_y0: float,
    scale: float,
    width: int,
    height: int,
) -> PinholeCamera:
    """The camera of the full (uncropped) image whose crop ``working`` sees.

    A working pixel u comes from image pixel ``crop_x0 + u / scale`` (the same for v with
    ``crop_y0``; continuous pixel coordinates, centres at + 0.5, so the map is exact for any
    point). The pose is ``working``'s; the intrinsics become ``fx / scale`` and
    ``crop_x0 + cx / scale`` (likewise in y), and the image is ``width`` x ``height``.
    """
    if not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be positive and finite, got {scale!r}")
    if not (math.isfinite(crop_x0) and math.isfinite(crop_y0)):
        raise ValueError(f"crop_x0/crop_y0 must be finite, got {crop_x0!r}, {crop_y0!r}")
    K = np.array(working.K, dtype=np.float64)
    K_full = np.array(
        [
            [K[0, 0] / scale, 0.0, crop_x0 + K[0, 2] / scale],
            [0.0, K[1, 1] / scale, crop_y0 + K[1, 2] / scale],
            [0.0, 0.0, 1.0],
        ]
    )
    return PinholeCamera(np.array(working.viewmat, dtype=np.float64), K_full, width, height)
