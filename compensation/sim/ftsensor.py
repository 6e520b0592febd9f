"""The simulated 6-axis force/torque sensor (a JR3 90M31A by default), compiled: the wrench in the
sensor frame S with its bias and the bias's random walk, the spindle's vibration, white noise, range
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


FT_DTYPE = np.dtype([
    # settings: noise (6), range (6), resolution (6), bias walk (N/sqrt(s)), the vibration's peak
    # vector (3, N) and frequency (Hz)
    ("noise_sd", "f8", (6,)), ("range", "f8", (6,)), ("res", "f8", (6,)), ("bias_walk", "f8"),
    ("vib_on", "u1"), ("vib_dir", "f8", (3,)), ("vib_hz", "f8"),
    # state: the sample counter, the last sample's time, the bias (6), the vibration's phase (3)
    ("counter", "i8"), ("t_last", "f8"), ("has_last", "u1"), ("bias", "f8", (6,)), ("vib_phase", "f8", (3,)),
    ("vib_t", "f8"),
], align=True)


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
    vib = None
    if c.vibration_rms > 0:  # its own stream: without vibration the other draws stay as they were
        vib = np.random.default_rng(rng.integers(2**32))
        r["vib_on"], r["vib_phase"] = True, vib.uniform(0.0, 2 * np.pi, 3)
        d = vib.normal(size=3)
        r["vib_dir"] = d * (c.vibration_rms * math.sqrt(2.0) / np.linalg.norm(d))  # a sine's peak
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
        for i in range(3):
            s.vib_phase[i] += 0.5 * math.sqrt(dt) * zv[i]
            extra[i] = s.vib_dir[i] * math.sin(ph + s.vib_phase[i])
    out = np.empty(6)
    over = False
    for i in range(6):
        m = w[i] + s.bias[i] + extra[i] + s.noise_sd[i] * z[3 + i]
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
    wrench_at_sensor(np.zeros(3), np.eye(4), np.zeros(3))
