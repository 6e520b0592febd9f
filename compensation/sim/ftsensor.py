"""The simulated 6-axis force/torque sensor (a JR3 90M31A by default), compiled: the wrench in the
sensor frame S through the sensor's internal low-pass (a second-order Butterworth, as the JR3's
selectable filters; none by default), with its bias, the bias's random walk and its thermal drift
as the spindle warms up, the spindle's vibration (through the same filter), white noise, range
clipping with an over-range flag, quantisation and a sample counter.

Its randomness comes in as drawn numbers (``ft_sample``'s z and zv), so the same seed gives the same
run however the samples are taken: one at a time (``SimFTSensor``) or a block of cycles at a time
(the simulated cell)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ronaf.models.errors import RonafValueError
from ronaf.models.jit import njit, warms_up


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
    filter_hz: float = 0.0  # the internal low-pass's cut-off (Hz; 0: none, the vibration aliases)
    thermal_drift: float = 0.0  # the tare's drift as the spindle warms up, |F| it saturates at (N)
    thermal_tau: float = 600.0  # its time constant (s)

    def __post_init__(self) -> None:
        if self.rate_hz < 1000.0:
            raise RonafValueError(f"F/T rate must be >= 1 kHz, got {self.rate_hz}")
        if self.force_range <= 0 or self.torque_range <= 0 or self.counts < 1:
            raise RonafValueError("F/T ranges and counts must be positive")
        if not (self.vibration_rms >= 0 and self.vibration_hz > 0):
            raise RonafValueError("F/T vibration_rms must be >= 0 N and vibration_hz > 0")
        if not 0 <= self.filter_hz < 0.45 * self.rate_hz:
            raise RonafValueError(f"F/T filter_hz must be 0 (none) or below {0.45 * self.rate_hz:g} Hz (0.45 of its rate), "
                                  f"got {self.filter_hz}")
        if not (self.thermal_drift >= 0 and self.thermal_tau > 0):
            raise RonafValueError("F/T thermal_drift must be >= 0 N and thermal_tau > 0 s")

    @property
    def force_resolution(self) -> float:
        return self.force_range / self.counts

    @property
    def torque_resolution(self) -> float:
        return self.torque_range / self.counts


FT_DTYPE = np.dtype([
    # settings: noise (6), range (6), resolution (6), bias walk (N/sqrt(s)), the vibration's peak
    # vector (3, N) and frequency (Hz)
    ("noise_sd", "f8", (6,)), ("range", "f8", (6,)), ("res", "f8", (6,)), ("bias_walk", "f8"),
    ("vib_on", "u1"), ("vib_dir", "f8", (3,)), ("vib_hz", "f8"),
    # the low-pass (a biquad b, a at the sample rate; the vibration's gain and phase lag through the
    # analogue filter), the thermal drift at saturation (6, N) and its time constant (s)
    ("filt_on", "u1"), ("fb", "f8", (3,)), ("fa", "f8", (2,)), ("vib_gain", "f8"), ("vib_lag", "f8"),
    ("th_amp", "f8", (6,)), ("th_tau", "f8"),
    # state: the sample counter, the last sample's time, the bias (6), the vibration's phase (3), the
    # filter's state (6 x 2)
    ("counter", "i8"), ("t_last", "f8"), ("has_last", "u1"), ("bias", "f8", (6,)), ("vib_phase", "f8", (3,)),
    ("vib_t", "f8"), ("fz", "f8", (6, 2)), ("filt_ready", "u1"),
], align=True)


def butterworth2(fc: float, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """A second-order Butterworth low-pass of cut-off fc (Hz) at the sample rate fs (Hz), bilinear
    with the cut-off prewarped: (b (3,), a (2,): a1, a2 of 1 + a1 z^-1 + a2 z^-2)."""
    k = math.tan(math.pi * fc / fs)
    n = 1.0 / (1.0 + math.sqrt(2.0) * k + k * k)
    b0 = k * k * n
    return np.array([b0, 2.0 * b0, b0]), np.array([2.0 * (k * k - 1.0) * n, (1.0 - math.sqrt(2.0) * k + k * k) * n])


def butterworth2_response(fc: float, f: float) -> tuple[float, float]:
    """The analogue second-order Butterworth's gain and phase lag (rad) at f (Hz)."""
    x = f / fc
    return 1.0 / math.sqrt(1.0 + x**4), math.atan2(math.sqrt(2.0) * x, 1.0 - x * x)


