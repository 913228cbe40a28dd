"""Closed tube meshes swept along a centreline, and their procedural vertex colours.

A tube is a stack of rings (one cross-section each) between two pole vertices, so the
mesh is a closed genus-0 surface: watertight, no boundary, every edge shared by exactly
two faces. Faces are wound counter-clockwise seen from outside (outward normals); the
builder checks the signed volume and fixes the winding if a caller's frame is mirrored.
All arrays are numpy float64 / int64; the scenes convert to torch at their boundary.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from pipeline.synthetic.errors import SyntheticError


@dataclass(frozen=True)
class TubeMesh:
    """A closed tube: vertices, faces and the (s, phi) surface coordinates of each vertex.

    ``s`` runs from 0 at the first pole to 1 at the last along the tube; ``phi`` is the
    angle around the cross-section in [0, 2 pi) (0 at the poles).
    """

    verts: np.ndarray  # float64 [V, 3]
    faces: np.ndarray  # int64 [F, 3]
    s: np.ndarray  # float64 [V]
    phi: np.ndarray  # float64 [V]
    first_pole: int
    last_pole: int


def superellipse_section(n_around: int, exponent: float = 2.0) -> np.ndarray:
    """Unit cross-section points [n_around, 2]; exponent 2 is a circle, 4 a rounded square."""
    if n_around < 3:
        raise SyntheticError(f"n_around must be >= 3, got {n_around}")
    if not exponent >= 1.0:
        raise SyntheticError(f"exponent must be >= 1, got {exponent}")
    phi = 2.0 * math.pi * np.arange(n_around) / n_around
    c, s = np.cos(phi), np.sin(phi)
    e = 2.0 / exponent
    return np.stack([np.sign(c) * np.abs(c) ** e, np.sign(s) * np.abs(s) ** e], axis=1)


def signed_volume(verts: np.ndarray, faces: np.ndarray) -> float:
    """Volume enclosed by a closed mesh; positive when faces wind outward (CCW outside)."""
    a, b, c = (verts[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def sweep_tube(
    centres: np.ndarray,
    normals: np.ndarray,
    binormals: np.ndarray,
    half_widths: np.ndarray,
    section: np.ndarray,
    first_pole: np.ndarray,
    last_pole: np.ndarray,
    ring_s: np.ndarray,
) -> TubeMesh:
    """Rings ``centres[k] + hw[k, 0] * x * normals[k] + hw[k, 1] * z * binormals[k]``.

    ``section`` [n_around, 2] holds the unit cross-section (x, z); ``half_widths`` [n, 2] the
    per-ring scale along (normal, binormal); ``ring_s`` [n] the ring's length coordinate in
    (0, 1). The poles close the tube at both ends (s = 0 and s = 1).
    """
    n = centres.shape[0]
    m = section.shape[0]
    if n < 2 or m < 3:
        raise SyntheticError(f"need >= 2 rings of >= 3 points, got {n} rings of {m}")
    for name, arr, shape in (
        ("normals", normals, (n, 3)),
        ("binormals", binormals, (n, 3)),
        ("half_widths", half_widths, (n, 2)),
        ("ring_s", ring_s, (n,)),
    ):
        if arr.shape != shape:
            raise SyntheticError(f"{name} must have shape {shape}, got {arr.shape}")
    rings = (
        centres[:, None, :]
        + (half_widths[:, None, 0] * section[None, :, 0])[..., None] * normals[:, None, :]
        + (half_widths[:, None, 1] * section[None, :, 1])[..., None] * binormals[:, None, :]
    )  # [n, m, 3]
    verts = np.concatenate([first_pole[None], rings.reshape(-1, 3), last_pole[None]], axis=0)
    last = 1 + n * m

    def ring_index(k: int | np.ndarray, j: int | np.ndarray) -> np.ndarray:
        return 1 + np.asarray(k) * m + np.asarray(j) % m

    j = np.arange(m)
    faces = [np.stack([np.zeros(m, dtype=np.int64), ring_index(0, j + 1), ring_index(0, j)], 1)]
    for k in range(n - 1):
        a, b = ring_index(k, j), ring_index(k, j + 1)
        c, d = ring_index(k + 1, j + 1), ring_index(k + 1, j)
        faces.append(np.stack([a, b, c], 1))
        faces.append(np.stack([a, c, d], 1))
    faces.append(np.stack([np.full(m, last), ring_index(n - 1, j), ring_index(n - 1, j + 1)], 1))
    f = np.concatenate(faces, axis=0).astype(np.int64)
    if signed_volume(verts, f) < 0:  # the caller's (normal, binormal) frame is left-handed
        f = f[:, [0, 2, 1]]
    phi = 2.0 * math.pi * np.arange(m) / m
    s = np.concatenate([[0.0], np.repeat(ring_s, m), [1.0]])
    phis = np.concatenate([[0.0], np.tile(phi, n), [0.0]])
    return TubeMesh(verts, f, s, phis, 0, last)


def capsule_along_y(
    half_length: float,
    cap_length: float,
    half_x: float,
    half_z: float,
    n_around: int,
    n_body: int,
    n_cap: int,
    exponent: float = 2.0,
) -> TubeMesh:
    """A straight tube on the Y axis: body y in [-half_length, half_length] + rounded caps.

    The caps are half-ellipsoids of length ``cap_length``; the poles sit at
    y = +-(half_length + cap_length). Cross-section half-widths along X and Z.
    """
    if n_body < 2 or n_cap < 2:
        raise SyntheticError(f"need n_body >= 2 and n_cap >= 2, got {n_body}, {n_cap}")
    theta = 0.5 * math.pi * np.arange(1, n_cap) / n_cap  # (0, pi/2), poles excluded
    y_body = np.linspace(-half_length, half_length, n_body)
    y = np.concatenate(
        [
            -half_length - cap_length * np.sin(theta[::-1]),
            y_body,
            half_length + cap_length * np.sin(theta),
        ]
    )
    scale = np.concatenate([np.cos(theta[::-1]), np.ones(n_body), np.cos(theta)])
    n = y.shape[0]
    centres = np.stack([np.zeros(n), y, np.zeros(n)], 1)
    ex = np.tile([1.0, 0.0, 0.0], (n, 1))
    ez = np.tile([0.0, 0.0, 1.0], (n, 1))
    hw = np.stack([half_x * scale, half_z * scale], 1)
    total = half_length + cap_length
    ring_s = (y + total) / (2 * total)
    return sweep_tube(
        centres,
        ex,
        ez,
        hw,
        superellipse_section(n_around, exponent),
        np.array([0.0, -total, 0.0]),
        np.array([0.0, total, 0.0]),
        ring_s,
    )


def split_ring_xy(
    ring_radius: float,
    tube_radius: float,
    gap_angle: float,
    n_around: int,
    n_body: int,
    n_cap: int,
) -> TubeMesh:
    """A "C": a round tube along a circle of ``ring_radius`` in the XY plane, open at the top.

    The centreline runs over the ring angle psi in [-(pi - gap_angle), pi - gap_angle],
    psi = 0 at the bottom (0, -R, 0) and psi > 0 towards +X; each end is closed by a
    hemisphere of ``tube_radius``. s = 0 is the left tip (x < 0), s = 1 the right tip.
    """
    if not 0.0 < gap_angle < 0.5 * math.pi:
        raise SyntheticError(f"gap_angle must be in (0, pi/2), got {gap_angle}")
    psi_end = math.pi - gap_angle
    psi = np.linspace(-psi_end, psi_end, n_body)

    def centre(p: np.ndarray) -> np.ndarray:
        return ring_radius * np.stack([np.sin(p), -np.cos(p), np.zeros_like(p)], -1)

    def tangent(p: np.ndarray) -> np.ndarray:  # d centre / d psi, unit
        return np.stack([np.cos(p), np.sin(p), np.zeros_like(p)], -1)

    theta = 0.5 * math.pi * np.arange(1, n_cap) / n_cap
    c0, c1 = centre(np.array(-psi_end)), centre(np.array(psi_end))
    t0, t1 = -tangent(np.array(-psi_end)), tangent(np.array(psi_end))  # outward at the ends
    cap0 = c0 + tube_radius * np.sin(theta[::-1])[:, None] * t0
    cap1 = c1 + tube_radius * np.sin(theta)[:, None] * t1
    centres = np.concatenate([cap0, centre(psi), cap1], 0)
    scale = np.concatenate([np.cos(theta[::-1]), np.ones(n_body), np.cos(theta)])
    radial = np.stack([np.sin(psi), -np.cos(psi), np.zeros_like(psi)], -1)  # outward in-plane
    normals = np.concatenate(
        [np.repeat(radial[:1], n_cap - 1, 0), radial, np.repeat(radial[-1:], n_cap - 1, 0)], 0
    )
    n = centres.shape[0]
    binormals = np.tile([0.0, 0.0, 1.0], (n, 1))
    # length coordinate: arc length over caps + body, normalised
    arc_body = ring_radius * (psi + psi_end)
    total = 2 * ring_radius * psi_end + 2 * tube_radius
    ring_s = (
        np.concatenate(
            [
                tube_radius * (1 - np.sin(theta[::-1])),
                tube_radius + arc_body,
                tube_radius + 2 * ring_radius * psi_end + tube_radius * np.sin(theta),
            ]
        )
        / total
    )
    hw = np.stack([tube_radius * scale, tube_radius * scale], 1)
    return sweep_tube(
        centres,
        normals,
        binormals,
        hw,
        superellipse_section(n_around, 2.0),
        c0 + tube_radius * t0,
        c1 + tube_radius * t1,
        ring_s,
    )


def capped_tube(
    centres: np.ndarray,
    normals: np.ndarray,
    half_widths: np.ndarray,
    n_around: int,
    n_cap: int,
    *,
    exponent: float = 2.0,
) -> TubeMesh:
    """A tube along a polyline centreline [n, 3], closed by half-ellipsoid caps at both ends.

    ``normals`` [n, 3] give the direction of the section's first axis (made orthogonal to
    the centreline's tangent here); the second axis is tangent x normal. ``half_widths``
    [n, 2] scale the unit ``superellipse_section(n_around, exponent)`` along them. Each cap
    is as long as the mean half-width of its end ring; its poles sit on the end tangents.
    ``s`` is the arc length along caps + centreline, normalised to [0, 1].
    """
    centres = np.asarray(centres, dtype=np.float64)
    n = centres.shape[0]
    if centres.ndim != 2 or centres.shape[1] != 3 or n < 2:
        raise SyntheticError(f"centres must have shape (n >= 2, 3), got {centres.shape}")
    if n_cap < 2:
        raise SyntheticError(f"need n_cap >= 2, got {n_cap}")
    for name, arr, shape in (("normals", normals, (n, 3)), ("half_widths", half_widths, (n, 2))):
        if np.shape(arr) != shape:
            raise SyntheticError(f"{name} must have shape {shape}, got {np.shape(arr)}")
    tangents = np.gradient(centres, axis=0)
    tangents /= np.linalg.norm(tangents, axis=1, keepdims=True)
    nrm = normals - np.einsum("ij,ij->i", normals, tangents)[:, None] * tangents
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    binormals = np.cross(tangents, nrm)
    hw = np.asarray(half_widths, dtype=np.float64)

    theta = 0.5 * math.pi * np.arange(1, n_cap) / n_cap  # (0, pi/2), poles excluded
    len0, len1 = float(hw[0].mean()), float(hw[-1].mean())
    t0, t1 = -tangents[0], tangents[-1]  # outward at the ends
    rev = theta[::-1]
    cap0 = centres[0] + len0 * np.sin(rev)[:, None] * t0
    cap1 = centres[-1] + len1 * np.sin(theta)[:, None] * t1
    all_centres = np.concatenate([cap0, centres, cap1], 0)
    k = n_cap - 1
    all_normals = np.concatenate([np.repeat(nrm[:1], k, 0), nrm, np.repeat(nrm[-1:], k, 0)], 0)
    all_binormals = np.concatenate(
        [np.repeat(binormals[:1], k, 0), binormals, np.repeat(binormals[-1:], k, 0)], 0
    )
    all_hw = np.concatenate(
        [hw[:1] * np.cos(rev)[:, None], hw, hw[-1:] * np.cos(theta)[:, None]], 0
    )
    arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(centres, axis=0), axis=1))])
    total = len0 + arc[-1] + len1
    cap_s0 = len0 * (1 - np.sin(rev))
    cap_s1 = len0 + arc[-1] + len1 * np.sin(theta)
    ring_s = np.concatenate([cap_s0, len0 + arc, cap_s1]) / total
    return sweep_tube(
        all_centres,
        all_normals,
        all_binormals,
        all_hw,
        superellipse_section(n_around, exponent),
        centres[0] + len0 * t0,
        centres[-1] + len1 * t1,
        ring_s,
    )


def hsv_to_rgb(h: np.ndarray, s: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vectorised HSV -> RGB, all in [0, 1] (hue wraps). Returns [..., 3]."""
    h = np.mod(h, 1.0) * 6.0
    i = np.floor(h).astype(np.int64) % 6
    f = h - np.floor(h)
    p, q, t = v * (1 - s), v * (1 - s * f), v * (1 - s * (1 - f))
    table = np.stack(
        [
            np.stack([v, t, p], -1),
            np.stack([q, v, p], -1),
            np.stack([p, v, t], -1),
            np.stack([p, q, v], -1),
            np.stack([t, p, v], -1),
            np.stack([v, p, q], -1),
        ],
        0,
    )
    return np.take_along_axis(table, i[None, ..., None].repeat(3, -1), 0)[0]


def banded_colors(
    s: np.ndarray,
    phi: np.ndarray,
    *,
    hue0: float,
    hue_span: float,
    n_bands: int,
    n_sectors: int,
    phase: float,
) -> np.ndarray:
    """Texture-like vertex colours: a hue gradient along s and a checker of bands x sectors.

    The checker alternates brightness and saturation so that image gradients exist in both
    surface directions (photometric fitting needs them); a soft sine ripple breaks the
    piecewise-constant look. Returns float64 [V, 3] in [0, 1].
    """
    band = np.floor(s * n_bands + phase).astype(np.int64)
    sector = np.floor(phi / (2 * math.pi) * n_sectors + phase).astype(np.int64)
    check = (band + sector) % 2
    ripple = 0.5 + 0.5 * np.sin(2 * math.pi * (3.0 * s + phi / (2 * math.pi)) + 7.0 * phase)
    hue = hue0 + hue_span * s + 0.04 * ripple
    sat = np.where(check == 1, 0.80, 0.50) + 0.1 * ripple
    val = np.where(check == 1, 0.95, 0.62) - 0.08 * ripple
    return np.clip(hsv_to_rgb(hue, np.clip(sat, 0, 1), np.clip(val, 0, 1)), 0.0, 1.0)
