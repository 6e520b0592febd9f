"""Simulated sensors and servo: pure, stepped with explicit time, seeded.

- ``ServoController``: tracks joint setpoints given every period dt with a delay, a first-order
  lag and joint speed limits; reports encoder readings with quantisation.
- ``SimTracker``: an NDI-like optical tracker: poses of rigid bodies in the tracker frame O at a
  fixed frame rate, delivered after a latency, with noise, an optional smooth absolute error field,
  dropouts and a frame counter.
- ``SimFTSensor``: a JR3-like 6-axis force/torque sensor: wrench in the sensor frame S, range
  clipping with an over-range flag, resolution, noise, bias drift and a sample counter.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from ronaf.models.errors import RonafValueError
from ronaf.models.poses import make_pose
from ronaf.models.jit import njit, warms_up
from ronaf.models.poses import rotvec_to_R

_SQRT3 = math.sqrt(3.0)  # np.sqrt(3) per tracker measurement costs a microsecond; the same value


# ----------------------------------------------------------------------------------- servo
@dataclass
class ServoController:
    """Joint servo: q_act follows the setpoint of ``delay_cycles`` ago with gain ``gain`` per cycle
    (1 = dead-beat), never faster than ``v_max`` (rad/s). Encoders quantise to ``resolution`` rad."""

    dt: float
    v_max: np.ndarray
    delay_cycles: int = 1
    gain: float = 1.0
    resolution: float = 1e-6
    q: np.ndarray = field(default=None)  # type: ignore[assignment]
    _queue: list = field(default_factory=list, repr=False)

    def __post_init__(self) -> None:
        if not (self.dt > 0 and np.isfinite(self.dt)):
            raise RonafValueError(f"servo dt must be > 0 s, got {self.dt}")
        if not 0 < self.gain <= 1:
            raise RonafValueError(f"servo gain must be in (0, 1], got {self.gain}")
        if self.delay_cycles < 0:
            raise RonafValueError("servo delay_cycles must be >= 0")
        self.v_max = np.asarray(self.v_max, dtype=float)
        self._step_max = self.v_max * self.dt  # rad per period

    def reset(self, q0: np.ndarray) -> None:
        self.q = np.array(q0, dtype=float)
        self._queue = [self.q.copy()] * self.delay_cycles

    def step(self, q_set: np.ndarray) -> np.ndarray:
        """Advance one period with a new setpoint; return the actual joint positions (rad)."""
        q_set = np.asarray(q_set, dtype=float)
        if self.q is None:
            self.reset(q_set)
        if not math.isfinite(float(q_set @ q_set)):  # finite exactly when every entry is (angles never overflow)
            raise RonafValueError("servo setpoint contains NaN or inf")
        self._queue.append(q_set.copy())
        target = self._queue.pop(0)
        dq = target - self.q
        if self.gain != 1.0:
            dq *= self.gain
        # np.clip costs several microseconds on a 6-vector; the two ufuncs do the same
        self.q = self.q + np.minimum(np.maximum(dq, -self._step_max), self._step_max)
        return self.q.copy()

    def encoders(self) -> np.ndarray:
        """Measured joint positions (rad), quantised."""
        return np.rint(self.q / self.resolution) * self.resolution  # np.round's own ufunc (half to even), called directly


# ----------------------------------------------------------------------------------- tracker
@dataclass(frozen=True)
class TrackerConfig:
    """Optical tracker settings (SI). ``noise_rms`` is the 3-D RMS position noise of a body (m);
    ``absolute_error`` the 3-D RMS of a smooth, fixed error field over the volume (m, up to 0.35 mm
    for a Polaris); ``rot_noise_rms`` the RMS rotation noise (rad)."""

    rate_hz: float = 60.0
    latency: float = 0.015
    noise_rms: float = 0.05e-3
    rot_noise_rms: float = 0.5e-3
    absolute_error: float = 0.0
    field_wavelength: float = 0.6
    dropout: float = 0.0
    occlusion_rate: float = 0.0  # line-of-sight interruptions of the occluded bodies per second
    occlusion_s: float = 0.5  # each one's length (s)
    occluded_bodies: tuple[str, ...] = ("tool",)  # the bodies a hand or the drape can hide

    def __post_init__(self) -> None:
        if not 1.0 <= self.rate_hz <= 1000.0:
            raise RonafValueError(f"tracker rate must be 1..1000 Hz, got {self.rate_hz}")
        for k in ("latency", "noise_rms", "rot_noise_rms", "absolute_error"):
            if getattr(self, k) < 0 or not np.isfinite(getattr(self, k)):
                raise RonafValueError(f"tracker {k} must be finite and >= 0")
        if not 0 <= self.dropout < 1:
            raise RonafValueError(f"tracker dropout probability must be in [0, 1), got {self.dropout}")
        if not (self.occlusion_rate >= 0 and self.occlusion_s >= 0):
            raise RonafValueError("tracker occlusion_rate and occlusion_s must be >= 0")


@dataclass(frozen=True)
class TrackerFrame:
    """One tracked body in one tracker frame. ``t_capture`` is when the cameras saw it (s),
    ``t_available`` when it reaches the host; ``X_OB`` is None when the body was not visible."""

    frame: int
    t_capture: float
    t_available: float
    body: str
    X_OB: np.ndarray | None


class SimTracker:
    """Stepped optical tracker. Call ``step(t, poses_O)`` with the true poses X_OB at time t."""

    def __init__(self, config: TrackerConfig = TrackerConfig(), seed: int | np.random.Generator = 0) -> None:
        self.config = config
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        field_rng = np.random.default_rng(self.rng.integers(2**32))
        self._k = field_rng.normal(size=(3, 3))
        self._k *= (2 * np.pi / config.field_wavelength) / np.linalg.norm(self._k, axis=1, keepdims=True)
        self._phase = field_rng.uniform(0, 2 * np.pi, 3)
        self.frame = 0
        self._next_t = 0.0
        self._pending: list[TrackerFrame] = []
        self._hidden_until: dict[str, float] = {}
        if config.occlusion_rate > 0:  # its own stream: without occlusions the other draws stay as they were
            self._occ_rng = np.random.default_rng(self.rng.integers(2**32))

    def _occluded(self, body: str, t: float) -> bool:
        """Whether ``body`` is hidden at the frame captured at t: an occlusion starts with
        probability rate x period per frame and lasts occlusion_s."""
        c = self.config
        if c.occlusion_rate <= 0 or body not in c.occluded_bodies:
            return False
        if t < self._hidden_until.get(body, -1.0):
            return True
        if self._occ_rng.random() < c.occlusion_rate * self.period:
            self._hidden_until[body] = t + c.occlusion_s
            return True
        return False

    @property
    def period(self) -> float:
        return 1.0 / self.config.rate_hz

    def field_error(self, p_O: np.ndarray) -> np.ndarray:
        """The fixed absolute position error (m) at a point of the tracker volume (3-D RMS as set)."""
        # Each component sin(k_i . p + phi_i) has RMS 1/sqrt(2); three of them: RMS sqrt(3/2).
        a = self.config.absolute_error / np.sqrt(1.5)
        return a * np.sin(self._k @ p_O + self._phase)

    def measure(self, X_OB: np.ndarray) -> np.ndarray:
        """One noisy measurement of a true pose."""
        c = self.config
        dp = self.rng.normal(0, c.noise_rms / _SQRT3, 3)
        if c.absolute_error > 0:
            dp = dp + self.field_error(X_OB[:3, 3])
        return noisy_pose(X_OB, dp, self.rng.normal(0, c.rot_noise_rms / _SQRT3, 3))  # compiled (compiled)

    def due(self, t: float) -> bool:
        """True when ``step(t, ...)`` will capture a frame (only then are the true poses needed)."""
        return t + 1e-12 >= self._next_t

    def step(self, t: float, poses_O: dict[str, np.ndarray]) -> list[TrackerFrame]:
        """Capture a frame if one is due at time t (s); return frames that became available by t.
        ``poses_O`` (the true poses X_OB) is read only when a frame is due."""
        if t + 1e-12 < self._next_t and (not self._pending or t + 1e-12 < self._pending[0].t_available):
            return []  # nothing due and nothing arrives yet (the frames in flight are in capture order): most periods
        c = self.config
        while t + 1e-12 >= self._next_t:
            for body, X in poses_O.items():
                visible = self.rng.random() >= c.dropout and not self._occluded(body, self._next_t)
                self._pending.append(
                    TrackerFrame(self.frame, self._next_t, self._next_t + c.latency, body,
                                 self.measure(X) if visible else None)
                )
            self.frame += 1
            self._next_t += self.period
        out = [f for f in self._pending if f.t_available <= t + 1e-12]
        self._pending = [f for f in self._pending if f.t_available > t + 1e-12]
        return out


# ----------------------------------------------------------------------------------- F/T
@dataclass(frozen=True)
class FTConfig:
    """Force/torque sensor settings (JR3 90M31A defaults): range per axis 63 N / 5 N m, resolution
    1/4000 of range, white noise (N, N m, standard deviation per axis), bias random walk
    (N/sqrt(s)), initial bias (N) and output rate (Hz)."""

    rate_hz: float = 1000.0
    force_range: float = 63.0
    torque_range: float = 5.0
    counts: int = 4000
    force_noise: float = 0.03
    torque_noise: float = 0.002
    bias_walk: float = 0.01
    initial_bias: float = 0.0
    vibration_rms: float = 0.0  # spindle vibration seen by the sensor: RMS of its force vector (N)
    vibration_hz: float = 483.0  # at the spindle's rotation frequency (Hz); its phase wanders

    def __post_init__(self) -> None:
        if self.rate_hz < 1000.0:
            raise RonafValueError(f"F/T rate must be >= 1 kHz, got {self.rate_hz}")
        if self.force_range <= 0 or self.torque_range <= 0 or self.counts < 1:
            raise RonafValueError("F/T ranges and counts must be positive")
        if not (self.vibration_rms >= 0 and self.vibration_hz > 0):
            raise RonafValueError("F/T vibration_rms must be >= 0 N and vibration_hz > 0")

    @property
    def force_resolution(self) -> float:
        return self.force_range / self.counts

    @property
    def torque_resolution(self) -> float:
        return self.torque_range / self.counts


@dataclass(frozen=True)
class FTSample:
    """Wrench [fx, fy, fz, tx, ty, tz] in the sensor frame S (N, N m) at time t (s)."""

    counter: int
    t: float
    wrench_S: np.ndarray
    overrange: bool


class SimFTSensor:
    """Stepped 6-axis force/torque sensor; ``sample(t, wrench_true_S)`` gives one reading."""

    def __init__(self, config: FTConfig = FTConfig(), seed: int | np.random.Generator = 0) -> None:
        self.config = config
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.counter = 0
        self._t_last: float | None = None
        self.bias = np.concatenate([np.full(3, config.initial_bias), np.zeros(3)])
        self._noise_sd = np.array([config.force_noise] * 3 + [config.torque_noise] * 3)
        self._range = np.array([config.force_range] * 3 + [config.torque_range] * 3)
        self._res = np.array([config.force_resolution] * 3 + [config.torque_resolution] * 3)
        self._extra = np.zeros(6)
        if config.vibration_rms > 0:  # its own stream: without vibration the other draws stay as they were
            self._vib_rng = np.random.default_rng(self.rng.integers(2**32))
            self._vib_phase = self._vib_rng.uniform(0.0, 2 * np.pi, 3)
            self._vib_dir = self._vib_rng.normal(size=3)
            self._vib_dir *= config.vibration_rms * math.sqrt(2.0) / np.linalg.norm(self._vib_dir)  # a sine's peak
            self._vib_t = 0.0

    def _vibration(self, t: float) -> np.ndarray:
        """The spindle's vibration force at time t (N, sensor frame) as a 6-vector (no torque): a sine
        at vibration_hz whose phase wanders (0.5 rad/sqrt(s)), along a fixed elliptical pattern."""
        if self.config.vibration_rms <= 0:
            return self._extra
        dt = max(t - self._vib_t, 0.0)
        self._vib_t = t
        self._vib_phase += 0.5 * math.sqrt(dt) * self._vib_rng.standard_normal(3)
        w = 2 * np.pi * self.config.vibration_hz * t
        self._extra[:3] = self._vib_dir * np.sin(w + self._vib_phase)
        return self._extra

    @property
    def period(self) -> float:
        return 1.0 / self.config.rate_hz

    def sample(self, t: float, wrench_true_S: np.ndarray, skipped: int = 0) -> FTSample:
        """One reading at time t (s) of the true wrench in S; ``skipped`` samples before it were
        not produced (their counters are used up; the bias walks over the time since the last one)."""
        w = np.asarray(wrench_true_S, dtype=float)
        if w.shape != (6,):
            raise RonafValueError(f"wrench must have 6 components, got {w.shape}")
        m, over = ft_reading(w, self.bias, self.rng.standard_normal(9), self._walk(t), self._noise_sd, self._range, self._res,
                             self._vibration(t))
        return self._sample(t, m, over, skipped)

    def sample_force(self, t: float, F_W: np.ndarray, X_WS: np.ndarray, p_WT: np.ndarray, skipped: int = 0) -> FTSample:
        """``sample`` of the wrench a pure force F_W (N, in W) applied at p_WT (m) exerts on the
        sensor at X_WS (``wrench_at_sensor``), in one compiled call."""
        m, over = ft_reading_of_force(F_W, X_WS, p_WT, self.bias, self.rng.standard_normal(9), self._walk(t),
                                      self._noise_sd, self._range, self._res, self._vibration(t))
        return self._sample(t, m, over, skipped)

    def _walk(self, t: float) -> float:
        """The bias walk's scale (N per unit normal draw) since the last reading; one draw per
        reading: bias walk (3), noise (6)."""
        walk = self.config.bias_walk * math.sqrt(t - self._t_last) if self._t_last is not None and t > self._t_last else 0.0
        self._t_last = t
        return walk

    def _sample(self, t: float, m: np.ndarray, over: bool, skipped: int) -> FTSample:
        self.counter += 1 + skipped
        return FTSample(self.counter, t, m, bool(over))


def wrench_at_sensor(F_W: np.ndarray, X_WS: np.ndarray, p_WT: np.ndarray) -> np.ndarray:
    """Wrench in the sensor frame S (N, N m, torque about S's origin) of a pure force F_W (N)
    applied at the point p_WT (m). Compiled: ``sim.sensors.wrench_in_S``."""
    return wrench_in_S(np.asarray(F_W, dtype=float), np.asarray(X_WS, dtype=float), np.asarray(p_WT, dtype=float))



def pivot_motion(tip_M: np.ndarray, pivot_O: np.ndarray, n: int, cone_deg: float, rng: np.random.Generator,
                 axis_O: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """True marker poses X_OM (n, 4, 4) of a tool pivoting about its tip: orientations drawn within
    a cone of half-angle ``cone_deg`` about ``axis_O`` (the marker's z), with a random twist, and the
    marker placed so that X_OM @ tip_M = pivot_O (m)."""
    axis_O = np.asarray(axis_O, float) / np.linalg.norm(axis_O)
    a = rng.uniform(0, 1, n) ** 0.5 * np.radians(cone_deg)
    b = rng.uniform(0, 2 * np.pi, n)
    tw = rng.uniform(-0.5, 0.5, n)
    # base rotation taking z to axis_O
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, axis_O)
    R0 = rotvec_to_R(v / max(np.linalg.norm(v), 1e-15) * np.arccos(np.clip(z @ axis_O, -1, 1))) if np.linalg.norm(v) > 1e-12 else np.eye(3)
    X = np.empty((n, 4, 4))
    for i in range(n):
        tilt = rotvec_to_R(a[i] * np.array([np.cos(b[i]), np.sin(b[i]), 0.0]))
        R = R0 @ tilt @ rotvec_to_R(np.array([0.0, 0.0, tw[i]]))
        X[i] = make_pose(R, pivot_O - R @ tip_M)
    return X


# ---------------------------------------------------------------- compiled
@njit(cache=True)
def wrench_in_S(F_W: np.ndarray, X_WS: np.ndarray, p_WT: np.ndarray) -> np.ndarray:
    """Wrench (6,) in the sensor frame S (N, N m; torque about S's origin) of a pure force F_W (N, in
    W) applied at the point p_WT (m)."""
    f, r = np.zeros(3), np.zeros(3)
    for i in range(3):  # R^T F, R^T (p - o) with R = X_WS[:3, :3], o = X_WS[:3, 3]
        for k in range(3):
            f[i] += X_WS[k, i] * F_W[k]
            r[i] += X_WS[k, i] * (p_WT[k] - X_WS[k, 3])
    w = np.empty(6)
    w[0], w[1], w[2] = f[0], f[1], f[2]
    w[3] = r[1] * f[2] - r[2] * f[1]
    w[4] = r[2] * f[0] - r[0] * f[2]
    w[5] = r[0] * f[1] - r[1] * f[0]
    return w


@njit(cache=True)
def ft_reading(w: np.ndarray, bias: np.ndarray, z: np.ndarray, walk: float, noise_sd: np.ndarray, rng: np.ndarray,
               res: np.ndarray, extra: np.ndarray):
    """One F/T reading of the true wrench w (6,): plus the bias (its force part walked in place by
    ``walk`` times z[:3], N), the vibration ``extra`` (6,) and the noise noise_sd times z[3:9],
    clipped to +-rng and quantised to res. Returns (reading (6,), over range)."""
    for i in range(3):
        bias[i] += walk * z[i]
    out = np.empty(6)
    over = False
    for i in range(6):
        m = w[i] + bias[i] + extra[i] + noise_sd[i] * z[3 + i]
        if abs(m) > rng[i]:
            over = True
            m = rng[i] if m > 0 else -rng[i]
        out[i] = np.round(m / res[i]) * res[i]
    return out, over


@njit(cache=True)
def ft_reading_of_force(F_W: np.ndarray, X_WS: np.ndarray, p_WT: np.ndarray, bias: np.ndarray, z: np.ndarray,
                        walk: float, noise_sd: np.ndarray, rng: np.ndarray, res: np.ndarray, extra: np.ndarray):
    """``ft_reading`` of the wrench a pure force F_W at p_WT exerts on the sensor (one call)."""
    return ft_reading(wrench_in_S(F_W, X_WS, p_WT), bias, z, walk, noise_sd, rng, res, extra)


@njit(cache=True)
def noisy_pose(X: np.ndarray, dp: np.ndarray, dw: np.ndarray) -> np.ndarray:
    """X (4x4) with its position moved by dp (m) and its rotation turned by the rotation vector dw
    (rad, applied on the left: R = Rot(dw) R_X)."""
    th = np.sqrt(dw[0] * dw[0] + dw[1] * dw[1] + dw[2] * dw[2])
    D = np.eye(3)
    if th >= 1e-15:
        k = dw / th
        K = np.zeros((3, 3))
        K[0, 1], K[0, 2], K[1, 0], K[1, 2], K[2, 0], K[2, 1] = -k[2], k[1], k[2], -k[0], -k[1], k[0]
        D = D + np.sin(th) * K + (1.0 - np.cos(th)) * (K @ K)
    out = np.eye(4)
    for i in range(3):
        for j in range(3):
            out[i, j] = D[i, 0] * X[0, j] + D[i, 1] * X[1, j] + D[i, 2] * X[2, j]
        out[i, 3] = X[i, 3] + dp[i]
    return out



@warms_up
def _warm_up() -> None:
    X, e3 = np.eye(4), np.array([0.0, 0.0, 1.0])
    ft_reading(np.zeros(6), np.zeros(6), np.zeros(9), 0.0, np.ones(6), np.ones(6), np.ones(6), np.zeros(6))
    ft_reading_of_force(e3, X, X[:3, 3], np.zeros(6), np.zeros(9), 0.0, np.ones(6), np.ones(6), np.ones(6), np.zeros(6))
    for p in (e3, X[:3, 3]):  # wrench_at_sensor: contiguous or a pose's column
        wrench_in_S(e3, X, p)
    noisy_pose(X, e3, e3)
