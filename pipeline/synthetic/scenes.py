"""Procedural 4D scenes with known motion: bend, limb, twist, touching, swing, turn, htwist,
wave.

Each scene is a closed, outward-wound tube mesh (fixed topology) inside a sphere of radius
0.5 at frame 0, plus an analytic deformation field. The field is given by its local rigid
part: for a rest-pose point p and normalised time tau in [0, 1] it returns (R, t) with
``deformed = R @ p + t``. The vertices of every frame are exactly that field applied to the
rest vertices (evaluated in float64, returned as float32), so ``transform_at`` and
``verts_at`` agree by construction and tau = 0 is the rest pose.

The first four scenes move in the image plane of the reference camera (azimuth 0, on +Z):
in the XY plane, or about the Y axis for the twist. The last three move out of it: the
``swing`` legs swing towards and away from the camera (one passes in front of the other),
``turn`` turns rigidly about the vertical Y axis, and ``htwist`` twists about the
horizontal X axis. The seed only changes colours (hue, band phase) and
the motion amplitude by at most +-5 %; the same seed gives identical output.

The base class :class:`SyntheticScene` and the easing and rotation helpers (``ease``,
``smoothstep``, ``rot_x`` / ``rot_y`` / ``rot_z`` / ``rot_axis``) live in
:mod:`pipeline.synthetic.scene_base` and are re-exported here.
"""

from __future__ import annotations

import math

import numpy as np

from pipeline.synthetic.errors import SyntheticError
from pipeline.synthetic.primitives import (
    TubeMesh,
    capped_tube,
    capsule_along_y,
    split_ring_xy,
)
from pipeline.synthetic.scene_base import (
    SyntheticScene,
    _check_tau,
    ease,
    rot_axis,
    rot_x,
    rot_y,
    rot_z,
    smoothstep,
)

SCENES: tuple[str, ...] = ("bend", "limb", "twist", "touching", "swing", "turn", "htwist", "wave")


class BendScene(SyntheticScene):
    """A capsule on the Y axis bending smoothly into a circular arc in the XY plane.

    The centre slice stays fixed; the curvature grows to ``max_bend`` radians end to end
    (150 deg x amplitude). Every cross-section moves rigidly: its rotation about Z is
    -kappa * y, so the local rotation varies continuously along the whole length.
    """

    name = "bend"
    summary = "smooth non-rigid bend: rotation varies continuously along the length"
    _salt = 1
    radius = 0.1
    half_length = 0.35  # body; caps add ``radius`` at each end

    def _build(self):
        tube = capsule_along_y(self.half_length, self.radius, self.radius, self.radius, 40, 50, 8)
        return tube, self._colors(tube, hue_span=0.55, n_bands=10, n_sectors=6)

    @property
    def max_bend(self) -> float:
        return math.radians(150.0) * self.amplitude

    def curvature(self, tau: float) -> float:
        length = 2 * (self.half_length + self.radius)
        return self.max_bend * ease(tau) / length

    def _field(self, p, tau):
        k = self.curvature(tau)
        s = p[:, 1]
        R = rot_z(-k * s)
        if k == 0.0:
            c = np.stack([np.zeros_like(s), s, np.zeros_like(s)], 1)
        else:
            c = np.stack([2.0 * np.sin(0.5 * k * s) ** 2 / k, np.sin(k * s) / k, 0 * s], 1)
        t = c - R[:, :, 1] * s[:, None]  # c(s) - R @ (0, s, 0)
        return R, t


class LimbScene(SyntheticScene):
    """Two rigid capsule segments with an elbow at y = 0 bending up to 90 deg (x amplitude).

    The lower segment (y < -blend) is fixed, the upper (y > blend) rotates rigidly about the
    pivot (-radius, 0, 0) on the inner side of the joint; inside the blend zone the angle
    follows a smoothstep of y, so the skin stretches over the outside of the elbow and never
    folds on the inside.
    """

    name = "limb"
    summary = "articulated limb: two rigid parts and a narrow blend zone at the joint"
    _salt = 2
    radius = 0.09
    half_length = 0.36
    blend = 0.1  # half-width of the blend zone along y

    def _build(self):
        tube = capsule_along_y(self.half_length, self.radius, self.radius, self.radius, 40, 50, 8)
        return tube, self._colors(tube, hue_span=0.45, n_bands=8, n_sectors=6)

    @property
    def pivot(self) -> np.ndarray:
        return np.array([-self.radius, 0.0, 0.0])

    def joint_angle(self, tau: float) -> float:
        """Angle of the upper segment about +Z (positive: the tip moves towards -X)."""
        return math.radians(90.0) * self.amplitude * ease(tau)

    def _field(self, p, tau):
        w = smoothstep((p[:, 1] + self.blend) / (2 * self.blend))
        R = rot_z(w * self.joint_angle(tau))
        P = self.pivot
        return R, P[None] - R @ P


