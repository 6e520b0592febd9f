"""The simulated optical tracker (NDI-like), compiled: poses of rigid bodies in the tracker frame O at
a fixed frame rate, delivered after a latency that jitters, stamped with a time that is off by the
tracker's own jitter, with noise, a smooth absolute error field over the volume, an error that
follows each marker's angle to the cameras, dropouts, line-of-sight occlusions and a frame counter.

Bodies have slots (0, 1, ...: the simulated cell's tool, patient and base); each frame due draws
from the numbers it is handed (per slot eight standard normals: a dropout and an occlusion draw,
taken as uniforms through the normal's distribution function, three position and three rotation
normals), all from one generator in one call, so the same seed gives the same run however many
cycles are drawn and stepped at once. The jitter's draws come from a generator of the record's own
(``sim.noise``): a tracker without jitter draws the same numbers as before."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ronaf.compensation.sim.noise import normal, seed_state
from ronaf.models.errors import RonafValueError
from ronaf.models.jit import njit, warms_up

MAX_BODIES = 4
MAX_PENDING = 32  # frames in flight (captured, not yet delivered)
DRAWS = 8  # normals per body and frame: dropout, occlusion (as uniforms through the normal's CDF), 3 position, 3 rotation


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
    jitter: float = 0.0  # SD of the delivery's delay beyond the latency and of the stamp's error (s)
    orientation_error: float = 0.0  # error of a marker turned 45 degrees from the line of sight (m)

    def __post_init__(self) -> None:
        if not 1.0 <= self.rate_hz <= 1000.0:
            raise RonafValueError(f"tracker rate must be 1..1000 Hz, got {self.rate_hz}")
        for k in ("latency", "noise_rms", "rot_noise_rms", "absolute_error", "jitter", "orientation_error"):
            if getattr(self, k) < 0 or not np.isfinite(getattr(self, k)):
                raise RonafValueError(f"tracker {k} must be finite and >= 0")
        if not 0 <= self.dropout < 1:
            raise RonafValueError(f"tracker dropout probability must be in [0, 1), got {self.dropout}")
        if not (self.occlusion_rate >= 0 and self.occlusion_s >= 0):
            raise RonafValueError("tracker occlusion_rate and occlusion_s must be >= 0")


TRACKER_DTYPE = np.dtype([
    # settings
    ("period", "f8"), ("latency", "f8"), ("noise_sd", "f8"), ("rot_sd", "f8"), ("field_amp", "f8"),
    ("field_k", "f8", (3, 3)), ("field_phase", "f8", (3,)), ("dropout", "f8"), ("occ_p", "f8"), ("occ_s", "f8"),
    ("occluded", "u1", (MAX_BODIES,)), ("jitter", "f8"), ("orient_amp", "f8"),
    # state: the next frame's number and capture time, when each body's occlusion ends, the frames in
    # flight (their stamps and when each reaches the host), the jitter's generator
    ("frame", "i8"), ("next_t", "f8"), ("hidden_until", "f8", (MAX_BODIES,)), ("n_pending", "i8"),
    ("p_frame", "i8", (MAX_PENDING,)), ("p_t", "f8", (MAX_PENDING,)), ("p_due", "f8", (MAX_PENDING,)),
    ("p_body", "i8", (MAX_PENDING,)), ("p_visible", "u1", (MAX_PENDING,)), ("p_X", "f8", (MAX_PENDING, 4, 4)),
    ("rng", "u8", (1,)),
], align=True)


def tracker_record(config: TrackerConfig, rng: np.random.Generator, occluded: tuple[bool, ...] = ()) -> np.ndarray:
    """A tracker (one-element record array, ``TRACKER_DTYPE``), its error field drawn from ``rng``;
    ``occluded`` per body slot: whether a hand or the drape can hide it."""
    c = config
    r = np.zeros(1, TRACKER_DTYPE)
    r["period"], r["latency"] = 1.0 / c.rate_hz, c.latency
    r["noise_sd"], r["rot_sd"] = c.noise_rms / math.sqrt(3.0), c.rot_noise_rms / math.sqrt(3.0)
    field_rng = np.random.default_rng(rng.integers(2**32))
    k = field_rng.normal(size=(3, 3))
    r["field_k"] = k * (2 * np.pi / c.field_wavelength) / np.linalg.norm(k, axis=1, keepdims=True)
    r["field_phase"] = field_rng.uniform(0, 2 * np.pi, 3)
    r["field_amp"] = c.absolute_error / math.sqrt(1.5)  # three sines of RMS 1/sqrt(2) each: RMS sqrt(3/2)
    r["dropout"], r["occ_p"], r["occ_s"] = c.dropout, c.occlusion_rate / c.rate_hz, c.occlusion_s
    r["occluded"][0, :len(occluded)] = occluded
    r["hidden_until"] = -1.0
    r["jitter"], r["orient_amp"] = c.jitter, c.orientation_error
    if c.jitter > 0:
        r["rng"] = seed_state(int(field_rng.integers(2**63)))
    return r


def frames_per_cycle(config: TrackerConfig, dt: float) -> int:
    """The most frames a tracker at its rate can capture within one period dt."""
    return int(math.ceil(dt * config.rate_hz + 1e-9)) + 1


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


@njit(cache=True)
def field_error(s, p_O: np.ndarray) -> np.ndarray:
    """The fixed absolute position error (m) at a point of the tracker volume."""
    e = np.zeros(3)
    if s.field_amp > 0.0:
        for i in range(3):
            e[i] = s.field_amp * math.sin(s.field_k[i, 0] * p_O[0] + s.field_k[i, 1] * p_O[1] + s.field_k[i, 2] * p_O[2]
                                          + s.field_phase[i])
    return e


@njit(cache=True)
def orientation_error(s, X: np.ndarray) -> np.ndarray:
    """The error (m) of a marker at the pose X (4x4, O) that follows its angle to the cameras (at the
    origin of O): along the part of its normal (z of X) across the line of sight, ``orient_amp`` at
    45 degrees (the fiducials' images foreshortened and their centroids biased toward the tilt)."""
    e = np.zeros(3)
    if s.orient_amp > 0.0:
        d = math.sqrt(X[0, 3] ** 2 + X[1, 3] ** 2 + X[2, 3] ** 2)
        if d > 1e-9:
            v = -X[:3, 3] / d
            nv = X[0, 2] * v[0] + X[1, 2] * v[1] + X[2, 2] * v[2]
            for i in range(3):
                e[i] = s.orient_amp * math.sqrt(2.0) * (X[i, 2] - nv * v[i])
    return e


@njit(cache=True)
def measure_pose(s, X: np.ndarray, d: np.ndarray) -> np.ndarray:
    """One noisy measurement of the true pose X (4x4) from its draws d (DRAWS: position normals at
    2:5, rotation normals at 5:8): the noise, the volume's absolute error at the body and the error
    of its angle to the cameras."""
    dp = s.noise_sd * d[2:5] + field_error(s, X[:3, 3].copy()) + orientation_error(s, X)
    return noisy_pose(X, dp, s.rot_sd * d[5:8])


@njit(cache=True)
def due(s, t: float) -> bool:
    """Whether ``tracker_step`` at t captures a frame (only then are the true poses needed)."""
    return t + 1e-12 >= s.next_t


@njit(cache=True)
def _uniform(z: float) -> float:
    """A standard normal draw as a uniform one on (0, 1): its distribution function."""
    return 0.5 * math.erfc(-z / math.sqrt(2.0))


@njit(cache=True)
def tracker_step(s, t: float, poses: np.ndarray, n_bodies: int, draws: np.ndarray, out_frame: np.ndarray,
                 out_t: np.ndarray, out_body: np.ndarray, out_visible: np.ndarray, out_X: np.ndarray) -> int:
    """Capture the frames due by t (s) of the bodies' true poses X_OB (poses[b], 4x4, m; read only
    when a frame is due), drawing from ``draws`` (frames x bodies x DRAWS); deliver into the out_*
    arrays the frames whose latency has passed by t, in capture order. Returns how many."""
    f = 0
    while t + 1e-12 >= s.next_t:
        stamp, arrive = s.next_t, s.next_t + s.latency
        if s.jitter > 0.0:  # the frame reaches the host late by a jitter, and its stamp is off by another
            arrive += s.jitter * abs(normal(s.rng))
            stamp = max(stamp + s.jitter * normal(s.rng), 0.0)  # a clock that never reads before its start
        for b in range(n_bodies):
            d = draws[f, b]
            visible = _uniform(d[0]) >= s.dropout
            if s.occluded[b] and s.occ_p > 0.0:
                if s.next_t < s.hidden_until[b]:
                    visible = False
                elif _uniform(d[1]) < s.occ_p:
                    s.hidden_until[b] = s.next_t + s.occ_s
                    visible = False
            n = s.n_pending
            if n < MAX_PENDING:
                s.p_frame[n], s.p_t[n], s.p_due[n], s.p_body[n], s.p_visible[n] = s.frame, stamp, arrive, b, visible
                if visible:
                    s.p_X[n] = measure_pose(s, poses[b], d)
                s.n_pending = n + 1
        s.frame += 1
        s.next_t += s.period
        f = min(f + 1, draws.shape[0] - 1)
    m, keep = 0, 0
    for i in range(s.n_pending):
        if s.p_due[i] <= t + 1e-12 and m < out_frame.shape[0]:
            out_frame[m], out_t[m], out_body[m], out_visible[m] = s.p_frame[i], s.p_t[i], s.p_body[i], s.p_visible[i]
            out_X[m] = s.p_X[i]
            m += 1
        else:
            s.p_frame[keep], s.p_t[keep], s.p_body[keep], s.p_visible[keep] = s.p_frame[i], s.p_t[i], s.p_body[i], s.p_visible[i]
            s.p_due[keep] = s.p_due[i]
            s.p_X[keep] = s.p_X[i]
            keep += 1
    s.n_pending = keep
    return m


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
    """The tracker on its own (the simulated cell steps the same record in compiled code): call
    ``step(t, poses_O)`` with the true poses X_OB at time t; the bodies get their slots in the order
    they are first seen."""

    def __init__(self, config: TrackerConfig = TrackerConfig(), seed: int | np.random.Generator = 0,
                 bodies: tuple[str, ...] = ()) -> None:
        self.config = config
        self.rng = seed if isinstance(seed, np.random.Generator) else np.random.default_rng(seed)
        self.bodies = list(bodies)
        self.record = tracker_record(config, self.rng)
        self._occluded_slots()
        self._out = (np.zeros(MAX_PENDING, np.int64), np.zeros(MAX_PENDING), np.zeros(MAX_PENDING, np.int64),
                     np.zeros(MAX_PENDING, np.bool_), np.zeros((MAX_PENDING, 4, 4)))

    def _occluded_slots(self) -> None:
        for i, b in enumerate(self.bodies):
            self.record[0]["occluded"][i] = b in self.config.occluded_bodies

    @property
    def period(self) -> float:
        return 1.0 / self.config.rate_hz

    def field_error(self, p_O: np.ndarray) -> np.ndarray:
        """The fixed absolute position error (m) at a point of the tracker volume (3-D RMS as set)."""
        return field_error(self.record[0], np.asarray(p_O, float))

    def measure(self, X_OB: np.ndarray) -> np.ndarray:
        """One noisy measurement of a true pose (4x4, m)."""
        return measure_pose(self.record[0], np.asarray(X_OB, float), draw_tracker(self.rng, 1, 1)[0, 0])

    def due(self, t: float) -> bool:
        """True when ``step(t, ...)`` will capture a frame."""
        return bool(due(self.record[0], t))

    def step(self, t: float, poses_O: dict[str, np.ndarray]) -> list[TrackerFrame]:
        """Capture the frames due by t (s); return those that became available by t."""
        for b in poses_O:
            if b not in self.bodies:
                if len(self.bodies) == MAX_BODIES:
                    raise RonafValueError(f"the simulated tracker follows at most {MAX_BODIES} bodies")
                self.bodies.append(b)
                self._occluded_slots()
        n = len(self.bodies)
        poses = np.zeros((MAX_BODIES, 4, 4))
        for i, b in enumerate(self.bodies):
            if b in poses_O:
                poses[i] = poses_O[b]
        frames = int(math.ceil((t - self.record[0]["next_t"]) / self.period + 1e-9)) + 1 if self.due(t) else 1
        draws = draw_tracker(self.rng, max(frames, 1), MAX_BODIES)
        fr, tc, body, vis, X = self._out
        m = tracker_step(self.record[0], float(t), poses, n, draws, fr, tc, body, vis, X)
        lat = self.config.latency
        return [TrackerFrame(int(fr[i]), float(tc[i]), float(tc[i]) + lat, self.bodies[int(body[i])],
                             X[i].copy() if vis[i] else None) for i in range(m)]


def draw_tracker(rng: np.random.Generator, frames: int, bodies: int) -> np.ndarray:
    """The numbers ``tracker_step`` draws from, for up to ``frames`` frames of ``bodies`` bodies:
    DRAWS standard normals per body (one call: the sequence is the same however it is cut)."""
    return rng.standard_normal((frames, bodies, DRAWS))


@warms_up
def _warm_up() -> None:
    for cfg in (TrackerConfig(absolute_error=1e-4), TrackerConfig(jitter=1e-3, orientation_error=5e-5)):
        SimTracker(cfg).step(0.02, {"tool": np.eye(4)})
