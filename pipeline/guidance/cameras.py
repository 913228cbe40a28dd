"""The relative camera a Zero123-family model is conditioned on (docs/guidance.md §2).

Our world is Y up; azimuth 0 puts the camera on +Z and grows towards +X, elevation grows
towards +Y (``pipeline.conventions.cameras``). Zero123 describes a view by its polar angle
θ = 90° − elevation, its azimuth φ and its distance r, and conditions on the change from
the input (conditioning) view c to the target view v. Both azimuths turn the same way about
the up axis (right-handed), so Δφ needs no sign flip:

- ``zero123`` (Zero123 / Zero123-XL): ``[rad(θ_v − θ_c), sin Δφ, cos Δφ, r_v − r_c]``
- ``stable_zero123`` (Stable-Zero123): ``[rad(θ_v − θ_c), sin Δφ, cos Δφ, rad(θ_c)]``, the
  last entry the conditioning view's own polar angle instead of the distance change.

with θ_v − θ_c = el_c − el_v and Δφ = az_v − az_c (degrees before ``rad``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import Tensor

from pipeline.guidance.errors import GuidanceError

Embedding = Literal["zero123", "stable_zero123"]
EMBEDDINGS: tuple[Embedding, ...] = ("zero123", "stable_zero123")


@dataclass(frozen=True)
class ViewAngles:
    """A camera's place on its orbit: elevation and azimuth in degrees, distance."""

    elevation_deg: float
    azimuth_deg: float
    distance: float


def view_angles(camera: Any) -> ViewAngles:
    """The orbit angles of any camera with a ``position`` (``OrbitCamera``,
    ``PinholeCamera``): position = r (cos el sin az, sin el, cos el cos az)."""
    x, y, z = (float(v) for v in np.asarray(camera.position, dtype=np.float64))
    r = math.sqrt(x * x + y * y + z * z)
    if not (r > 0 and math.isfinite(r)):
        raise GuidanceError(f"camera position must be finite and away from the origin, got {r}")
    return ViewAngles(
        math.degrees(math.asin(max(-1.0, min(1.0, y / r)))), math.degrees(math.atan2(x, z)), r
    )


def camera_embedding(cond: ViewAngles, targets: Sequence[ViewAngles], kind: Embedding) -> Tensor:
    """The [B, 4] float32 camera rows of ``targets`` relative to ``cond`` (module doc)."""
    if kind not in EMBEDDINGS:
        raise GuidanceError(f"camera embedding must be one of {EMBEDDINGS}, got {kind!r}")
    rows = []
    for v in targets:
        d_polar = math.radians(cond.elevation_deg - v.elevation_deg)
        d_az = math.radians(v.azimuth_deg - cond.azimuth_deg)
        last = (
            v.distance - cond.distance
            if kind == "zero123"
            else math.radians(90.0 - cond.elevation_deg)
        )
        rows.append([d_polar, math.sin(d_az), math.cos(d_az), last])
    return torch.tensor(rows, dtype=torch.float32).reshape(len(rows), 4)
