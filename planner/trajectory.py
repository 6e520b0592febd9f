"""Path -> force-limited, jerk-limited trajectory sampled at the controller period."""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np

from ronaf.models.milling import MATERIALS, CuttingForceModel
from ronaf.planner.feeds import FeedParams, engagement, feed_limits
from ronaf.planner.path import Path
from ronaf.planner.timing import (
    PathSpline,
    TimingParams,
    corner_stops,
    curvature_limits,
    curve_limits,
    smooth_path,
    tangential_limits,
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
    nominal cutting model at the timed speed. The burr centre moves along a smoothed C2 path between
    stops, with its Cartesian acceleration and jerk within timing.a_max and j_max (TimingParams)."""
    t0 = time.perf_counter()
    pts, kind, layer = path.densify(ds)
    keep = np.concatenate([[True], np.linalg.norm(np.diff(pts, axis=0), axis=1) > 1e-12])
    pts, kind, layer = pts[keep], kind[keep], layer[keep]
    pts, src, stops = smooth_path(pts, corner_stops(pts, timing.corner_deg), timing.path_sample, timing.path_smoothing)
    kind, layer = kind[src], layer[src]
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
    spline = PathSpline(pts, s, stops)
    # curves: the force must not turn faster than the arm's force can follow (the samples ~3 ds on
    # each side see the curve), and the Cartesian acceleration and jerk stay within their limits
    v_curve, kappa = curvature_limits(spline, s, timing)
    v_lim = np.minimum(np.minimum(v_lim, curve_limits(turn_radius(pts, s, 3 * ds), timing, feeds.v_min)),
                       np.maximum(v_curve, 1e-6))
    t, s_t, v_t, a_t = time_along(s, v_lim, stops, timing, a_cap=tangential_limits(kappa, v_lim, timing))
    j = np.clip(np.searchsorted(s, s_t, side="left"), 1, len(s) - 1)  # the sample each s arrives at
    position = spline.eval(s_t)
    tangent = spline.eval(s_t, 1)
    u = tangent / np.maximum(np.linalg.norm(tangent, axis=1), 1e-15)[:, None]
    F = smooth_force(model.force_I(A[j], v_t, u), timing.force_smoothing / timing.dt)
    return Trajectory(
        t=t, position=position, velocity=v_t[:, None] * u,
        acceleration=a_t[:, None] * u + (v_t**2)[:, None] * spline.eval(s_t, 2), force=F,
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


def cartesian_figures(t: np.ndarray, P: np.ndarray) -> dict[str, float]:
    """Largest speed (m/s), acceleration (m/s^2) and jerk (m/s^3) of positions P (K, 3) sampled at
    the times t (K,; every dt), by finite differences, as a controller interpolating them sees them."""
    if len(t) < 4:
        return {"v_max": 0.0, "a_max": 0.0, "j_max": 0.0}
    dt = float(t[1] - t[0])
    d = [np.diff(P, n, axis=0) for n in (1, 2, 3)]
    return {k: float(np.linalg.norm(x, axis=1).max() / dt**n) for n, (k, x) in enumerate(zip(("v_max", "a_max", "j_max"), d), 1)}


# the L1 norm of the third derivative of the unit Gaussian: a force smoothed with sigma changes its
# third derivative by at most this times its range over sigma^3
GAUSS_D3_L1 = 1.51


def command_jerk_bound(j_max: float, compliance: float, force_limit: float, force_smoothing: float) -> float:
    """Bound (m/s^3) on the jerk of a pre-compensated command p - C F: the path's j_max plus the
    largest compliance (m/N) times the third derivative of a predicted force within +-force_limit (N)
    smoothed by a Gaussian of force_smoothing (s). inf without smoothing (the force may step)."""
    if force_smoothing <= 0:
        return math.inf
    return j_max + compliance * GAUSS_D3_L1 * force_limit / force_smoothing**3
