"""Jerk-limited timing along the path parameter with ruckig (1 DOF), at the controller period.

The community ruckig has no intermediate waypoints (and setting them would send the problem to a
remote service), so the path is timed along its arc length s: a velocity envelope from the feed
limits (stopping at sharp corners and at path ends, slowing down ahead of every drop in the limit),
then ruckig's online ``update`` each period dt with the envelope ahead as its velocity limit. Where
the jerk-limited braking would still overrun a limit, the envelope ahead of it is lowered and the
segment re-timed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import ruckig

from models.errors import RonafValueError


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
    force cannot turn faster than the arm winds up (about 0.1 s); 0 switches the smoothing off."""

    dt: float = 0.004
    a_max: float = 0.02
    j_max: float = 0.2
    corner_deg: float = 30.0
    turn_rate: float = 4.0
    force_smoothing: float = 0.02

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


def envelope(s: np.ndarray, v_lim: np.ndarray, stops: np.ndarray, a: float) -> np.ndarray:
    """Largest speed (m/s) at each s from which one can slow to every limit ahead with decel a."""
    v = np.where(stops, 0.0, v_lim).astype(float)
    ds = np.diff(s)
    for i in range(len(s) - 2, -1, -1):
        v[i] = min(v[i], math.sqrt(v[i + 1] ** 2 + 2 * a * ds[i]))
    for i in range(1, len(s)):
        v[i] = min(v[i], math.sqrt(v[i - 1] ** 2 + 2 * a * ds[i - 1]))
    return v


def _time_segment(s: np.ndarray, v_env: np.ndarray, p: TimingParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Time one stop-to-stop stretch; returns s, v, a at every period (excluding the start)."""
    otg = ruckig.Ruckig(1, p.dt)
    inp = ruckig.InputParameter(1)
    out = ruckig.OutputParameter(1)
    inp.current_position = [float(s[0])]
    inp.current_velocity = [0.0]
    inp.current_acceleration = [0.0]
    inp.target_position = [float(s[-1])]
    inp.target_velocity = [0.0]
    inp.target_acceleration = [0.0]
    inp.max_acceleration = [p.a_max]
    inp.max_jerk = [p.j_max]
    inp.min_velocity = [0.0]  # never back up along the path
    t_j = p.a_max / p.j_max
    a_env = 0.5 * p.a_max
    ss, vv, aa = [], [], []
    pos, vel = float(s[0]), 0.0
    for _ in range(10_000_000):
        look = vel * (2 * t_j + 2 * p.dt) + vel * vel / (2 * a_env) + 1e-9
        i0 = int(np.searchsorted(s, pos, side="right")) - 1
        i1 = int(np.searchsorted(s, pos + look, side="right")) + 1
        cap = float(v_env[max(i0, 0):max(i1, i0 + 2)].min())
        inp.max_velocity = [max(cap, 1e-7)]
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
               max_iter: int = 12) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Time a path parameter s (M,) under per-sample speed limits v_lim (M,) with stops (M,).

    Returns (t, s, v, a) sampled exactly every dt from t = 0, starting and ending at rest."""
    if len(s) < 2 or np.any(np.diff(s) < 0) or not np.all(np.isfinite(v_lim)) or np.any(v_lim <= 0):
        raise RonafValueError("time_along needs increasing s and positive finite limits")
    lim = v_lim.astype(float).copy()
    stop_idx = np.where(stops)[0]
    S, V, A = [np.array([s[0]])], [np.array([0.0])], [np.array([0.0])]
    for a_i, b_i in zip(stop_idx[:-1], stop_idx[1:]):
        if s[b_i] - s[a_i] < 1e-12:
            continue
        seg = slice(a_i, b_i + 1)
        s_seg, l_seg = s[seg], lim[seg].copy()
        no_stop = np.zeros(len(s_seg), bool)  # ruckig itself starts from and stops at rest
        for _ in range(max_iter):
            env = np.maximum(envelope(s_seg, l_seg, no_stop, 0.5 * p.a_max), 1e-7)
            so, vo, ao = _time_segment(s_seg, env, p)
            allowed = l_seg[np.clip(np.searchsorted(s_seg, so, side="right") - 1, 0, len(s_seg) - 1)]
            allowed = np.minimum(allowed, l_seg[np.clip(np.searchsorted(s_seg, so, side="left"), 0, len(s_seg) - 1)])
            over = vo > allowed * (1 + 1e-4) + 1e-9
            if not over.any():
                break
            k = int(np.argmax(over))
            j = int(np.searchsorted(s_seg, so[k]))
            back = int(np.searchsorted(s_seg, so[k] - 4 * (vo[k] * (p.a_max / p.j_max) + p.dt * vo[k]) - 1e-6))
            l_seg[max(back, 1):j + 1] = np.minimum(l_seg[max(back, 1):j + 1], 0.85 * vo[k])
        else:
            raise RonafValueError("timing did not settle under the feed limits; lower a_max or raise j_max")
        S.append(np.clip(so, s_seg[0], s_seg[-1]))
        V.append(vo)
        A.append(ao)
    s_out = np.concatenate(S)
    t = np.arange(len(s_out)) * p.dt
    return t, s_out, np.concatenate(V), np.concatenate(A)
