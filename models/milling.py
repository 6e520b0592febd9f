"""Stock (bone) as a height map and the cutting force of a ball burr.

Stock: a dexel height map h(x, y) of the bone surface in the implant frame I over a rectangle,
initially flat at z = 0. A ball of radius r centred at c lowers it to c_z - sqrt(r^2 - d^2) where
d = |xy - c_xy| < r. The volume removed by a move, divided by the move's length, is the cut's
cross-section A (m^2): the engagement.

Cutting force (a specific-cutting-pressure model, documented in docs/MILLING.md), monotonic in
the feed v:

    F_feed  = scale * (k_c * A * (v / v_ref) ** e + k_e * A / r)     (opposes the feed direction)
    F_axial = k_a * F_feed                                          (along +z of I: pushes the burr out)

k_c is a specific cutting pressure (N/m^2) at the reference feed v_ref; the exponent e < 1 is the
usual chip-thickness size effect; k_e an edge (rubbing) term. The planner uses nominal parameters,
the simulator "true" ones (``scale``, true over nominal force).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ronaf.models.errors import RonafValueError
from ronaf.models.footprint import ball_cut, ball_path, ball_path_lower


def bounds(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The smallest and largest coordinate of points (n, k) per column, exactly ``points.min(axis=0)``
    and ``.max(axis=0)``, a column at a time (numpy's reduction across a short axis is ten times
    slower: 10 ms on a plan of 290 000 rows)."""
    P = np.asarray(points, float)
    return (np.array([P[:, i].min() for i in range(P.shape[1])]), np.array([P[:, i].max() for i in range(P.shape[1])]))


@dataclass
class HeightMap:
    """Bone surface height (m) on a regular grid over [x0, x0 + nx res) x [y0, y0 + ny res) in I."""

    x0: float
    y0: float
    res: float
    h: np.ndarray  # (nx, ny) heights, m

    @classmethod
    def flat(cls, xy_min: np.ndarray, xy_max: np.ndarray, res: float = 0.1e-3, z0: float = 0.0) -> "HeightMap":
        if not 1e-6 <= res <= 1e-3:
            raise RonafValueError(f"height-map resolution must be 0.001-1 mm, got {res * 1e3:g} mm")
        n = np.ceil((np.asarray(xy_max) - np.asarray(xy_min)) / res).astype(int) + 1
        if np.any(n < 1) or n.prod() > 2e7:
            raise RonafValueError(f"height map of {n} cells is too large; coarsen the resolution")
        return cls(float(xy_min[0]), float(xy_min[1]), res, np.full(tuple(n), z0, dtype=float))

    @classmethod
    def over(cls, centres: np.ndarray, r: float, res: float = 0.1e-3, margin: float = 1e-3) -> "HeightMap":
        """Fresh stock, flat at z = 0, under balls of radius r (m) at the centres (n, 3; m), plus
        ``margin`` (m) all round."""
        lo, hi = bounds(np.asarray(centres, float)[:, :2])
        return cls.flat(lo - r - margin, hi + r + margin, res)

    def coords(self) -> tuple[np.ndarray, np.ndarray]:
        """x (nx,) and y (ny,) of the cell centres (m)."""
        nx, ny = self.h.shape
        return self.x0 + self.res * np.arange(nx), self.y0 + self.res * np.arange(ny)

    def cut_ball(self, c: np.ndarray, r: float) -> float:
        """Lower the surface under a ball of radius r (m) centred at c (m); return the removed
        volume (m^3)."""
        return self._ball(c, r, commit=True)

    def ball_volume(self, c: np.ndarray, r: float) -> float:
        """The volume (m^3) a ball of radius r at c would remove, leaving the surface as it is."""
        return self._ball(c, r, commit=False)

    def _ball(self, c: np.ndarray, r: float, commit: bool) -> float:
        cx, cy, cz = np.asarray(c, dtype=float)[:3].tolist()
        return ball_cut(self.h, self.x0, self.y0, self.res, cx, cy, cz, float(r), commit)  # compiled (compiled)

    def cut_path(self, centres: np.ndarray, r: float) -> np.ndarray:
        """Cut along consecutive centres (N, 3); return the volume removed at each (m^3)."""
        return ball_path(self.h, self.x0, self.y0, self.res, np.ascontiguousarray(centres, float), float(r))

    def lower_path(self, centres: np.ndarray, r: float) -> None:
        """``cut_path`` without the volumes (the surface the same; faster: each ball skips the part
        of its footprint the one before left below it)."""
        ball_path_lower(self.h, self.x0, self.y0, self.res, np.ascontiguousarray(centres, float), float(r))

    def copy(self) -> "HeightMap":
        return replace(self, h=self.h.copy())