def ft_record(config: FTConfig, rng: np.random.Generator) -> tuple[np.ndarray, np.random.Generator | None]:
    """A sensor (one-element record array, ``FT_DTYPE``) and the generator of its vibration's phase
    walk (None without vibration), its fixed draws taken from ``rng``."""
    c = config
    r = np.zeros(1, FT_DTYPE)
    r["noise_sd"] = [c.force_noise] * 3 + [c.torque_noise] * 3
    r["range"] = [c.force_range] * 3 + [c.torque_range] * 3
    r["res"] = [c.force_resolution] * 3 + [c.torque_resolution] * 3
    r["bias_walk"], r["vib_hz"] = c.bias_walk, c.vibration_hz
    r["bias"] = np.concatenate([np.full(3, c.initial_bias), np.zeros(3)])
    r["th_tau"] = c.thermal_tau
    if c.filter_hz > 0:
        r["filt_on"] = True
        r["fb"], r["fa"] = butterworth2(c.filter_hz, c.rate_hz)
        r["vib_gain"], r["vib_lag"] = butterworth2_response(c.filter_hz, c.vibration_hz)
    vib = None
    if c.vibration_rms > 0:  # its own stream: without vibration the other draws stay as they were
        vib = np.random.default_rng(rng.integers(2**32))
        r["vib_on"], r["vib_phase"] = True, vib.uniform(0.0, 2 * np.pi, 3)
        d = vib.normal(size=3)
        r["vib_dir"] = d * (c.vibration_rms * math.sqrt(2.0) / np.linalg.norm(d))  # a sine's peak
    if c.thermal_drift > 0:  # a direction of its own, mostly along the sensor's axis
        d = np.random.default_rng(rng.integers(2**32)).normal(size=3) * np.array([0.4, 0.4, 1.0])
        r["th_amp"] = np.concatenate([d * (c.thermal_drift / np.linalg.norm(d)), np.zeros(3)])
    return r, vib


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
def ft_sample(s, t: float, w: np.ndarray, z: np.ndarray, zv: np.ndarray):
    """One reading at time t (s) of the true wrench w (6,; N, N m in S): the bias walked by
    bias_walk sqrt(time since the last reading) z[:3], the vibration (its phase walked by
    0.5 rad/sqrt(s) zv), the noise noise_sd z[3:9], clipped to the range and quantised.
    Returns (reading (6,), over range); the counter counts it."""
    walk = s.bias_walk * math.sqrt(t - s.t_last) if s.has_last and t > s.t_last else 0.0
    s.t_last, s.has_last = t, True
    for i in range(3):
        s.bias[i] += walk * z[i]
    extra = np.zeros(6)
    if s.vib_on:
        dt = max(t - s.vib_t, 0.0)
        s.vib_t = t
        ph = 2.0 * np.pi * s.vib_hz * t
        gain = 1.0
        if s.filt_on:  # through the filter: its gain and phase lag at the vibration's frequency
            ph -= s.vib_lag
            gain = s.vib_gain
        for i in range(3):
            s.vib_phase[i] += 0.5 * math.sqrt(dt) * zv[i]
            extra[i] = gain * s.vib_dir[i] * math.sin(ph + s.vib_phase[i])
    wf = w.copy()
    if s.filt_on:  # transposed direct form II, started at rest at the first sample's wrench
        if not s.filt_ready:
            for i in range(6):
                s.fz[i, 0] = w[i] * (1.0 - s.fb[0])
                s.fz[i, 1] = w[i] * (s.fb[2] - s.fa[1])
            s.filt_ready = True
        for i in range(6):
            y = s.fb[0] * w[i] + s.fz[i, 0]
            s.fz[i, 0] = s.fb[1] * w[i] - s.fa[0] * y + s.fz[i, 1]
            s.fz[i, 1] = s.fb[2] * w[i] - s.fa[1] * y
            wf[i] = y
    g = 1.0 - math.exp(-t / s.th_tau) if s.th_tau > 0.0 else 0.0
    out = np.empty(6)
    over = False
    for i in range(6):
        m = wf[i] + s.bias[i] + g * s.th_amp[i] + extra[i] + s.noise_sd[i] * z[3 + i]
        if abs(m) > s.range[i]:
            over = True
            m = s.range[i] if m > 0 else -s.range[i]
        out[i] = np.round(m / s.res[i]) * s.res[i]
    s.counter += 1
    return out, over


@dataclass(frozen=True)
class FTSample:
    """Wrench [fx, fy, fz, tx, ty, tz] in the sensor frame S (N, N m) at time t (s)."""

    counter: int
    t: float
    wrench_S: np.ndarray
    overrange: bool


class SimFTSensor:
    """The sensor on its own (the simulated cell samples the same record in compiled code):
    ``sample(t, wrench_true_S)`` gives one reading."""

    def __init__(self, config: FTConfig = FTConfig(), seed: int | np.random.Generator = 0) -> None:
        self.config = config
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.record, self.vib_rng = ft_record(config, self.rng)

    def sample(self, t: float, wrench_true_S: np.ndarray) -> FTSample:
        """One reading at time t (s) of the true wrench in S."""
        w = np.asarray(wrench_true_S, dtype=float)
        if w.shape != (6,):
            raise RonafValueError(f"wrench must have 6 components, got {w.shape}")
        zv = self.vib_rng.standard_normal(3) if self.vib_rng is not None else np.zeros(3)
        m, over = ft_sample(self.record[0], float(t), w, self.rng.standard_normal(9), zv)
        return FTSample(int(self.record[0]["counter"]), float(t), m, bool(over))


def wrench_at_sensor(F_W: np.ndarray, X_WS: np.ndarray, p_WT: np.ndarray) -> np.ndarray:
    """Wrench in the sensor frame S (N, N m, torque about S's origin) of a pure force F_W (N)
    applied at the point p_WT (m) (``wrench_in_S``)."""
    return wrench_in_S(np.asarray(F_W, dtype=float), np.asarray(X_WS, dtype=float), np.asarray(p_WT, dtype=float))


@warms_up
def _warm_up() -> None:
    SimFTSensor(FTConfig(vibration_rms=1.0)).sample(0.001, np.zeros(6))
    SimFTSensor(FTConfig(vibration_rms=1.0, filter_hz=125.0, thermal_drift=0.3)).sample(0.001, np.zeros(6))
    wrench_at_sensor(np.zeros(3), np.eye(4), np.zeros(3))
