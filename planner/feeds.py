"""Force-limited feeds: engagement along the path from a stock model, then the largest feed whose
predicted cutting force stays within the limit (plunges with their own limit)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ronaf.models.errors import RonafValueError
from ronaf.models.milling import MATERIALS, VERTICAL, CuttingForceModel, HeightMap
from ronaf.planner.path import PLUNGE, RETRACT


@dataclass(frozen=True)
class FeedParams:
    """Feed limits (SI): |F| <= force_limit (N) while cutting, plunge_force_limit while sinking;
    feeds clipped to [v_min, v_max] (m/s), plunges to v_plunge_max, air moves at v_air."""

    force_limit: float = 30.0
    plunge_force_limit: float = 15.0
    v_min: float = 0.1e-3
    v_max: float = 5e-3
    v_plunge_max: float = 0.5e-3
    v_air: float = 20e-3
    material: str = "bone"
    stock_resolution: float = 0.1e-3

    def __post_init__(self) -> None:
        if not 0 < self.force_limit <= 200 or not 0 < self.plunge_force_limit <= 200:
            raise RonafValueError(f"force limits must be in (0, 200] N, got {self.force_limit}, {self.plunge_force_limit}")
        if not 0 < self.v_min <= self.v_max <= 0.1 or not 0 < self.v_plunge_max <= self.v_max or not 0 < self.v_air <= 0.2:
            raise RonafValueError("feeds must satisfy 0 < v_min <= v_max <= 100 mm/s, 0 < v_plunge_max <= "
                                  "v_max, 0 < v_air <= 200 mm/s")
        if self.material not in MATERIALS:
            raise RonafValueError(f"material must be one of {sorted(MATERIALS)}, got {self.material!r}")


def engagement(points: np.ndarray, tool_radius: float, resolution: float = 0.1e-3) -> np.ndarray:
    """Cut cross-section A (m^2) arriving at each of the densely sampled burr centres (N, 3):
    the stock volume removed by the step into point i divided by the step's length."""
    lo = points[:, :2].min(0) - tool_radius - 2 * resolution
    hi = points[:, :2].max(0) + tool_radius + 2 * resolution
    stock = HeightMap.flat(lo, hi, resolution)
    vol = stock.cut_path(points, tool_radius)
    step = np.concatenate([[np.inf], np.linalg.norm(np.diff(points, axis=0), axis=1)])
    return vol / np.maximum(step, 1e-12)


def feed_limits(A: np.ndarray, kind: np.ndarray, model: CuttingForceModel, p: FeedParams,
                sink: np.ndarray | None = None) -> np.ndarray:
    """Largest feed (m/s) at each sample under the force limits. ``sink``: the downward part of each
    sample's unit feed direction (1 for a vertical plunge, the default); a sink that is not vertical
    (a ramp) keeps the plunge's force limit and its rate of descent, v_plunge_max, at up to v_max
    along the path."""
    v = model.max_feed(A, p.force_limit, p.v_min, p.v_max)
    d = 1.0 if sink is None else np.minimum(np.abs(np.asarray(sink, dtype=float)), 1.0)
    # |F| per unit feed-opposing force along a ramp (down part d) by CuttingForceModel.force_I:
    # -u + k_axial z, whose vertical parts add up (sqrt((1 - d^2) + (d + k_axial)^2)), where
    # max_feed assumes sqrt(1 + k_axial^2); a vertical plunge keeps that
    ka = model.material.k_axial
    k_dir = np.sqrt((1.0 - d * d) + (d + ka) ** 2)
    limit = np.where(d > VERTICAL, p.plunge_force_limit, p.plunge_force_limit * math.sqrt(1.0 + ka * ka) / k_dir)
    vp = np.minimum(model.max_feed(A, limit, p.v_min, p.v_max), p.v_plunge_max / np.maximum(d, p.v_plunge_max / p.v_max))
    v = np.where(kind == PLUNGE, vp, v)
    air = (A <= 0) & ((kind == RETRACT) | (kind == PLUNGE))
    return np.where(air, p.v_air, v)