class TwistScene(SyntheticScene):
    """A flat rounded bar on the Y axis twisting about Y, up to 180 deg end to end.

    The bottom end (y <= -half_length) stays fixed; the angle grows linearly along the body
    to ``max_twist`` (pi x amplitude) at the top end, and the caps turn rigidly with their
    ends. Linear blend skinning collapses such a twist into a candy wrapper.
    """

    name = "twist"
    summary = "twist about an axis (180 deg): linear blend skinning collapses, DQS does not"
    _salt = 3
    half_x = 0.16
    half_z = 0.07
    half_length = 0.36
    cap_length = 0.07

    def _build(self):
        tube = capsule_along_y(
            self.half_length, self.cap_length, self.half_x, self.half_z, 40, 56, 6, exponent=4.0
        )
        return tube, self._colors(tube, hue_span=0.6, n_bands=9, n_sectors=8)

    @property
    def max_twist(self) -> float:
        return math.pi * self.amplitude

    def twist_angle(self, y: np.ndarray | float, tau: float) -> np.ndarray:
        """Rotation angle about +Y at height y (rest pose) and time tau."""
        u = np.clip(
            (np.asarray(y, dtype=np.float64) + self.half_length) / (2 * self.half_length), 0, 1
        )
        return self.max_twist * ease(_check_tau(tau)) * u

    def _field(self, p, tau):
        return rot_y(self.twist_angle(p[:, 1], tau)), np.zeros_like(p)


class TouchingScene(SyntheticScene):
    """A "C" (split ring) whose two arm tips are a small gap apart at the top.

    The tips are ~0.02 apart in space (2.5 % of the object's size) but ~1.7 apart along
    the surface, so Euclidean neighbours tie together parts that move differently. The
    bottom of the ring is fixed; each arm rotates outward (opening the gap) about a hinge
    on the centreline at ring angle +-50 deg, blended in over ring angles 30..70 deg:
    the right arm by 30 deg x ease(tau), the left by 18 deg x sin(pi tau) (out and back).
    """

    name = "touching"
    summary = "two parts nearly touch: Euclidean neighbours are wrong, geodesic ones right"
    _salt = 4
    ring_radius = 0.33
    tube_radius = 0.075
    target_gap = 0.02
    blend_deg = (30.0, 70.0)

    @property
    def gap_angle(self) -> float:
        return math.asin((self.target_gap + 2 * self.tube_radius) / (2 * self.ring_radius))

    @property
    def gap(self) -> float:
        """Analytic rest gap between the two tip hemispheres (the mesh is inscribed)."""
        return 2 * self.ring_radius * math.sin(self.gap_angle) - 2 * self.tube_radius

    def _build(self):
        tube = split_ring_xy(self.ring_radius, self.tube_radius, self.gap_angle, 32, 100, 7)
        return tube, self._colors(tube, hue_span=0.8, n_bands=14, n_sectors=6)

    def _landmarks(self, tube):
        return {"tip_left": tube.first_pole, "tip_right": tube.last_pole}

    def arm_angles(self, tau: float) -> tuple[float, float]:
        """Opening angles (left, right) in radians; positive opens the gap."""
        a = math.radians(30.0) * self.amplitude
        return 0.6 * a * math.sin(math.pi * tau), a * ease(tau)

    def hinge(self, side: int) -> np.ndarray:
        """Hinge point of the right (side = +1) or left (side = -1) arm."""
        psi = math.radians(0.5 * sum(self.blend_deg))
        return self.ring_radius * np.array([side * math.sin(psi), -math.cos(psi), 0.0])

    def _field(self, p, tau):
        psi = np.arctan2(p[:, 0], -p[:, 1])  # 0 at the bottom, > 0 towards +X
        lo, hi = (math.radians(d) for d in self.blend_deg)
        w = smoothstep((np.abs(psi) - lo) / (hi - lo))
        left, right = self.arm_angles(tau)
        right_side = psi >= 0
        # opening: the right arm turns clockwise about +Z, the left counter-clockwise
        angle = np.where(right_side, -right * w, left * w)
        R = rot_z(angle)
        h = np.where(right_side[:, None], self.hinge(+1)[None], self.hinge(-1)[None])
        return R, h - np.einsum("mij,mj->mi", R, h)


