"""The simulated arm's joint servo (compiled): it follows the joint setpoints given every period dt
with a delay, a gain per cycle and joint speed limits, and its encoders quantise what it reached."""

from __future__ import annotations

import numpy as np

from ronaf.models.errors import RonafValueError
from ronaf.models.jit import njit, warms_up

MAX_DELAY = 16  # cycles of setpoints the servo can hold back


def servo_dtype(nq: int) -> np.dtype:
    """The servo's settings and state: dt (s), the delay (cycles), the gain per cycle (1: dead-beat),
    the largest step per cycle (rad), the encoders' resolution (rad); the joints reached q and the
    setpoints held back (a ring of MAX_DELAY)."""
    return np.dtype([("dt", "f8"), ("delay", "i8"), ("gain", "f8"), ("step_max", "f8", (nq,)), ("resolution", "f8"),
                     ("q", "f8", (nq,)), ("queue", "f8", (MAX_DELAY, nq)), ("head", "i8"), ("ready", "u1")], align=True)


@njit(cache=True)
def servo_reset(s, q0: np.ndarray) -> None:
    """At rest at q0 (rad), every setpoint held back equal to it."""
    s.q[:] = q0
    for i in range(MAX_DELAY):
        s.queue[i, :] = q0
    s.head, s.ready = 0, True


@njit(cache=True)
def servo_step(s, q_set: np.ndarray) -> None:
    """One period with a new setpoint: the one of ``delay`` cycles ago is approached by ``gain`` of
    the way, never faster than step_max per cycle."""
    if not s.ready:
        servo_reset(s, q_set)
    n = q_set.shape[0]
    if s.delay > 0:
        target = s.queue[s.head].copy()
        s.queue[s.head, :] = q_set
        s.head = (s.head + 1) % s.delay
    else:
        target = q_set.copy()
    for i in range(n):
        d = (target[i] - s.q[i]) * s.gain
        s.q[i] += min(max(d, -s.step_max[i]), s.step_max[i])


@njit(cache=True)
def encoders(s) -> np.ndarray:
    """The measured joint positions (rad), quantised to the resolution (half to even)."""
    return np.rint(s.q / s.resolution) * s.resolution


def servo_record(dt: float, v_max: np.ndarray, delay_cycles: int = 1, gain: float = 1.0, resolution: float = 1e-6) -> np.ndarray:
    """A servo (one-element record array, ``servo_dtype``), checked."""
    v_max = np.asarray(v_max, float)
    if not (dt > 0 and np.isfinite(dt)):
        raise RonafValueError(f"servo dt must be > 0 s, got {dt}")
    if not 0 < gain <= 1:
        raise RonafValueError(f"servo gain must be in (0, 1], got {gain}")
    if not 0 <= delay_cycles <= MAX_DELAY:
        raise RonafValueError(f"servo delay_cycles must be 0..{MAX_DELAY}, got {delay_cycles}")
    r = np.zeros(1, servo_dtype(len(v_max)))
    r["dt"], r["delay"], r["gain"], r["step_max"], r["resolution"] = dt, delay_cycles, gain, v_max * dt, resolution
    return r


class ServoController:
    """The servo on its own (the simulated cell steps the same record in compiled code)."""

    def __init__(self, dt: float, v_max: np.ndarray, delay_cycles: int = 1, gain: float = 1.0, resolution: float = 1e-6) -> None:
        self.record = servo_record(dt, v_max, delay_cycles, gain, resolution)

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
    s = ServoController(0.004, np.ones(6))
    s.step(np.zeros(6))
    s.encoders()
