"""The stream's safety rules as small pure functions (ARCHITECTURE.md, "Safety behaviour").

Each rule looks at samples and limits and returns a verdict; the corrector (online.py) applies
them every cycle and publishes every state change with a reason code and a sentence.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from enum import IntEnum

import numpy as np
from scipy.spatial import cKDTree

from ronaf.models.errors import RonafValueError
from ronaf.models.jit import njit, warms_up


class Reason(IntEnum):
    NONE = 0
    STARTED = 1
    FT_STALE_HOLD = 2
    FT_STALE_FEED_HOLD = 3
    FT_RECOVERED = 4
    TRACKER_STALE = 5
    TRACKER_RECOVERED = 6
    BAD_SAMPLE = 7
    CORRECTION_LIMIT = 8
    ENVELOPE = 9
    FORCE_LIMIT = 10
    RETRACTED = 11
    DRB_MOVED = 12
    PAUSE_REQUEST = 13
    RESUME_REQUEST = 14
    STOP_REQUEST = 15
    FINISHED = 16
    ROBOT_STALE = 17
    INTERNAL_ERROR = 18  # an exception inside a cycle: feed hold, then stopped (retract over the force limit)
    ENVELOPE_CLAMP = 19  # the online correction clamped to the envelope (the state does not change)
    BREAKTHROUGH = 20  # the burr left bone: retract along the tool axis, then paused; resume skips the region


@dataclass(frozen=True)
class SafetyLimits:
    """Limits of the stream (SI). Stale F/T: older than ``ft_hold_cycles`` periods -> hold the last
    correction; older than ``ft_stop_cycles`` -> feed hold. Tracker older than ``tracker_stale_periods``
    of its period -> tracker correction off. ``max_correction`` (m) beyond -> stop; the correction
    changes at most ``max_correction_rate`` (m/s). ``envelope_margin`` (m): the expected burr centre
    must stay within it of a planned burr centre. |F| above ``force_limit`` (N) -> feed hold, then
    retract ``retract_distance`` (m) along the tool axis at ``retract_speed`` (m/s). F/T samples above
    ``ft_range`` (N) or changing faster than ``max_force_rate`` (N/s) are rejected. DRB moved by more
    than ``drb_translation`` (m) / ``drb_rotation`` (rad) -> pause. ``unloaded_margin`` (m; None: off):
    the command never puts the unloaded burr (where it goes when the force vanishes) farther than this
    from a planned burr centre; a lead beyond it (pre-compensation and online correction together)
    is pulled back toward the nearest planned centre, so a burr that breaks out of the stock springs
    no farther than this beyond the planned bed, at the cost of the accuracy the lead was for."""

    dt: float = 0.004
    ft_hold_cycles: int = 3
    ft_stop_cycles: int = 25
    tracker_period: float = 1 / 60
    tracker_stale_periods: int = 4
    max_correction: float = 1.0e-3
    max_correction_rate: float = 5.0e-3
    envelope_margin: float = 0.5e-3
    force_limit: float = 35.0
    ft_range: float = 63.0
    max_force_rate: float = 20000.0
    retract_distance: float = 5.0e-3
    retract_speed: float = 5.0e-3
    drb_translation: float = 1.0e-3
    drb_rotation: float = np.radians(1.0)
    robot_stale_cycles: int = 25
    unloaded_margin: float | None = None

    def __post_init__(self) -> None:
        if not self.ft_stop_cycles > self.ft_hold_cycles >= 1:
            raise RonafValueError("need ft_stop_cycles > ft_hold_cycles >= 1")
        for k in ("dt", "max_correction", "max_correction_rate", "envelope_margin", "force_limit", "retract_speed"):
            if not getattr(self, k) > 0:
                raise RonafValueError(f"safety limit {k} must be > 0")
        if self.unloaded_margin is not None and not self.unloaded_margin > 0:
            raise RonafValueError(f"safety limit unloaded_margin must be > 0 (or None: off), got {self.unloaded_margin}")


def ft_staleness(age: float | None, lim: SafetyLimits) -> str:
    """'fresh', 'hold' or 'stop' for an F/T sample of this age (s; None: never received). The age
    counts in whole periods (rounded): a sensor on the cycle's clock gives ages of exact multiples
    of dt, where comparing the raw quotient would leave the verdict to rounding."""
    if age is None:
        return "stop"
    cycles = age / lim.dt
    if cycles > lim.ft_stop_cycles + 0.5:
        return "stop"
    if cycles > lim.ft_hold_cycles + 0.5:
        return "hold"
    return "fresh"


def tracker_fresh(age: float | None, lim: SafetyLimits) -> bool:
    return age is not None and age <= lim.tracker_period * lim.tracker_stale_periods


def ft_sample_ok(force: np.ndarray, overrange: bool, prev: np.ndarray | None, dt_prev: float, lim: SafetyLimits) -> str | None:
    """None when the F/T sample may be used, else why it is rejected."""
    fx, fy, fz = np.asarray(force, dtype=float)[:3].tolist()  # scalar math: this runs every cycle
    if overrange or not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):
        return "over-range or non-finite F/T sample"
    biggest = max(abs(fx), abs(fy), abs(fz))
    if biggest > lim.ft_range:
        return f"force {biggest:.1f} N beyond the sensor range {lim.ft_range:g} N"
    if prev is not None and dt_prev > 0:
        px, py, pz = np.asarray(prev, dtype=float)[:3].tolist()
        jump = math.sqrt((fx - px) ** 2 + (fy - py) ** 2 + (fz - pz) ** 2)
        if jump > lim.max_force_rate * dt_prev + 5.0:
            return f"force jumped {jump:.1f} N in {dt_prev * 1e3:.1f} ms"
    return None


def limit_rate(current: np.ndarray, desired: np.ndarray, max_rate: float, dt: float, release_factor: float = 1.0) -> np.ndarray:
    """Move ``current`` toward ``desired`` by at most max_rate * dt (Euclidean). A correction that
    shrinks (back toward the plan, which is inside the envelope) may move ``release_factor`` times
    faster: when the tool leaves the material its deflection vanishes within milliseconds, and a
    slowly unwinding correction would push the burr into the wall."""
    d = desired - current
    n = math.sqrt(float(d @ d))
    step = max_rate * dt
    if float(desired @ desired) < float(current @ current):
        step *= release_factor
    return desired.copy() if n <= step else current + d * (step / n)


@dataclass
class DRBMonitor:
    """Watches a dynamic reference base: alarm when it moves from its pose at registration by more
    than ``max_translation`` (m) or ``max_rotation`` (rad)."""

    X_ref: np.ndarray
    max_translation: float = 0.5e-3
    max_rotation: float = np.radians(0.5)

    def check(self, X_now: np.ndarray) -> tuple[bool, float, float]:
        """(moved, translation m, rotation rad) of the current pose against the reference."""
        X_now = np.asarray(X_now, float)
        d = X_now[:3, 3] - self.X_ref[:3, 3]  # the origin's displacement (in the reference's parent frame)
        dt = math.sqrt(d.dot(d))
        cos = (float((self.X_ref[:3, :3] * X_now[:3, :3]).sum()) - 1.0) / 2.0  # trace(R_ref^T R_now)
        ang = math.acos(min(max(cos, -1.0), 1.0))
        return (dt > self.max_translation or ang > self.max_rotation), dt, ang


class Envelope:
    """Expected burr centres must stay within ``margin`` of a planned burr centre (frame I).

    Every planned centre keeps the ball inside the cavity, so a centre within the margin of one keeps
    it inside the cavity grown by the margin: a sufficient, conservative test (the planned
    centres are the plan's setpoints, micrometres apart)."""

    def __init__(self, p_I: np.ndarray, margin: float, window: int = 64) -> None:
        self.p_I = np.asarray(p_I, float)
        self.tree = cKDTree(self.p_I)
        self.margin, self.window = margin, window

    def distance(self, p_I: np.ndarray) -> float:
        return float(self.tree.query(p_I)[0])

    def pull_within(self, p_I: np.ndarray, margin: float, near: int) -> np.ndarray | None:
        """p_I moved toward its nearest planned centre until within ``margin`` of it (m, frame I), or
        None when it already is within the margin of one; ``near`` as in ``inside``."""
        lo = max(near - self.window, 0)
        P = self.p_I[lo:near + self.window]
        d2 = ((P - p_I) ** 2).sum(axis=1)
        j = int(np.argmin(d2))
        if d2[j] <= margin * margin:
            return None
        d, i = self.tree.query(p_I)
        if d <= margin:
            return None
        c = self.p_I[i] if d * d < d2[j] else P[j]
        v = p_I - c
        return c + v * (margin / float(np.sqrt(v @ v)))

    def expected_inside(self, X_IW: np.ndarray, target_W: np.ndarray, deflection_W: np.ndarray, lift: float, near: int) -> bool:
        """Whether the burr, commanded to target_W and deflected by deflection_W (m, W), lies within the
        margin of a planned centre. A retract lifts it by ``lift`` (m) straight up the tool axis,
        inside the column the burr has milled: the lift does not count."""
        p_I = X_IW[:3, :3] @ (target_W + deflection_W) + X_IW[:3, 3]
        p_I[2] -= lift
        return self.inside(p_I, near=near)

    def judge(self, X_IW: np.ndarray, plan_target: np.ndarray, online: np.ndarray, deflection: np.ndarray,
              plan_deflection: np.ndarray, lift: float, near: int) -> tuple[float | None, float]:
        """The envelope's verdict on one setpoint (W, m): (the fraction of the online correction that
        may be kept, the distance (m) of the plan's own expected burr from the planned path).

        1.0: the corrected setpoint (plan_target + online) with the deflection under the measured
        force is inside (nearly every cycle; one look-up). None: the plan's own setpoint with the
        deflection the plan predicts is outside; the setpoint must be refused. Else the largest
        fraction (to 1/1024) that keeps the expected burr inside, 0 where even the plan's own
        setpoint under the measured force is outside (the force, not ronaf's correction, moves the
        burr there)."""
        if self.expected_inside(X_IW, plan_target + online, deflection, lift, near):
            return 1.0, 0.0
        if not self.expected_inside(X_IW, plan_target, plan_deflection, lift, near):
            p_I = X_IW[:3, :3] @ (plan_target + plan_deflection) + X_IW[:3, 3]
            p_I[2] -= lift
            return None, self.distance(p_I)
        lo, hi = 0.0, 1.0
        if self.expected_inside(X_IW, plan_target, deflection, lift, near):
            for _ in range(10):
                mid = 0.5 * (lo + hi)
                if self.expected_inside(X_IW, plan_target + mid * online, deflection, lift, near):
                    lo = mid
                else:
                    hi = mid
        return lo, 0.0

    def inside(self, p_I: np.ndarray, near: int | None = None) -> bool:
        """Within the margin of a planned centre. ``near``: a row index to look around first (the
        streamer's current row); a centre found there decides it at once, else the tree does (the
        answer is the same either way, only faster in the usual case)."""
        if near is not None and min_sq_distance(self.p_I, p_I, near - self.window, near + self.window) <= self.margin * self.margin:
            return True
        return self.distance(p_I) <= self.margin


# ---------------------------------------------------------------- compiled
@njit(cache=True)
def min_sq_distance(P: np.ndarray, p: np.ndarray, lo: int, hi: int) -> float:
    """Smallest squared distance (m^2) from p (3,) to the rows lo..hi-1 of P (n, 3); inf if none."""
    best = np.inf
    for i in range(max(lo, 0), min(hi, P.shape[0])):
        dx, dy, dz = P[i, 0] - p[0], P[i, 1] - p[1], P[i, 2] - p[2]
        best = min(best, dx * dx + dy * dy + dz * dz)
    return best



@warms_up
def _warm_up() -> None:
    min_sq_distance(np.zeros((2, 3)), np.array([0.0, 0.0, 1.0]), 0, 2)
