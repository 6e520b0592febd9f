"""Breakthrough protection: notice the burr leaving bone for the soft tissue under it, and keep the
rest of the plan out of that place.

The detector watches the material index, the measured over the predicted force (both through the
corrector's force filter, the prediction at the current feed), while the plan predicts a real cut.
Bone the plan expected gives ~1 (the outer table and the diploe differ, but slowly and over whole
layers); soft tissue gives almost nothing, so a burr breaking through sees the index fall by a
large fraction within a few periods while the prediction stands. A one-sided CUSUM on the relative
drop against a slowly following baseline,

    g <- max(0, g + (1 - index / baseline) - drift),   alarm when g > threshold,

accumulates that drop and fires after threshold / (drop - drift) periods: a drop to half the
baseline (drift 0.3, threshold 0.5) in 3 periods, 12 ms at 4 ms, on top of the force filter's
10 ms; a drop within the drift (the density's slow variation, the noise) never. It runs only in a
steady cut: the prediction above ``min_force`` for ``settle_s`` without a break (a burr entering the
stock builds its force over ~0.1 s on a compliant arm, which would read as a drop) and over the
plan's next ``ahead_s`` (a burr that leads the plan along the feed leaves the stock at a cut's end
before the plan says so), deeper than ``min_depth`` (a shallow cut's engagement is what the axial
force's lift of the burr makes it, not what the plan expects), and not where the plan has been
lifted out of a region already excluded. The baseline follows the index with
``baseline_s`` only while g is zero, so the drop does not drag it down.

A cut that starts in soft tissue has no bone baseline to drop from (the settle period takes the
soft level for it); an index below ``soft_index`` for ``soft_cycles`` periods fires too. That level
lies under the diploe's (0.4-0.65 of the cortex's force on the simulated worlds, the planner
knowing cortex only): the force tells bone that is mostly soft from bone that is softer, not how
deep the burr's edge is in soft tissue.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ronaf.models.errors import RonafValueError
from ronaf.models.jit import njit, warms_up


@dataclass(frozen=True)
class BreakthroughConfig:
    """[breakthrough]: the detector (``enabled``; ``min_force`` N, also over the plan's next
    ``ahead_s`` s, and the plan's burr bottom ``min_depth`` (m) below the bone surface or deeper;
    ``settle_s``, ``baseline_s`` s;
    ``drift`` and ``threshold`` of the CUSUM, per period; ``soft_index``: an index below it for
    ``soft_cycles`` periods fires as well, whatever the baseline) and the region it excludes: cells within
    ``exclude_radius`` (m) of where it fired, which the rest of the plan does not cut deeper than
    ``clearance`` (m) above the burr's bottom there; the plan is lifted over it at most
    ``lift_speed`` (m/s) along the tool axis. ``map_period`` (s): how often the map's new cells
    are published."""

    enabled: bool = False  # off unless asked for: see docs/NAVIGATION.md, "What limits it"
    min_force: float = 5.0
    ahead_s: float = 0.1
    min_depth: float = 0.5e-3
    settle_s: float = 0.15
    baseline_s: float = 0.3
    drift: float = 0.3
    threshold: float = 0.5
    soft_index: float = 0.3
    soft_cycles: int = 3
    exclude_radius: float = 2.0e-3
    clearance: float = 0.3e-3
    lift_speed: float = 2.0e-3
    map_period: float = 0.1

    def __post_init__(self) -> None:
        if not (isinstance(self.soft_cycles, int) and self.soft_cycles >= 1):
            raise RonafValueError(f"[breakthrough] soft_cycles must be an integer >= 1, got {self.soft_cycles!r}")
        for k, f in self.__dataclass_fields__.items():
            v = getattr(self, k)
            if f.type != "float":
                continue
            positive = k in ("min_force", "baseline_s", "threshold", "exclude_radius", "lift_speed", "map_period")
            if not (isinstance(v, (int, float)) and math.isfinite(v) and (v > 0 if positive else v >= 0)):
                raise RonafValueError(f"[breakthrough] {k} must be {'>' if positive else '>='} 0, got {v!r}")


_DETECTOR = np.dtype([("dt", "f8"), ("bt_min_force", "f8"), ("bt_settle_s", "f8"), ("bt_baseline_s", "f8"),
                      ("bt_drift", "f8"), ("bt_threshold", "f8"), ("bt_soft_index", "f8"), ("bt_soft_cycles", "i8"),
                      ("det_engaged", "f8"), ("det_baseline", "f8"), ("det_g", "f8"), ("det_index", "f8"),
                      ("det_soft_n", "i8")])


class Detector:
    """The detector on its own (the corrector runs the same ``detector_step`` on its state record):
    ``step`` once per period."""

    def __init__(self, cfg: BreakthroughConfig, dt: float) -> None:
        self.cfg, self.dt = cfg, dt
        self._r = np.zeros(1, _DETECTOR)
        r = self._r[0]
        r["dt"], r["det_baseline"], r["det_index"] = dt, 1.0, math.nan
        for k in ("min_force", "settle_s", "baseline_s", "drift", "threshold", "soft_index", "soft_cycles"):
            r[f"bt_{k}"] = getattr(cfg, k)

    @property
    def index(self) -> float:
        """The newest material index (NaN: no cut predicted)."""
        return float(self._r[0]["det_index"])

    @property
    def baseline(self) -> float:
        return float(self._r[0]["det_baseline"])

    def step(self, f_meas: float, f_pred: float, cutting: bool) -> bool:
        """One period (see ``detector_step``). True when it fires."""
        r = self._r[0]
        return bool(detector_step(r, r, float(f_meas), float(f_pred), bool(cutting)))


def watched_rows(p_I: np.ndarray, F_norm: np.ndarray, r: float, dt: float, cfg: BreakthroughConfig) -> np.ndarray:
    """Per plan row (p_I (n, 3) m in I, F_norm (n,) the planned |F| N, rows dt s apart): whether the
    detector may watch there, the planned force at least min_force over the next ahead_s and the
    burr's bottom at least min_depth below the bone surface."""
    n = max(1, int(round(cfg.ahead_s / dt)))
    F_min = np.lib.stride_tricks.sliding_window_view(np.concatenate([F_norm, np.zeros(n - 1)]), n).min(axis=1)
    return (F_min >= cfg.min_force) & (p_I[:, 2] - r <= -cfg.min_depth)


