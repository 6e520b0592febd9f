"""Jerk-limited timing along the path parameter with ruckig (1 DOF), at the controller period.

The community ruckig has no intermediate waypoints (and setting them would send the problem to a
remote service), so the path is timed along its arc length s: a velocity envelope from the feed
limits (stopping at sharp corners and at path ends, slowing down ahead of every drop in the limit),
then ruckig's online ``update`` each period dt with the envelope ahead as its velocity limit. Where
the jerk-limited braking would still overrun a limit, the envelope ahead of it is lowered and the
segment re-timed.
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

import numpy as np
import ruckig

from ronaf.models.errors import RonafValueError


@dataclass(frozen=True)
class TimingParams:
    """Controller period dt (s); limits along the path: a_max (m/s^2), j_max (m/s^3); stop at
    corners turning more than corner_deg; on curves, the feed direction (and with it the cutting
    force) turns at most turn_rate (rad/s) and the lateral acceleration v^2/R stays under a_max.

    The turn rate matters because the compliant arm's force lags the feed by about a tenth of a
    second: a force turning at omega is off by about omega * lag of its own size, and so is its
    deflection. On the innermost rings (radius well under a millimetre) the plain feed would turn
    the force at 10-30 rad/s.

    force_smoothing (s): the predicted force is smoothed along time (Gaussian, this sigma). At a
    corner stop the plain model turns it from one setpoint to the next (a plunge's axial force
    becomes a link's feed force), and the pre-compensated command, p - C F, would jump with it by
    tens of micrometres in one cycle, which the burr in the bone follows for that cycle. The real
    force cannot turn faster than the arm winds up (about 0.1 s); 0 switches the smoothing off.

    Cartesian limits: a_max and j_max bound the burr centre's acceleration and jerk in space, not
    only along the path. Between stops the polyline is resampled every path_sample (m) and smoothed
    with a Gaussian of path_smoothing (m of arc length; both ends of a run kept, with their tangent),
    so its polygon vertices become curves of bounded curvature and curvature rate; positions come
    from a C2 cubic spline through the samples. The limits are then shared out (``BUDGET``): along
    the path ruckig may use A_T a_max and J_T j_max; across it the curvature limits the speed to
    v^2 kappa <= A_N a_max and v^3 |d3x/ds3| <= J_G j_max, and the tangential acceleration on a
    curve to 3 v kappa a <= J_A j_max, so |a| <= a_max and |j| <= j_max by construction."""

    dt: float = 0.004
    a_max: float = 0.02
    j_max: float = 0.2
    corner_deg: float = 30.0
    turn_rate: float = 4.0
    force_smoothing: float = 0.02
    path_smoothing: float = 0.05e-3
    path_sample: float = 0.025e-3

    def __post_init__(self) -> None:
        if not 1e-4 <= self.dt <= 0.1:
            raise RonafValueError(f"dt must be 0.1-100 ms, got {self.dt * 1e3:g} ms")
        if not (0 < self.a_max <= 10 and 0 < self.j_max <= 1000):
            raise RonafValueError("a_max must be in (0, 10] m/s^2 and j_max in (0, 1000] m/s^3")
        if not 0 < self.corner_deg < 180:
            raise RonafValueError("corner_deg must be in (0, 180)")
        if not 0 < self.turn_rate <= 1e3:
            raise RonafValueError(f"turn_rate must be in (0, 1000] rad/s, got {self.turn_rate}")
        if not 0 <= self.force_smoothing <= 1.0:
            raise RonafValueError(f"force_smoothing must be 0-1000 ms, got {self.force_smoothing * 1e3:g} ms")
        if not (0 <= self.path_smoothing <= 1e-3 and 1e-6 <= self.path_sample <= 0.5e-3):
            raise RonafValueError("path_smoothing must be 0-1 mm and path_sample 0.001-0.5 mm")


# shares of a_max and j_max (see TimingParams): along the path (ruckig: A_T, J_T), across it (the
# curvature: A_N), the geometric jerk v^3 |d3x/ds3| (J_G) and the cross term 3 v kappa a (J_A).
# sqrt(A_T^2 + A_N^2) = 1 and sqrt(J_T^2 + J_A^2) + J_G < 1: the Cartesian acceleration and jerk
# stay within a_max and j_max
BUDGET = {"A_T": 0.8, "A_N": 0.6, "J_T": 0.6, "J_A": 0.2, "J_G": 0.35}


def _smooth_run(P: np.ndarray, h: float, sigma: float) -> np.ndarray:
    """One stop-to-stop run of a polyline (n, 3), resampled every ~h (m) of arc length and smoothed
    with a Gaussian of sigma (m) along it; both end points and the end tangents are kept (odd
    reflection about each end)."""
    from scipy.ndimage import gaussian_filter1d

    seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    n = max(int(math.ceil(s[-1] / h)), 1)
    su = np.linspace(0.0, s[-1], n + 1)
    U = np.column_stack([np.interp(su, s, P[:, i]) for i in range(3)])
    if sigma <= 0 or n < 3:
        return U
    step = s[-1] / n
    m = min(int(math.ceil(4 * sigma / step)), n)
    padded = np.vstack([2 * U[0] - U[m:0:-1], U, 2 * U[-1] - U[-2:-m - 2:-1]])
    S = gaussian_filter1d(padded, sigma / step, axis=0, mode="nearest", truncate=4.0)[m:m + n + 1]
    S[0], S[-1] = U[0], U[-1]
    return S


def smooth_path(points: np.ndarray, stops: np.ndarray, h: float, sigma: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The polyline (N, 3) resampled and smoothed between its stops (``_smooth_run``). Returns the new
    points (M, 3), the index of the original sample each new one stands for (the segment it lies on,
    arriving at that index) and the new stop flags (M,)."""
    idx = np.where(stops)[0]
    out, src, stp = [points[:1]], [np.zeros(1, int)], [np.ones(1, bool)]
    for a, b in zip(idx[:-1], idx[1:]):
        P = points[a:b + 1]
        S = _smooth_run(P, h, sigma)[1:]
        seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
        s = np.concatenate([[0.0], np.cumsum(seg)])
        su = np.linspace(0.0, s[-1], len(S) + 1)[1:]
        src.append(a + np.clip(np.searchsorted(s, su, side="left"), 1, len(P) - 1))
        out.append(S)
        f = np.zeros(len(S), bool)
        f[-1] = True
        stp.append(f)
    return np.vstack(out), np.concatenate(src), np.concatenate(stp)


class PathSpline:
    """A C2 cubic spline through the samples of each stop-to-stop run of a polyline, by arc length:
    ``eval(s, nu)`` gives the nu-th derivative (nu = 0..3) at arc lengths s (m)."""

    def __init__(self, points: np.ndarray, s: np.ndarray, stops: np.ndarray) -> None:
        from scipy.interpolate import CubicSpline

        idx = np.where(stops)[0]
        self.bounds = s[idx]
        self.splines = []
        for a, b in zip(idx[:-1], idx[1:]):
            if b - a >= 2:
                self.splines.append(CubicSpline(s[a:b + 1], points[a:b + 1], axis=0))
            else:
                self.splines.append(_Linear(s[a], points[a], s[b], points[b]))

    def eval(self, s: np.ndarray, nu: int = 0) -> np.ndarray:
        s = np.asarray(s, dtype=float)
        run = np.clip(np.searchsorted(self.bounds, s, side="right") - 1, 0, len(self.splines) - 1)
        out = np.empty((len(s), 3))
        for r in np.unique(run):
            sel = run == r
            out[sel] = self.splines[r](s[sel], nu)
        return out


class _Linear:
    """A straight stretch between two samples, called like a CubicSpline."""

    def __init__(self, s0: float, p0: np.ndarray, s1: float, p1: np.ndarray) -> None:
        self.s0, self.p0 = s0, p0
        self.u = (p1 - p0) / max(s1 - s0, 1e-15)

    def __call__(self, s: np.ndarray, nu: int = 0) -> np.ndarray:
        if nu == 0:
            return self.p0 + (s - self.s0)[:, None] * self.u
        if nu == 1:
            return np.tile(self.u, (len(s), 1))
        return np.zeros((len(s), 3))


def curvature_limits(spline: PathSpline, s: np.ndarray, p: TimingParams) -> tuple[np.ndarray, np.ndarray]:
    """(v_lim, kappa) at the samples s (m): the speed (m/s) that keeps the normal acceleration
    v^2 kappa and the geometric jerk v^3 |d3x/ds3| within their shares of a_max and j_max (see
    BUDGET), and the curvature kappa (1/m)."""
    kappa = np.linalg.norm(spline.eval(s, 2), axis=1)
    x3 = np.linalg.norm(spline.eval(s, 3), axis=1)
    # the third derivative is constant within a spline piece: take the larger of the pieces on either
    # side of each sample
    x3 = np.maximum(x3, np.maximum(np.concatenate([x3[1:], x3[-1:]]), np.concatenate([x3[:1], x3[:-1]])))
    with np.errstate(divide="ignore"):
        v = np.minimum(np.sqrt(BUDGET["A_N"] * p.a_max / kappa), np.cbrt(BUDGET["J_G"] * p.j_max / x3))
    return v, kappa


def tangential_limits(kappa: np.ndarray, v_lim: np.ndarray, p: TimingParams) -> np.ndarray:
    """The tangential acceleration (m/s^2) allowed at each sample: A_T a_max, and on a curve of
    curvature kappa (1/m) at up to v_lim (m/s) what keeps the cross term 3 v kappa a of the jerk
    within J_A j_max (never below 5 % of a_max)."""
    with np.errstate(divide="ignore"):
        a = BUDGET["J_A"] * p.j_max / (3.0 * kappa * v_lim)
    return np.clip(np.nan_to_num(a, nan=np.inf), 0.05 * p.a_max, BUDGET["A_T"] * p.a_max)


def corner_stops(points: np.ndarray, corner_deg: float) -> np.ndarray:
    """True at samples where the polyline turns by more than corner_deg (and at both ends)."""
    d = np.diff(points, axis=0)
    n = np.linalg.norm(d, axis=1)
    u = d / np.maximum(n, 1e-15)[:, None]
    cosang = np.einsum("ij,ij->i", u[:-1], u[1:])
    stop = np.zeros(len(points), bool)
    stop[0] = stop[-1] = True
    stop[1:-1] = cosang < math.cos(math.radians(corner_deg))
    return stop


def turn_radius(points: np.ndarray, s: np.ndarray, span: float) -> np.ndarray:
    """Radius (m) of the circle through the samples about ``span`` (m of arc length) before and
    after each sample of a polyline (N, 3) with arc length s (N,); inf where it runs straight."""
    i0 = np.clip(np.searchsorted(s, s - span, side="left"), 0, len(s) - 1)
    i1 = np.clip(np.searchsorted(s, s + span, side="right") - 1, 0, len(s) - 1)
    a = points - points[i0]
    b = points[i1] - points
    c = points[i1] - points[i0]
    cross = np.linalg.norm(np.cross(a, b), axis=1)
    lens = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1) * np.linalg.norm(c, axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        R = lens / (2.0 * cross)
    return np.where(cross > 1e-18, R, np.inf)


def curve_limits(R: np.ndarray, p: TimingParams, v_floor: float) -> np.ndarray:
    """Speed limit (m/s) on a curve of radius R (m): turn rate v/R <= turn_rate and lateral
    acceleration v^2/R <= a_max, never below v_floor."""
    with np.errstate(invalid="ignore"):
        v = np.minimum(p.turn_rate * R, np.sqrt(p.a_max * R))
    return np.maximum(np.nan_to_num(v, nan=np.inf, posinf=np.inf), v_floor)


def envelope(s: np.ndarray, v_lim: np.ndarray, stops: np.ndarray, a: float | np.ndarray) -> np.ndarray:
    """Largest speed (m/s) at each s from which one can slow to every limit ahead with decel a
    (m/s^2; one value, or one per sample)."""
    v = np.where(stops, 0.0, v_lim).astype(float).tolist()
    ds = np.diff(s).tolist()
    a = np.broadcast_to(np.asarray(a, dtype=float), (len(s),)).tolist()
    for i in range(len(s) - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * a[i] * ds[i]))
    for i in range(1, len(s)):
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * a[i - 1] * ds[i - 1]))
    return np.array(v)


