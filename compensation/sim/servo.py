"""The simulated arm's joint servo (compiled): it follows the joint setpoints given every period dt
after the controller's delay, either dead-beat (a gain per cycle) or as each joint's position loop,
a second-order system of a bandwidth and a damping, within the joint speed limits; its encoders
quantise what it reached."""

from __future__ import annotations

import numpy as np

from ronaf.models.errors import RonafValueError
from ronaf.models.jit import njit, warms_up

MAX_DELAY = 16  # cycles of setpoints the servo can hold back


def servo_dtype(nq: int) -> np.dtype:
    """The servo's settings and state: dt (s), the delay (cycles), the gain per cycle (1: dead-beat),
    the position loop's natural frequency wn (rad/s; 0: dead-beat), damping and its transition over
    a period (phi: the tracking error and its rate, see servo_step), the largest step per
    cycle (rad), the encoders' resolution (rad); the joints reached q, their speed qd (rad/s), the
    last target the loop acted on and the setpoints held back (a ring of MAX_DELAY)."""
    return np.dtype([("dt", "f8"), ("delay", "i8"), ("gain", "f8"), ("wn", "f8"), ("zeta", "f8"), ("phi", "f8", (2, 2)),
                     ("step_max", "f8", (nq,)),
                     ("resolution", "f8"), ("q", "f8", (nq,)), ("qd", "f8", (nq,)), ("r_prev", "f8", (nq,)),
                     ("queue", "f8", (MAX_DELAY, nq)), ("head", "i8"), ("ready", "u1")], align=True)


@njit(cache=True)
def servo_reset(s, q0: np.ndarray) -> None:
    """At rest at q0 (rad), every setpoint held back equal to it."""
    s.q[:] = q0
    s.qd[:] = 0.0
    s.r_prev[:] = q0
    for i in range(MAX_DELAY):
        s.queue[i, :] = q0
    s.head, s.ready = 0, True


@njit(cache=True)
def servo_step(s, q_set: np.ndarray) -> None:
    """One period with a new setpoint: the one of ``delay`` cycles ago is approached by ``gain`` of
    the way (dead-beat), or followed by each joint's loop with velocity feed-forward,
    q'' = wn^2 (r - q) + 2 zeta wn (r' - q') with r ramping from the last target to this one over
    the period (an industrial controller's: a ramp is followed without lag, a disturbance or a step
    settles at the loop's bandwidth), never faster than step_max per cycle. Exact: over a ramp the
    tracking error e = q - r obeys e'' = -wn^2 e - 2 zeta wn e', so (e, e') at the period's end is
    phi (e, e') at its start."""
    if not s.ready:
        servo_reset(s, q_set)
    n = q_set.shape[0]
    if s.delay > 0:
        target = s.queue[s.head].copy()
        s.queue[s.head, :] = q_set
        s.head = (s.head + 1) % s.delay
    else:
        target = q_set.copy()
    if s.wn > 0.0:
        for i in range(n):
            rd = (target[i] - s.r_prev[i]) / s.dt
            e, ed = s.q[i] - s.r_prev[i], s.qd[i] - rd
            s.r_prev[i] = target[i]
            e1 = s.phi[0, 0] * e + s.phi[0, 1] * ed
            ed1 = s.phi[1, 0] * e + s.phi[1, 1] * ed
            step = min(max(target[i] + e1 - s.q[i], -s.step_max[i]), s.step_max[i])
            v_max = s.step_max[i] / s.dt
            s.q[i] += step
            s.qd[i] = min(max(rd + ed1, -v_max), v_max)
        return
    for i in range(n):
        d = (target[i] - s.q[i]) * s.gain
        d = min(max(d, -s.step_max[i]), s.step_max[i])
        s.q[i] += d
        s.qd[i] = d / s.dt


@njit(cache=True)
def encoders(s) -> np.ndarray:
    """The measured joint positions (rad), quantised to the resolution (half to even)."""
    return np.rint(s.q / s.resolution) * s.resolution


def servo_record(dt: float, v_max: np.ndarray, delay_cycles: int = 1, gain: float = 1.0, resolution: float = 1e-6,
                 bandwidth_hz: float = 0.0, damping: float = 0.7) -> np.ndarray:
    """A servo (one-element record array, ``servo_dtype``), checked: ``bandwidth_hz`` > 0 makes each
    joint a second-order loop of that natural frequency and ``damping`` (else dead-beat at ``gain``)."""
    v_max = np.asarray(v_max, float)
    if not (dt > 0 and np.isfinite(dt)):
        raise RonafValueError(f"servo dt must be > 0 s, got {dt}")
    if not 0 < gain <= 1:
        raise RonafValueError(f"servo gain must be in (0, 1], got {gain}")
    if not 0 <= delay_cycles <= MAX_DELAY:
        raise RonafValueError(f"servo delay_cycles must be 0..{MAX_DELAY}, got {delay_cycles}")
    wn = 2.0 * np.pi * bandwidth_hz
    if not (np.isfinite(wn) and 0 <= bandwidth_hz < 0.5 / dt and damping > 0):
        raise RonafValueError(f"servo bandwidth must be 0..{0.5 / dt:.0f} Hz (below the cycle's Nyquist rate) and damping > 0, "
                              f"got {bandwidth_hz} Hz, {damping}")
    r = np.zeros(1, servo_dtype(len(v_max)))
    r["dt"], r["delay"], r["gain"], r["step_max"], r["resolution"] = dt, delay_cycles, gain, v_max * dt, resolution
    r["wn"], r["zeta"] = wn, damping
    if wn > 0:
        from scipy.linalg import expm

        r["phi"] = expm(np.array([[0.0, 1.0], [-wn * wn, -2.0 * damping * wn]]) * dt)
    return r


class ServoController:
    """The servo on its own (the simulated cell steps the same record in compiled code)."""

    def __init__(self, dt: float, v_max: np.ndarray, delay_cycles: int = 1, gain: float = 1.0, resolution: float = 1e-6,
                 bandwidth_hz: float = 0.0, damping: float = 0.7) -> None:
        self.record = servo_record(dt, v_max, delay_cycles, gain, resolution, bandwidth_hz, damping)

    @property
    def q(self) -> np.ndarray | None:
        """The joints reached (rad; None before the first setpoint)."""
        return self.record[0]["q"].copy() if self.record[0]["ready"] else None

    def reset(self, q0: np.ndarray) -> None:
        servo_reset(self.record[0], np.asarray(q0, float))

    def step(self, q_set: np.ndarray) -> np.ndarray:
        """Advance one period with a new setpoint; return the actual joint positions (rad)."""
        q_set = np.asarray(q_set, float)
        if not np.isfinite(q_set).all():
            raise RonafValueError("servo setpoint contains NaN or inf")
        servo_step(self.record[0], q_set)
        return self.record[0]["q"].copy()

    def encoders(self) -> np.ndarray:
        """Measured joint positions (rad), quantised."""
        return encoders(self.record[0])


@warms_up
def _warm_up() -> None:
    for bw in (0.0, 20.0):
        s = ServoController(0.004, np.ones(6), bandwidth_hz=bw)
        s.step(np.zeros(6))
        s.encoders()
