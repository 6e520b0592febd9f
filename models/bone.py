"""The simulated skull's bone (simulated cell only): its cutting constants and its density.

The planner's cutting law (``models.milling``) is one homogeneous material. The simulated bone has
an outer cortical table over softer cancellous bone (diploe), a smooth local variation of its
density, and constants of its own: another axial ratio and feed exponent, a wall-normal force on
side engagement. ``models.cell.MillingForce`` takes them.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from ronaf.models.milling import MATERIALS, HeightMap, Material
from ronaf.models.simworld import WorldParams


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