@dataclass(frozen=True)
class Material:
    """Cutting parameters of a material for a ball burr at full spindle speed (SI)."""

    name: str
    k_c: float  # N/m^2 specific cutting pressure at v_ref
    v_ref: float  # m/s
    exponent: float  # feed exponent (size effect), 0 < e <= 1
    k_axial: float  # axial over feed-opposing force
    k_edge: float  # N/m edge term per unit of A / r

    def __post_init__(self) -> None:
        if not (self.k_c > 0 and self.v_ref > 0 and 0 < self.exponent <= 1 and self.k_axial >= 0 and self.k_edge >= 0):
            raise RonafValueError(f"material {self.name}: parameters out of range")


VERTICAL = 0.99  # |feed_z| above which a feed is a vertical plunge: its opposing force is itself axial


# Cortical skull bone and oak (the paper's test material). Calibrated so that the Soundbridge bed's
# full-width first cuts (A about 4 mm^2) at 1-5 mm/s give 8-30 N (bone), less in oak.
BONE = Material("bone", k_c=5.0e6, v_ref=3e-3, exponent=0.6, k_axial=1.4, k_edge=1.0e3)
OAK = Material("oak", k_c=3.0e6, v_ref=3e-3, exponent=0.6, k_axial=1.2, k_edge=0.6e3)
MATERIALS = {"bone": BONE, "oak": OAK}


@dataclass(frozen=True)
class CuttingForceModel:
    """F(A, v, direction) for a ball burr; ``scale`` multiplies the whole force (true/nominal)."""

    material: Material = BONE
    tool_radius: float = 2.25e-3
    scale: float = 1.0

    def feed_force(self, A: float, v: float) -> float:
        """The feed-opposing magnitude of ``magnitude_parts`` (N) for one engagement A (m^2) and feed
        v (m/s), in scalar arithmetic (the simulated cell evaluates it every period)."""
        m = self.material
        A, v = max(float(A), 0.0), max(float(v), 0.0)
        if not A > 0:
            return 0.0
        return self.scale * (m.k_c * A * (v / m.v_ref) ** m.exponent + m.k_edge * A / self.tool_radius)

    def magnitude_parts(self, A: np.ndarray, v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(F_feed, F_axial) magnitudes (N) for engagement A (m^2) at feed v (m/s)."""
        m = self.material
        A = np.maximum(np.asarray(A, dtype=float), 0.0)
        v = np.maximum(np.asarray(v, dtype=float), 0.0)
        f = self.scale * (m.k_c * A * (v / m.v_ref) ** m.exponent + m.k_edge * A / self.tool_radius)
        f = np.where(A > 0, f, 0.0)
        return f, m.k_axial * f

    def force_I(self, A: np.ndarray, v: np.ndarray, tangent_I: np.ndarray) -> np.ndarray:
        """Force on the tool in I (N, (N, 3)) at engagement A (m^2), speed v (m/s) and unit feed
        direction ``tangent_I`` (N, 3): opposing the feed, plus the axial part along +z of I (the tool
        axis, pushing the burr out of the bed); for plunges (feed along -z) the opposing part is
        itself axial."""
        f, fa = self.magnitude_parts(A, v)
        tangent_I = np.asarray(tangent_I, dtype=float)
        vertical = np.abs(tangent_I[:, 2]) > VERTICAL
        F = -f[:, None] * tangent_I
        F[:, 2] += np.where(vertical, 0.0, fa)
        return F

    def max_feed(self, A: np.ndarray, f_limit: float, v_min: float, v_max: float) -> np.ndarray:
        """Largest feed (m/s) in [v_min, v_max] whose predicted |F| stays within f_limit (N)."""
        m = self.material
        A = np.maximum(np.asarray(A, dtype=float), 0.0)
        k_total = math.sqrt(1.0 + m.k_axial**2)
        edge = self.scale * m.k_edge * A / self.tool_radius
        budget = f_limit / k_total - edge
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(A > 0, budget / (self.scale * m.k_c * A), np.inf)
            v = m.v_ref * np.power(np.maximum(ratio, 0.0), 1.0 / m.exponent)
        return np.clip(np.where(A > 0, v, v_max), v_min, v_max)
