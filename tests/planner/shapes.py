"""Test shapes with analytic descriptions, independent of the planner's geometry.

Each shape is a stack of z-ranges (z_lo, z_hi, d) where d(xy) is the exact 2-D inside distance of
the footprint (positive inside), plus an optional frustum described by its radius R(z). Meshes are
made with manifold3d, extended 1 mm above the skin like a real implant model.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import manifold3d as m3
import numpy as np

from ronaf.planner.cavity import manifold_to_mesh, soundbridge_dummy

MM = 1e-3
SEG = 512


def disc_d(cx, cy, R):
    return lambda xy: R - np.hypot(xy[:, 0] - cx, xy[:, 1] - cy)


@dataclass
class Shape:
    name: str
    mesh: object
    prisms: list  # (z_lo, z_hi, d) with d: (N,2) -> (N,) inside distance
    radius_of_z: Callable | None = None  # frustum: R(z) of a disc centred at 0
    z_floor_of_xy: Callable | None = None  # depth of the floor at xy (bare shape)


def _cyl(R, depth):
    return m3.Manifold.cylinder(depth + 1 * MM, R, R, SEG).translate((0, 0, -depth))


def _seg_dist(xy, a, b):
    a, b = np.asarray(a, float), np.asarray(b, float)
    ab = b - a
    t = np.clip(((xy - a) @ ab) / (ab @ ab), 0, 1)
    return np.linalg.norm(xy - (a + t[:, None] * ab), axis=1)


def dummy() -> Shape:
    """Rectangle x in [-13, 5] mm, |y| <= 8 mm, with a semicircle of radius 8 mm at x = 5 mm."""
    def d(xy):
        L, W, c = -13 * MM, 8 * MM, np.array([5 * MM, 0.0])
        segs = [_seg_dist(xy, (L, -W), (L, W)), _seg_dist(xy, (L, W), (c[0], W)), _seg_dist(xy, (L, -W), (c[0], -W))]
        rel = xy - c
        rho = np.hypot(*rel.T)
        arc = np.where(rel[:, 0] >= 0, np.abs(W - rho),
                       np.minimum(np.hypot(rel[:, 0], rel[:, 1] - W), np.hypot(rel[:, 0], rel[:, 1] + W)))
        dist = np.minimum.reduce(segs + [arc])
        inside = ((xy[:, 0] >= L) & (xy[:, 0] <= c[0]) & (np.abs(xy[:, 1]) <= W)) | (rho <= W)
        return np.where(inside, dist, -dist)
    return Shape("dummy", soundbridge_dummy(), [(-4 * MM, 0.0, d)], z_floor_of_xy=lambda xy: np.full(len(xy), -4 * MM))


def disc() -> Shape:
    return Shape("disc", manifold_to_mesh(_cyl(5 * MM, 2 * MM)), [(-2 * MM, 0.0, disc_d(0, 0, 5 * MM))],
                 z_floor_of_xy=lambda xy: np.full(len(xy), -2 * MM))


def island() -> Shape:
    solid = _cyl(7 * MM, 2 * MM) - m3.Manifold.cylinder(5 * MM, 2 * MM, 2 * MM, SEG).translate((0, 0, -3 * MM))
    def d(xy):
        return np.minimum(7 * MM - np.hypot(*xy.T), np.hypot(*xy.T) - 2 * MM)
    return Shape("island", manifold_to_mesh(solid), [(-2 * MM, 0.0, d)], z_floor_of_xy=lambda xy: np.full(len(xy), -2 * MM))


def two_pockets() -> Shape:
    solid = _cyl(4 * MM, 1.5 * MM).translate((-6 * MM, 0, 0)) + _cyl(4 * MM, 1.5 * MM).translate((6 * MM, 0, 0))
    def d(xy):
        return np.maximum(disc_d(-6 * MM, 0, 4 * MM)(xy), disc_d(6 * MM, 0, 4 * MM)(xy))
    return Shape("two_pockets", manifold_to_mesh(solid), [(-1.5 * MM, 0.0, d)],
                 z_floor_of_xy=lambda xy: np.full(len(xy), -1.5 * MM))


def stepped() -> Shape:
    solid = _cyl(6 * MM, 1 * MM) + _cyl(3 * MM, 2.5 * MM)
    prisms = [(-1 * MM, 0.0, disc_d(0, 0, 6 * MM)), (-2.5 * MM, -1 * MM, disc_d(0, 0, 3 * MM))]
    def floor(xy):
        return np.where(np.hypot(*xy.T) < 3 * MM, -2.5 * MM, -1 * MM)
    return Shape("stepped", manifold_to_mesh(solid), prisms, z_floor_of_xy=floor)


def sloped() -> Shape:
    """A frustum: radius 6 mm at the skin, 3.5 mm at the 2.5 mm deep floor (45 degree wall)."""
    Rt, Rb, D = 6 * MM, 3.5 * MM, 2.5 * MM
    solid = m3.Manifold.cylinder(D, Rb, Rt, SEG).translate((0, 0, -D)) + m3.Manifold.cylinder(1 * MM, Rt, Rt, SEG)
    def R(z):
        return Rb + (np.clip(z, -D, 0) + D) * (Rt - Rb) / D
    return Shape("sloped", manifold_to_mesh(solid), [], radius_of_z=R, z_floor_of_xy=lambda xy: np.full(len(xy), -D))


ALL = [dummy, disc, island, two_pockets, stepped, sloped]


def max_gouge(shape: Shape, centres: np.ndarray, r: float, depth: float) -> float:
    """Largest depth (m) by which the ball of radius r at any centre leaves the shape below z = 0.

    Prisms: for each z-range the widest slice of the ball inside it is found exactly (at the centre
    height if it lies in the range, else at the range end nearest to it). Frustum: slices of the
    ball every 2 um in z."""
    c = centres[centres[:, 2] - r < 0]
    if len(c) == 0:
        return 0.0
    xy, cz = c[:, :2], c[:, 2]
    worst = np.zeros(len(c))
    for z_lo, z_hi, d in shape.prisms:
        lo = np.maximum(z_lo, cz - r)
        hi = np.minimum(z_hi, np.minimum(cz + r, 0.0))
        active = lo < hi
        zs = np.clip(cz, lo, hi)
        rho = np.sqrt(np.maximum(r * r - (zs - cz) ** 2, 0))
        g = np.where(active, rho - d(xy), -np.inf)
        worst = np.maximum(worst, g)
    if shape.radius_of_z is not None:
        for dz in np.arange(-r, r, 2e-6):
            z = cz + dz
            ok = z < 0
            rho = np.sqrt(max(r * r - dz * dz, 0))
            g = np.where(ok, rho - (shape.radius_of_z(z) - np.hypot(*xy.T)), -np.inf)
            worst = np.maximum(worst, g)
    # anything below the deepest floor is outside too
    floor = -np.inf
    if shape.prisms:
        floor = min(p[0] for p in shape.prisms)
    else:
        floor = -depth
    worst = np.maximum(worst, floor - (cz - r))
    return float(worst.max())