class SwingScene(SyntheticScene):
    """Two legs hanging from a common top ("∩" tube), swinging towards and away from the camera.

    One closed tube: the left leg (x = -leg_x) runs up from its foot, a half-circle bridge of
    radius ``leg_x`` joins it to the right leg (x = +leg_x), which runs down to its foot. Each
    leg below ``hip_y - blend`` swings rigidly about a horizontal axis through its hip point
    (+-leg_x, hip_y, 0); the angle is blended in with a smoothstep over |y - hip_y| < blend,
    and the bridge above stays fixed. Angles: left +A sin(2 pi tau), right -A sin(2 pi tau),
    A = 40 deg x amplitude. The swing axis is the X axis turned by ``axis_tilt_deg`` about Y,
    so the feet move mostly in +-Z (towards / away from the camera) and also in x: at
    tau = 0.25 they move towards each other and the right leg (in front) hides part of the
    left one in the reference view; at tau = 0.75 they move apart. The legs never touch.
    """

    name = "swing"
    summary = "two legs swing towards / away from the camera; one passes in front of the other"
    _salt = 5
    radius = 0.08  # leg tube radius
    leg_x = 0.12  # leg centrelines at x = +-leg_x (inner gap 2 * (leg_x - radius) = 0.08)
    top_y = 0.10  # the legs' straight part ends here; the bridge (half circle) is above
    foot_y = -0.30  # centre of the foot hemisphere
    hip_y = 0.0
    blend = 0.1
    max_swing_deg = 40.0
    axis_tilt_deg = 30.0

    def _build(self):
        n_leg, n_arc = 34, 30
        y_leg = np.linspace(self.foot_y, self.top_y, n_leg)
        psi = np.linspace(0.0, math.pi, n_arc + 2)[1:-1]  # 0: left leg top, pi: right leg top
        zeros = np.zeros(n_leg)
        left = np.stack([np.full(n_leg, -self.leg_x), y_leg, zeros], 1)
        arc = np.stack(
            [-self.leg_x * np.cos(psi), self.top_y + self.leg_x * np.sin(psi), 0 * psi], 1
        )
        right = np.stack([np.full(n_leg, self.leg_x), y_leg[::-1], zeros], 1)
        centres = np.concatenate([left, arc, right], 0)
        normals = np.concatenate(
            [
                np.tile([-1.0, 0.0, 0.0], (n_leg, 1)),
                np.stack([-np.cos(psi), np.sin(psi), 0 * psi], 1),
                np.tile([1.0, 0.0, 0.0], (n_leg, 1)),
            ],
            0,
        )
        hw = np.full((centres.shape[0], 2), self.radius)
        tube = capped_tube(centres, normals, hw, 28, 7)
        return tube, self._colors(tube, hue_span=0.7, n_bands=16, n_sectors=6)

    def _landmarks(self, tube):
        return {"foot_left": tube.first_pole, "foot_right": tube.last_pole}

    @property
    def axis(self) -> np.ndarray:
        """Unit swing axis (both legs): +X turned by -axis_tilt_deg about +Y."""
        b = math.radians(self.axis_tilt_deg)
        return np.array([math.cos(b), 0.0, math.sin(b)])

    def hip(self, side: int) -> np.ndarray:
        """Pivot of the right (side = +1) or left (side = -1) leg."""
        return np.array([side * self.leg_x, self.hip_y, 0.0])

    def leg_angles(self, tau: float) -> tuple[float, float]:
        """Swing angles (left, right) in radians about ``axis`` (right-handed)."""
        a = math.radians(self.max_swing_deg) * self.amplitude * math.sin(2 * math.pi * tau)
        return a, -a

    def _field(self, p, tau):
        w = smoothstep((self.hip_y + self.blend - p[:, 1]) / (2 * self.blend))
        left, right = self.leg_angles(tau)
        right_side = p[:, 0] >= 0
        R = rot_axis(self.axis, np.where(right_side, right, left) * w)
        h = np.where(right_side[:, None], self.hip(+1)[None], self.hip(-1)[None])
        return R, h - np.einsum("mij,mj->mi", R, h)


