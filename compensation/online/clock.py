"""The plan clock's rate, jerk limited (compiled): the corrector's feed rate r in [0, 1] moved toward a
target rate along the time-optimal profile with bounded change (acceleration) and bounded jerk.

This is the velocity interface of ruckig for one degree of freedom, written out so that the
corrector's whole cycle compiles: from (v, a) to the target velocity with zero acceleration, the
time-optimal profile is at most three phases (jerk at +-J up to a peak acceleration, the peak held
at +-A if reached, jerk back to zero). ``rate_step`` samples it one period later. The tests hold it
to ruckig's own result (tests/compensation/online/test_clock.py).
"""

from __future__ import annotations

import math

import numpy as np

from ronaf.models.jit import njit, warms_up


@njit(cache=True)
def _profile(v0: float, a0: float, vf: float, A: float, J: float):
    """The phases (jerk (3,), duration (3,)) of the time-optimal move from rate v0 with change a0
    to the rate vf at rest (units of the rate: 1, 1/s, 1/s^2 for v, a, jerk)."""
    jerk = np.zeros(3)
    dur = np.zeros(3)
    # where the rate ends if the change is brought to zero at once
    v_stop = v0 + a0 * abs(a0) / (2.0 * J)
    if abs(vf - v_stop) <= 1e-15 * max(1.0, abs(vf)):
        if a0 != 0.0:
            jerk[0] = -J if a0 > 0.0 else J
            dur[0] = abs(a0) / J
        return jerk, dur
    d = 1.0 if vf > v_stop else -1.0
    a0d, dv = d * a0, d * (vf - v0)
    peak = math.sqrt(max((2.0 * J * dv + a0d * a0d) / 2.0, 0.0))
    hold = 0.0
    if peak > A:
        peak = A
        # the rate gained on the way to the peak: rising to it, or (a change beyond its limit) falling
        first = (A * A - a0d * a0d) / (2.0 * J) if a0d <= A else (a0d * a0d - A * A) / (2.0 * J)
        hold = max((dv - first - A * A / (2.0 * J)) / A, 0.0)
    t1 = (peak - a0d) / J
    if t1 < 0.0:  # already beyond the peak (a change above its limit): bring it down first
        jerk[0], dur[0] = -d * J, -t1
    else:
        jerk[0], dur[0] = d * J, t1
    jerk[1], dur[1] = 0.0, hold
    jerk[2], dur[2] = -d * J, peak / J
    return jerk, dur


@njit(cache=True)
def rate_step(v0: float, a0: float, vf: float, A: float, J: float, dt: float):
    """The rate and its change one period dt (s) after (v0, a0) on the way to the target rate vf
    (change limited to A 1/s, jerk to J 1/s^2). Returns (v, a)."""
    if v0 == vf and a0 == 0.0:
        return v0, 0.0
    jerk, dur = _profile(v0, a0, vf, A, J)
    v, a, left = v0, a0, dt
    for i in range(3):
        if left <= 0.0:
            break
        t = min(dur[i], left)
        v += a * t + 0.5 * jerk[i] * t * t
        a += jerk[i] * t
        left -= t
    if left > 0.0:  # the profile ended within the period: at the target, at rest
        return vf, 0.0
    return v, a


@warms_up
def _warm_up() -> None:
    rate_step(0.0, 0.0, 1.0, 4.0, 40.0, 0.004)
