"""Layered, concentric, gouge-free mill path for a cavity (the paper's "sinking iterations").

Per layer (top-down): area clearing at the layer's depth and at every flat floor that lies inside
the layer, then wall-finishing contours at intermediate heights where the wall is not vertical. Each
area level is cleared with concentric offsets of its allowed region by k x stepover, inside-out, and
ends on the region's boundary (the finishing contour). A link is a straight move at cutting depth
when it stays inside the level's allowed region; otherwise the tool retracts to the safe height.
Every layer starts with a vertical sink, or (``ramp_slope``) where the tool sinks from the level
above inside the milled region, with a ramp down along the new level's first ring: a helix about
the centre for the concentric levels, whose first ring is small. A ball burr cuts worst at its tip,
where the cutting speed is zero, and a plunge leaves the arm's axial spring loaded when the feed
turns sideways; a ramp meets the new layer moving mostly sideways. The ramp relies, like the
vertical sink, on the burr being free at every height between the two levels wherever it is free
at the lower one (a cavity that does not overhang). The first entry from the surface and entries
from the safe height (a new component, a link that would leave the region) still plunge: ramping
the first entry too made the test bed's worst error larger (0.077 -> 0.083-0.089 mm over three
seeds). Stopping after any layer leaves a complete, shallower bed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import manifold3d as m3
import numpy as np
from shapely.geometry import LineString, Polygon
from shapely.prepared import prep

from ronaf.planner.cavity import Cavity, erode, polygons
from ronaf.planner.path import CUT, LINK, PLUNGE, RETRACT, Path


def scallop_stepover(tool_radius: float, scallop: float, corner_deg: float = 90.0) -> float:
    """Stepover (m) that keeps cusps under ``scallop`` (m) for a ball of radius r on a flat floor,
    also at convex corners of the concentric rings down to ``corner_deg``.

    Between straight passes the cusp stays under h when no point is farther than
    w = sqrt(2 r h - h^2) from a pass. At a convex ring corner of angle theta the distance to the next
    inner ring grows along the bisector at sin(theta/2) per unit, so the farthest point sits
    s / (1 + sin(theta/2)) from a pass: s = w (1 + sin(theta/2)) (2 w for straight passes).
    """
    h = min(scallop, tool_radius)
    w = math.sqrt(2.0 * tool_radius * h - h * h)
    return w * (1.0 + math.sin(math.radians(corner_deg) / 2))


@dataclass(frozen=True)
class Level:
    """One burr-centre height z_c (m, frame I) of a layer; ``area`` levels are cleared whole,
    finishing levels only along their boundary."""

    z_c: float
    layer: int
    area: bool


@dataclass(frozen=True)
class LevelRegion:
    level: Level
    region: m3.CrossSection  # accessible allowed region of the burr centre


def layer_floors(cavity: Cavity, layer_depth: float) -> list[float]:
    """Depth (m, z of the ball's lowest point) at the bottom of each layer, top-down."""
    depth = -cavity.z_min
    n = max(1, math.ceil(depth / layer_depth - 0.25))  # a last sliver under 1/4 layer joins the layer above
    return [-(k + 1) * layer_depth for k in range(n - 1)] + [cavity.z_min]


def plan_levels(cavity: Cavity, layer_depth: float, wall_step: float) -> list[Level]:
    """All levels, sorted top-down: layer bottoms, flat floors inside layers, finishing heights."""
    r, c = cavity.tool_radius, cavity.clearance
    floors = layer_floors(cavity, layer_depth)
    eps = 1e-7
    levels: list[Level] = []
    top = 0.0
    for k, d in enumerate(floors):
        zs_area = {d + r + eps}
        for f in cavity.floors:  # raw floor f is cut at depth f - c by the ball of radius r
            if d + 1e-6 < f - c < top - 1e-6:
                zs_area.add(f - c + r + eps)
        n_fin = max(0, math.ceil((top - d) / wall_step - 1e-6) - 1)
        zs_fin = {top - (i + 1) * (top - d) / (n_fin + 1) + r for i in range(n_fin)}
        levels += [Level(z, k, True) for z in zs_area]
        levels += [Level(z, k, False) for z in zs_fin if all(abs(z - za) > 1e-6 for za in zs_area)]
        top = d
    return sorted(levels, key=lambda lv: (lv.layer, -lv.z_c))


def level_regions(cavity: Cavity, levels: list[Level], min_area: float = 1e-10) -> list[LevelRegion]:
    """Accessible allowed regions: each level's region intersected with every region above it."""
    out: list[LevelRegion] = []
    above: m3.CrossSection | None = None
    for lv in sorted(levels, key=lambda v: -v.z_c):
        reg = cavity.allowed_raw(lv.z_c)
        if above is not None:
            reg = reg ^ above
        above = reg
        if reg.area() > min_area:
            out.append(LevelRegion(lv, reg))
    order = {id(lv): i for i, lv in enumerate(levels)}
    out.sort(key=lambda lr: order[id(lr.level)])
    # drop finishing levels whose boundary equals the next area level's below (vertical walls)
    keep: list[LevelRegion] = []
    for i, lr in enumerate(out):
        if not lr.level.area:
            below = next((o for o in out[i + 1:] if o.level.area and o.level.layer == lr.level.layer), None)
            if below is not None:
                perim = sum(np.linalg.norm(np.diff(np.vstack([p, p[:1]]), axis=0), axis=1).sum() for p in polygons(lr.region))
                if lr.region.area() - below.region.area() < perim * 2e-6:
                    continue
        keep.append(lr)
    return keep


def concentric_loops(region: m3.CrossSection, stepover: float) -> list[list[np.ndarray]]:
    """Concentric offsets of each connected component, inside-out: a list per component of closed
    loops (N, 2), the last being the component's boundary. A half-step offset is added inside the
    innermost ring when the region is wider than it, so no point is more than stepover/2 from a loop
    there."""
    comps = []
    for comp in region.decompose():
        rings: list[list[np.ndarray]] = []
        k = 0
        while True:
            ring = erode(comp, k * stepover)
            if ring.is_empty() or ring.area() < 1e-12:
                break
            rings.append(polygons(ring))
            k += 1
        if not rings:
            continue
        half = erode(comp, (k - 0.5) * stepover)
        if not half.is_empty() and half.area() > 1e-12:
            rings.append(_innermost(polygons(half), stepover))
        loops = [lp for ring in reversed(rings) for lp in ring]
        comps.append(loops)
    return comps


def _innermost(loops: list[np.ndarray], stepover: float) -> list[np.ndarray]:
    """The innermost (half-step) loops, or their centroid as a single point when they all fit
    within stepover/4 of it.

    Every point inside the last full ring lies within stepover/2 of that ring or of the half-step
    region; when that region is that small, every point of it lies within stepover/2 of its centroid
    too, so visiting the centroid keeps the scallop bound. A burr circling a ring of a few tenths of
    a millimetre is fully engaged while its force turns round at the turn-rate limit, which the
    compliant arm follows worst of all; a plunge at the centre instead cuts the same material
    straight down."""
    pts = np.vstack(loops)
    c = pts.mean(axis=0)
    if float(np.max(np.linalg.norm(pts - c, axis=1))) <= stepover / 4:
        return [c[None, :]]
    return loops


def _shapely(region: m3.CrossSection):
    geom = None
    for p in polygons(region):
        poly = Polygon(p).buffer(0)
        geom = poly if geom is None else geom.symmetric_difference(poly)
    return geom if geom is not None else Polygon()


def _covers(geom, a: np.ndarray, b: np.ndarray) -> bool:
    """True when the straight move a -> b (xy, m) stays inside the prepared region ``geom``."""
    return np.linalg.norm(b - a) <= 1e-9 or geom.covers(LineString([a, b]))


def _rotate_to_nearest(loop: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Closed loop (N,2) restarted at its point nearest to p (projected onto the edges), closed
    (first point repeated at the end)."""
    a = loop
    b = np.roll(loop, -1, axis=0)
    ab = b - a
    t = np.clip(np.einsum("ij,ij->i", p - a, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30), 0, 1)
    proj = a + t[:, None] * ab
    i = int(np.argmin(np.linalg.norm(proj - p, axis=1)))
    q = proj[i]
    rest = np.roll(loop, -(i + 1), axis=0)  # starts at b[i]
    pts = [q] + [x for x in rest if np.linalg.norm(x - q) > 1e-9]
    if np.linalg.norm(pts[-1] - q) > 1e-9:
        pts.append(q)
    else:
        pts[-1] = q
    return np.array(pts)


class _Builder:
    def __init__(self, z_safe: float) -> None:
        self.z_safe = z_safe
        self.pts: list[np.ndarray] = []
        self.kind: list[int] = []
        self.layer: list[int] = []

    @property
    def here(self) -> np.ndarray:
        return self.pts[-1]

    def add(self, p, kind: int, layer: int) -> None:
        p = np.asarray(p, dtype=float)
        if self.pts and np.linalg.norm(p - self.pts[-1]) < 1e-10:
            return
        self.pts.append(p)
        self.kind.append(kind)
        self.layer.append(layer)

    def retract_and_go(self, xy: np.ndarray, z: float, layer: int) -> None:
        """Up to the safe height, across, and straight down to (xy, z)."""
        h = self.here
        self.add([h[0], h[1], self.z_safe], RETRACT, layer)
        self.add([xy[0], xy[1], self.z_safe], RETRACT, layer)
        self.add([xy[0], xy[1], z], PLUNGE, layer)


RAMP_MIN_LENGTH = 0.5e-3  # m: a first ring shorter than this (or a single point) is plunged into


def ramp_down(b: _Builder, closed: np.ndarray, z0: float, z1: float, slope: float, layer: int) -> np.ndarray | None:
    """Sink from z0 to z1 (m, burr centre in I) along the closed loop ``closed`` (M, 2) from its
    start, at most ``slope`` per unit length: on a loop shorter than the ramp, in whole laps with the
    depth falling evenly along them (the ramp ends at the loop's start); on a longer one, over the
    ramp's length at ``slope``, ending part way round. Returns the point (xy, on the loop) where the
    ramp reaches z1, from where the whole loop is then cut at depth; None (nothing added) where the
    loop is shorter than RAMP_MIN_LENGTH."""
    seg = np.linalg.norm(np.diff(closed, axis=0), axis=1)
    lap = float(seg.sum())
    if lap < RAMP_MIN_LENGTH or not z0 > z1:
        return None
    needed = (z0 - z1) / slope
    laps = math.ceil(needed / lap - 1e-9)
    length = laps * lap if laps > 1 else needed  # several laps evenly, or part of one at slope
    s = 0.0
    while True:
        for a, p, ds in zip(closed[:-1], closed[1:], seg):
            if ds <= 0.0:
                continue
            if s + ds >= length - 1e-12:
                q = a + (p - a) * ((length - s) / ds)
                b.add([q[0], q[1], z1], PLUNGE, layer)
                return q
            s += ds
            b.add([p[0], p[1], z0 - (z0 - z1) * s / length], PLUNGE, layer)


def build_path(regions: list[LevelRegion], stepover: float, z_safe: float, ramp_slope: float | None = None) -> Path:
    """Order the loops of every level and join them into one Path (positions of T in I).
    ``ramp_slope`` (depth per length): sink into the levels below the first by ramping along their
    first ring (see the module docstring) instead of plunging."""
    b = _Builder(z_safe)
    prev_geom = None  # allowed region (shapely) of the level the tool is on
    for lr in regions:
        z, layer = lr.level.z_c, lr.level.layer
        geom = prep(_shapely(lr.region).buffer(1e-9))
        if lr.level.area:
            comps = concentric_loops(lr.region, stepover)
        else:
            comps = [polygons(c) for c in lr.region.decompose()]
        # visit components nearest-first
        pending = [c for c in comps if c]
        first_of_level = True
        while pending:
            here = b.here[:2] if b.pts else np.zeros(2)
            j = int(np.argmin([np.min(np.linalg.norm(c[0] - here, axis=1)) for c in pending]))
            loops = pending.pop(j)
            for i, loop in enumerate(loops):
                if ramp_slope is not None and first_of_level and len(loop) == 1 and i + 1 < len(loops) and \
                        float(np.max(np.linalg.norm(loops[i + 1] - loop[0], axis=1))) <= stepover / 2:
                    # the centre point (see _innermost): the next ring lies within stepover/2 of it, so every
                    # point inside that ring does too (the scallop bound holds without the centre); the ramp
                    # goes round that ring
                    continue
                here = b.here[:2] if b.pts else loop[0]
                closed = _rotate_to_nearest(loop, here)
                start = closed[0]
                if not b.pts:
                    b.add([start[0], start[1], z_safe], RETRACT, layer)
                    b.add([start[0], start[1], z], PLUNGE, layer)
                elif first_of_level:  # sink into the new level, moving inside the last one
                    cur = b.here
                    inside = prev_geom is not None and abs(cur[2] - z_safe) > 1e-9 and _covers(prev_geom, cur[:2], start)
                    if inside:
                        b.add([start[0], start[1], cur[2]], LINK, layer)
                        q = None if ramp_slope is None else ramp_down(b, closed, cur[2], z, ramp_slope, layer)
                        if q is None:
                            b.add([start[0], start[1], z], PLUNGE if z < cur[2] else LINK, layer)
                        else:
                            closed = _rotate_to_nearest(loop, q)  # the whole loop at depth, from where the ramp ended
                    else:
                        b.retract_and_go(start, z, layer)
                elif _covers(geom, b.here[:2], start):
                    b.add([start[0], start[1], z], LINK, layer)
                else:
                    b.retract_and_go(start, z, layer)
                first_of_level = False
                for p in closed[1:]:
                    b.add([p[0], p[1], z], CUT, layer)
        prev_geom = geom
    if b.pts:
        h = b.here
        b.add([h[0], h[1], z_safe], RETRACT, b.layer[-1])
    pts = np.array(b.pts)
    axis = np.tile([0.0, 0.0, 1.0], (len(pts), 1))
    return Path(pts, axis, np.array(b.kind), np.array(b.layer))