class TurnScene(SyntheticScene):
    """An asymmetric bent, tapered tube turning rigidly about the vertical Y axis.

    The centreline rises along Y, leans towards +X and curls towards the camera (+Z) near the
    top; the elliptical cross-section tapers upwards. The body is nowhere rotationally
    symmetric about Y, so its silhouette and visible texture change as it turns by
    ``turn_angle(tau)`` = 60 deg x amplitude x sin(2 pi tau) about the Y axis through the
    origin (R the same everywhere, t = 0), exposing sides the first frame hid.
    """

    name = "turn"
    summary = "rigid turn about the vertical axis (+-60 deg): hidden sides come into view"
    _salt = 6
    max_turn_deg = 60.0

    def centreline(self, u: np.ndarray) -> np.ndarray:
        """Rest centreline at u in [-1, 1] (bottom to top), [n, 3]."""
        u = np.asarray(u, dtype=np.float64)
        return np.stack([0.06 * u, 0.32 * u, 0.14 * ((u + 1) / 2) ** 3 - 0.04], -1)

    def _build(self):
        u = np.linspace(-1.0, 1.0, 80)
        centres = self.centreline(u)
        taper = 1.0 - 0.35 * (u + 1) / 2
        hw = np.stack([0.13 * taper, 0.085 * taper], 1)
        normals = np.tile([1.0, 0.0, 0.0], (u.shape[0], 1))
        tube = capped_tube(centres, normals, hw, 32, 8, exponent=2.5)
        return tube, self._colors(tube, hue_span=0.6, n_bands=10, n_sectors=8)

    def turn_angle(self, tau: float) -> float:
        """Rotation angle about +Y in radians (positive: the front turns towards +X)."""
        tau = _check_tau(tau)
        return math.radians(self.max_turn_deg) * self.amplitude * math.sin(2 * math.pi * tau)

    def _field(self, p, tau):
        R = np.broadcast_to(rot_y(np.array(self.turn_angle(tau))), (p.shape[0], 3, 3))
        return R.copy(), np.zeros_like(p)


class HTwistScene(SyntheticScene):
    """The twist bar lying along X, twisting about the horizontal X axis by up to 180 deg.

    A flat rounded bar (half-widths 0.16 in Y x 0.07 in Z, so it faces the camera at rest,
    superellipse exponent 4; body x in [-half_length, half_length] plus caps). The left end
    (x <= -half_length) stays fixed; the angle about +X grows linearly along the body to
    ``max_twist`` x ease(tau) at the right end (pi x amplitude), the caps turning rigidly
    with their ends. The wide faces turn away from the camera: the motion leaves the image
    plane.
    """

    name = "htwist"
    summary = "twist about the horizontal X axis (180 deg): the faces turn away from the camera"
    _salt = 7
    half_y = 0.16
    half_z = 0.07
    half_length = 0.36
    cap_length = 0.07

    def _build(self):
        t = capsule_along_y(
            self.half_length, self.cap_length, self.half_y, self.half_z, 40, 56, 6, exponent=4.0
        )
        # turn the capsule by -90 deg about Z: (x, y, z) -> (y, -x, z); its axis becomes X
        # (first pole at -X) and its wide side Y
        v = np.stack([t.verts[:, 1], -t.verts[:, 0], t.verts[:, 2]], 1)
        tube = TubeMesh(v, t.faces, t.s, t.phi, t.first_pole, t.last_pole)
        return tube, self._colors(tube, hue_span=0.6, n_bands=9, n_sectors=8)

    def _landmarks(self, tube):
        return {"left": tube.first_pole, "right": tube.last_pole}

    @property
    def max_twist(self) -> float:
        return math.pi * self.amplitude

    def twist_angle(self, x: np.ndarray | float, tau: float) -> np.ndarray:
        """Rotation angle about +X at rest position x and time tau."""
        u = np.clip(
            (np.asarray(x, dtype=np.float64) + self.half_length) / (2 * self.half_length), 0, 1
        )
        return self.max_twist * ease(_check_tau(tau)) * u

    def _field(self, p, tau):
        return rot_x(self.twist_angle(p[:, 0], tau)), np.zeros_like(p)


