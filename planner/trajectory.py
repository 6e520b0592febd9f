"""Path -> force-limited, jerk-limited trajectory sampled at the controller period."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from models.milling import MATERIALS, CuttingForceModel
from planner.feeds import FeedParams, engagement, feed_limits
from planner.path import Path
from planner.timing import (
    TimingParams,
    corner_stops,
    curve_limits,
    time_along,
    turn_radius,
)


@dataclass(frozen=True)
class Trajectory:
    """The path timed at dt: t (K,) s; position, velocity, acceleration (K, 3) of T in I (m, m/s,
    m/s^2); force (K, 3) predicted force on the tool in I (N); feed_limit (K,) m/s; v (K,) path
    speed m/s; kind, layer (K,) as in Path; s (K,) arc length m."""

    t: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray
    force: np.ndarray
    feed_limit: np.ndarray
    v: np.ndarray
    kind: np.ndarray
    layer: np.ndarray
    s: np.ndarray
    compute_s: float = 0.0

    @property
    def duration(self) -> float:
        return float(self.t[-1])


def time_path(path: Path, tool_radius: float, feeds: FeedParams = FeedParams(), timing: TimingParams = TimingParams(),
              ds: float = 0.1e-3, force_scale: float = 1.0) -> Trajectory:
    """Engagement from the stock model, feed limits, then ruckig timing; forces predicted with the
    nominal cutting model at the timed speed."""
    t0 = time.perf_counter()
    pts, kind, layer = path.densify(ds)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-12])
    pts, kind, layer = pts[keep], kind[keep], layer[keep]
    model = CuttingForceModel(MATERIALS[feeds.material], tool_radius, force_scale)
    A = engagement(pts, tool_radius, feeds.stock_resolution)
    A[0] = 0.0
    # a sample's limit also binds the step leaving it (the force acts over the whole step)
    step = np.diff(pts, axis=0)
    seg_len = np.linalg.norm(step, axis=1)
    sink = np.concatenate([[1.0], np.abs(step[:, 2]) / np.maximum(seg_len, 1e-15)])  # the down part of each arriving step
    v_lim = feed_limits(A, kind, model, feeds, sink)
    v_lim[:-1] = np.minimum(v_lim[:-1], v_lim[1:])
    s = np.concatenate([[0.0], np.cumsum(seg_len)])
    stops = corner_stops(pts, timing.corner_deg)
    # curves: the force must not turn faster than the arm's force can follow (3 samples each side
    # see the curve, not the densification's corners)
    v_lim = np.minimum(v_lim, curve_limits(turn_radius(pts, s, 3 * ds), timing, feeds.v_min))
    t, s_t, v_t, a_t = time_along(s, v_lim, stops, timing)
    # map back to space: sample index of the segment each s lies on (arriving at index j)
    j = np.clip(np.searchsorted(s, s_t, side="left"), 1, len(s) - 1)
    seg = pts[j] - pts[j - 1]
    L = np.maximum(np.linalg.norm(seg, axis=1), 1e-15)
    u = seg / L[:, None]
    frac = np.clip((s_t - s[j - 1]) / L, 0.0, 1.0)
    position = pts[j - 1] + frac[:, None] * seg
    F = smooth_force(model.force_I(A[j], v_t, u), timing.force_smoothing / timing.dt)
    return Trajectory(
        t=t, position=position, velocity=v_t[:, None] * u, acceleration=a_t[:, None] * u, force=F,
        feed_limit=np.minimum(v_lim[j - 1], v_lim[j]), v=v_t,
        kind=kind[j], layer=layer[j], s=s_t, compute_s=time.perf_counter() - t0,
    )


def smooth_force(F: np.ndarray, sigma_rows: float) -> np.ndarray:
    """The predicted force (K, 3, N) smoothed along its rows with a Gaussian of sigma_rows rows (the
    ends held); sigma_rows <= 0 returns it unchanged."""
    if sigma_rows <= 0 or len(F) < 2:
        return F
    from scipy.ndimage import gaussian_filter1d

    return gaussian_filter1d(np.asarray(F, dtype=float), sigma_rows, axis=0, mode="nearest", truncate=3.0)