def _time_segment(s: np.ndarray, v_env: np.ndarray, p: TimingParams,
                  a_cap: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time one stop-to-stop stretch; returns s, v, a at every period (excluding the start).
    ``a_cap``: the tangential acceleration allowed at each sample (default A_T a_max everywhere);
    ruckig gets the smallest over the stretch it may reach before it could stop."""
    otg = ruckig.Ruckig(1, p.dt)
    inp = ruckig.InputParameter(1)
    out = ruckig.OutputParameter(1)
    inp.current_position = [float(s[0])]
    inp.current_velocity = [0.0]
    inp.current_acceleration = [0.0]
    inp.target_position = [float(s[-1])]
    inp.target_velocity = [0.0]
    inp.target_acceleration = [0.0]
    a_top = BUDGET["A_T"] * p.a_max
    if a_cap is None:
        a_cap = np.full(len(s), a_top)
    inp.max_acceleration = [a_top]
    inp.max_jerk = [BUDGET["J_T"] * p.j_max]
    inp.min_velocity = [0.0]  # never back up along the path
    t_j = a_top / (BUDGET["J_T"] * p.j_max)
    ss, vv, aa = [], [], []
    pos, vel = float(s[0]), 0.0
    a_now = a_top
    # plain lists and bisect: the same windows and minima as numpy's searchsorted and min, without
    # numpy's per-call overhead on a window of a few samples, once per period
    s_l, env_l, cap_l, n = s.tolist(), v_env.tolist(), np.asarray(a_cap, dtype=float).tolist(), len(s)
    for _ in range(10_000_000):
        look = vel * (2 * t_j + 2 * p.dt) + vel * vel / a_now + 1e-9
        i0 = bisect.bisect_right(s_l, pos) - 1
        i1 = bisect.bisect_right(s_l, pos + look) + 1
        lo, hi = max(i0, 0), min(max(i1, i0 + 2), n)
        cap = min(env_l[lo:hi])
        a_now = min(cap_l[lo:hi])
        inp.max_velocity = [max(cap, 1e-7)]
        inp.max_acceleration = [a_now]
        res = otg.update(inp, out)
        if res not in (ruckig.Result.Working, ruckig.Result.Finished):
            raise RonafValueError(f"ruckig failed to time the path ({res})")
        pos, vel, acc = out.new_position[0], out.new_velocity[0], out.new_acceleration[0]
        ss.append(pos)
        vv.append(vel)
        aa.append(acc)
        out.pass_to_input(inp)
        if res == ruckig.Result.Finished:
            break
    return np.array(ss), np.array(vv), np.array(aa)


def time_along(s: np.ndarray, v_lim: np.ndarray, stops: np.ndarray, p: TimingParams = TimingParams(),
               max_iter: int = 12, a_cap: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Time a path parameter s (M,) under per-sample speed limits v_lim (M,) with stops (M,), and
    per-sample tangential acceleration limits a_cap (M,; default A_T a_max).

    Returns (t, s, v, a) sampled exactly every dt from t = 0, starting and ending at rest."""
    if len(s) < 2 or np.any(np.diff(s) < 0) or not np.all(np.isfinite(v_lim)) or np.any(v_lim <= 0):
        raise RonafValueError("time_along needs increasing s and positive finite limits")
    lim = v_lim.astype(float).copy()
    acc = np.full(len(s), BUDGET["A_T"] * p.a_max) if a_cap is None else np.asarray(a_cap, dtype=float)
    t_j = BUDGET["A_T"] * p.a_max / (BUDGET["J_T"] * p.j_max)
    stop_idx = np.where(stops)[0]
    S, V, A = [np.array([s[0]])], [np.array([0.0])], [np.array([0.0])]
    for a_i, b_i in zip(stop_idx[:-1], stop_idx[1:]):
        if s[b_i] - s[a_i] < 1e-12:
            continue
        seg = slice(a_i, b_i + 1)
        s_seg, l_seg = s[seg], lim[seg].copy()
        no_stop = np.zeros(len(s_seg), bool)  # ruckig itself starts from and stops at rest
        for _ in range(max_iter):
            env = np.maximum(envelope(s_seg, l_seg, no_stop, 0.5 * acc[seg]), 1e-7)
            so, vo, ao = _time_segment(s_seg, env, p, acc[seg])
            allowed = l_seg[np.clip(np.searchsorted(s_seg, so, side="right") - 1, 0, len(s_seg) - 1)]
            allowed = np.minimum(allowed, l_seg[np.clip(np.searchsorted(s_seg, so, side="left"), 0, len(s_seg) - 1)])
            over = vo > allowed * (1 + 1e-4) + 1e-9
            if not over.any():
                break
            k = int(np.argmax(over))
            j = int(np.searchsorted(s_seg, so[k]))
            back = int(np.searchsorted(s_seg, so[k] - 4 * (vo[k] * t_j + p.dt * vo[k]) - 1e-6))
            l_seg[max(back, 1):j + 1] = np.minimum(l_seg[max(back, 1):j + 1], 0.85 * vo[k])
        else:
            raise RonafValueError("timing did not settle under the feed limits; lower a_max or raise j_max")
        S.append(np.clip(so, s_seg[0], s_seg[-1]))
        V.append(vo)
        A.append(ao)
    s_out = np.concatenate(S)
    t = np.arange(len(s_out)) * p.dt
    return t, s_out, np.concatenate(V), np.concatenate(A)