class WaveScene(SyntheticScene):
    """A capsule on the Y axis with a bend that travels along it (a crawling motion).

    The curvature is a cos² bump of half-width ``bump_halfwidth`` along y whose centre moves
    from y = -0.3 to y = +0.3 over tau, with a total turn of ``max_turn`` (90 deg x
    amplitude) that ramps in over the first quarter of tau (smoothstep). The centre slice
    stays fixed, so while the bump is below it the lower end is swung out, and once the bump
    has passed it the upper end is: which part moves changes over time. Every cross-section
    moves rigidly: rotation about Z by -theta(y, tau), theta the curvature integrated from 0.
    """

    name = "wave"
    summary = "travelling bend: where the object bends moves along it over time"
    _salt = 8
    radius = 0.08
    half_length = 0.36  # body; caps add ``radius`` at each end
    bump_halfwidth = 0.25
    _grid = np.linspace(-0.5, 0.5, 4001)

    def _build(self):
        tube = capsule_along_y(self.half_length, self.radius, self.radius, self.radius, 40, 50, 8)
        return tube, self._colors(tube, hue_span=0.5, n_bands=12, n_sectors=6)

    @property
    def max_turn(self) -> float:
        return math.radians(90.0) * self.amplitude

    def bump_centre(self, tau: float) -> float:
        return -0.3 + 0.6 * _check_tau(tau)

    @staticmethod
    def _window_cdf(x: np.ndarray) -> np.ndarray:
        """Integral of cos²(pi u / 2) over u in [-1, x], clipped to [0, 1] (its total is 1)."""
        x = np.clip(x, -1.0, 1.0)
        return 0.5 * (x + 1.0) + np.sin(np.pi * x) / (2.0 * np.pi)

    def _bump(self, tau: float) -> tuple[float, float, float]:
        """(total turn so far, half-width, centre) of the bump at tau."""
        tau = _check_tau(tau)
        a = self.max_turn * float(smoothstep(np.array(tau / 0.25)))
        return a, self.bump_halfwidth, self.bump_centre(tau)

    def turn_angle(self, y: np.ndarray | float, tau: float) -> np.ndarray:
        """Cross-section rotation theta (radians) at rest height y: the curvature
        integrated from the fixed centre slice y = 0."""
        a, w, c = self._bump(tau)
        y = np.asarray(y, dtype=np.float64)
        return a * (self._window_cdf((y - c) / w) - self._window_cdf(np.array(-c / w)))

    def curvature(self, y: np.ndarray | float, tau: float) -> np.ndarray:
        """d theta / dy at rest height y."""
        a, w, c = self._bump(tau)
        x = (np.asarray(y, dtype=np.float64) - c) / w
        return np.where(np.abs(x) <= 1.0, a / w * np.cos(0.5 * np.pi * x) ** 2, 0.0)

    def _centreline(self, tau: float) -> tuple[np.ndarray, np.ndarray]:
        """The bent centre line on the grid: c(y) = integral from 0 of (sin, cos)(theta)."""
        g = self._grid
        th = self.turn_angle(g, tau)
        mid = 0.5 * np.diff(g)
        cx = np.concatenate([[0.0], np.cumsum(mid * (np.sin(th[1:]) + np.sin(th[:-1])))])
        cy = np.concatenate([[0.0], np.cumsum(mid * (np.cos(th[1:]) + np.cos(th[:-1])))])
        i0 = int(np.argmin(np.abs(g)))  # the grid holds y = 0 exactly
        return cx - cx[i0], cy - cy[i0]

    def _field(self, p, tau):
        s = p[:, 1]
        if _check_tau(tau) == 0.0:  # the rest pose exactly (the integrated line is not)
            return np.broadcast_to(np.eye(3), (len(s), 3, 3)).copy(), np.zeros_like(p)
        R = rot_z(-self.turn_angle(s, tau))
        cx, cy = self._centreline(tau)
        c = np.stack([np.interp(s, self._grid, cx), np.interp(s, self._grid, cy), 0 * s], 1)
        t = c - R[:, :, 1] * s[:, None]  # c(y) - R @ (0, y, 0)
        return R, t


_REGISTRY: dict[str, type[SyntheticScene]] = {
    cls.name: cls
    for cls in (
        BendScene,
        LimbScene,
        TwistScene,
        TouchingScene,
        SwingScene,
        TurnScene,
        HTwistScene,
        WaveScene,
    )
}


def get_scene(name: str, seed: int = 0) -> SyntheticScene:
    """The scene called ``name`` (one of SCENES) for ``seed``."""
    if name not in _REGISTRY:
        raise SyntheticError(f"unknown scene {name!r}; choose one of {', '.join(SCENES)}")
    return _REGISTRY[name](seed)