def region_lift(p_I: np.ndarray, centre_I: np.ndarray, bottom_z: float, r: float, cfg: BreakthroughConfig) -> np.ndarray:
    """How far (m, along +z of I) each planned burr centre p_I (n, 3) must be lifted so that no part
    of the ball of radius r reaches below bottom_z + clearance within exclude_radius of centre_I's
    xy (``region_lift_rows``)."""
    return region_lift_rows(np.ascontiguousarray(p_I, float), float(centre_I[0]), float(centre_I[1]), float(bottom_z),
                            float(r), cfg.exclude_radius, cfg.clearance)


@njit(cache=True)
def detector_step(st, cfg, f_meas: float, f_pred: float, cutting: bool) -> bool:
    """One period of the breakthrough detector (online.breakthrough's module docstring): the material
    index f_meas / f_pred (the filtered measured and predicted |F|, N, at the current feed) into a
    one-sided CUSUM on its drop against a slowly following baseline, and a soft-tissue floor.
    ``cutting``: the stream runs on the plan, the plan is not lifted here and the detector is on.
    True when it fires."""
    dt = cfg.dt
    st.det_index = f_meas / f_pred if f_pred >= cfg.bt_min_force else math.nan
    if not (cutting and f_pred >= cfg.bt_min_force):
        st.det_engaged, st.det_g, st.det_soft_n = 0.0, 0.0, 0
        return False
    index = st.det_index
    if st.det_engaged < cfg.bt_settle_s:
        st.det_engaged += dt
        if st.det_engaged <= dt:
            st.det_baseline = index
        else:
            st.det_baseline += (index - st.det_baseline) * min(1.0, dt / (0.25 * cfg.bt_settle_s + dt))
        return False
    st.det_soft_n = st.det_soft_n + 1 if index < cfg.bt_soft_index else 0
    if st.det_soft_n >= cfg.bt_soft_cycles:
        st.det_g, st.det_engaged, st.det_soft_n = 0.0, 0.0, 0
        return True
    drop = 1.0 - index / max(st.det_baseline, 1e-6)
    st.det_g = max(0.0, st.det_g + drop - cfg.bt_drift)
    if st.det_g == 0.0:
        st.det_baseline += (index - st.det_baseline) * dt / (cfg.bt_baseline_s + dt)
    if st.det_g > cfg.bt_threshold:
        st.det_g, st.det_engaged = 0.0, 0.0
        return True
    return False


@njit(cache=True)
def region_lift_rows(p_I: np.ndarray, cx: float, cy: float, bottom_z: float, r: float,
                     radius: float, clearance: float) -> np.ndarray:
    """How far (m, along +z of I) each planned burr centre p_I (n, 3) must be lifted so that no part of
    the ball of radius r reaches below bottom_z + clearance within ``radius`` of (cx, cy): a ball
    whose footprint comes within rho of the region's edge reaches sqrt(r^2 - rho^2) below its centre
    there."""
    n = p_I.shape[0]
    out = np.zeros(n)
    keep = bottom_z + clearance
    for i in range(n):
        rho = max(math.hypot(p_I[i, 0] - cx, p_I[i, 1] - cy) - radius, 0.0)
        if rho < r:
            out[i] = max(keep + math.sqrt(max(r * r - rho * rho, 0.0)) - p_I[i, 2], 0.0)
    return out


@njit(cache=True)
def ramped(lift: np.ndarray, max_step: float) -> np.ndarray:
    """The smallest profile over the rows that is at least ``lift`` everywhere and changes by at
    most ``max_step`` (m) from row to row: the lift begins early enough to be reached at the
    lift speed, and ends as gently."""
    out = lift.copy()
    for k in range(len(out) - 2, -1, -1):  # ahead of a lift: rise toward it
        out[k] = max(out[k], out[k + 1] - max_step)
    for k in range(1, len(out)):  # after it: come down again
        out[k] = max(out[k], out[k - 1] - max_step)
    return out


@warms_up
def _warm_up() -> None:
    ramped(np.zeros(3), 1e-5)
    region_lift_rows(np.zeros((2, 3)), 0.0, 0.0, -1e-3, 2e-3, 1e-3, 1e-4)
    Detector(BreakthroughConfig(), 0.004).step(1.0, 10.0, True)
