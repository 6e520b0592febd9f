"""The simulated skull's bone (simulated cell only): its cutting constants and its density.

The planner's cutting law (``models.milling``) is one homogeneous material. The simulated bone has
an outer cortical table over softer cancellous bone (diploe), a smooth local variation of its
density, and constants of its own: another axial ratio and feed exponent, a wall-normal force on
side engagement; and an inside: an inner cortical table over soft tissue, at ``skull_depth_mm``
except where ``thin_spots`` raise it. ``sim.cell.MillingForce`` takes them.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ronaf.compensation.sim.simworld import WorldParams
from ronaf.models.footprint import ball_cells, chord
from ronaf.models.jit import njit
from ronaf.models.milling import MATERIALS, HeightMap, Material


def true_material(p: WorldParams, nominal: str = "bone") -> Material:
    """The world's bone: the nominal material with the world's axial ratio and feed exponent. The
    specific force is the world's ``force_scale`` (passed as the cutting model's scale)."""
    return replace(MATERIALS[nominal], name=f"true {nominal}", k_axial=p.axial_ratio, exponent=p.speed_exponent)


def density_grid(stock: HeightMap, p: WorldParams, rng: np.random.Generator) -> np.ndarray | None:
    """The bone's relative local density on the stock's grid (mean 1, RMS ``density_variation``): a
    sum of four plane waves of wavelength about ``density_wavelength_mm`` in random directions; None
    where the world has no variation."""
    if p.density_variation <= 0:
        return None
    x, y = stock.coords()
    X, Y = np.meshgrid(x, y, indexing="ij")
    field = np.zeros_like(X)
    for _ in range(4):
        k = 2 * np.pi / (p.density_wavelength_mm * 1e-3 * rng.uniform(0.7, 1.4))
        a = rng.uniform(0, 2 * np.pi)
        field += np.sin(k * (np.cos(a) * X + np.sin(a) * Y) + rng.uniform(0, 2 * np.pi))
    field *= p.density_variation / np.sqrt(4 * 0.5)  # four unit sines: RMS sqrt(2)
    return np.clip(1.0 + field, 0.2, None)


TRANSITION_MM = 1.0  # the width over which a thin spot's inner surface rises


def inner_surface_grid(stock: HeightMap, p: WorldParams) -> np.ndarray:
    """The skull's inner surface (z of I, m; negative) under each cell of the stock's grid: at
    ``skull_depth_mm`` below the bone surface, risen to ``depth_mm`` inside each thin spot, over a
    smooth (cubic) transition ``TRANSITION_MM`` wide centred on the spot's radius; where spots
    overlap, the highest."""
    x, y = stock.coords()
    X, Y = np.meshgrid(x, y, indexing="ij")
    z = np.full(X.shape, -p.skull_depth_mm * 1e-3)
    for sx, sy, radius, depth in p.thin_spots:
        d = np.hypot(X - sx * 1e-3, Y - sy * 1e-3)
        s = np.clip((radius * 1e-3 + 0.5 * TRANSITION_MM * 1e-3 - d) / (TRANSITION_MM * 1e-3), 0.0, 1.0)
        s = s * s * (3.0 - 2.0 * s)  # smoothstep: 1 inside, 0 outside
        z = np.maximum(z, -p.skull_depth_mm * 1e-3 + s * (p.skull_depth_mm - depth) * 1e-3)
    return z


@njit(cache=True)
def penetration(zin: np.ndarray, x0: float, y0: float, res: float, centres: np.ndarray, r: float) -> np.ndarray:
    """For each ball centre (n, 3; m, I) of radius r: how far (m) the ball reaches below the inner
    surface zin (grid as ``HeightMap``'s): the largest zin - ball bottom over the cells under it,
    negative when the ball stays above (minus its clearance, or a negative bound of it where the ball
    is above the highest point of the inner surface; -inf off the grid)."""
    nx, ny = zin.shape
    out = np.full(centres.shape[0], -np.inf)
    r2 = r * r
    top = zin.max()
    for k in range(centres.shape[0]):
        cx, cy, cz = centres[k, 0], centres[k, 1], centres[k, 2]
        if cz - r > top:  # above the inner surface everywhere: the bound will do
            out[k] = top - (cz - r)
            continue
        i0, i1, _, _ = ball_cells(nx, ny, x0, y0, res, cx, cy, r)
        best = -np.inf
        for i in range(i0, i1):
            dx = x0 + res * i - cx
            w2 = r2 - dx * dx
            j0, j1 = chord(ny, y0, res, cy, w2)
            for j in range(j0, j1):
                dy = y0 + res * j - cy
                s = w2 - dy * dy
                if s > 0.0:
                    best = max(best, zin[i, j] - (cz - np.sqrt(s)))
        out[k] = best
    return out
