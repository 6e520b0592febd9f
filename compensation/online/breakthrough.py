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


@dataclass
class Detector:
    """The CUSUM's state (see the module docstring); ``step`` once per cycle."""

    cfg: BreakthroughConfig
    dt: float
    engaged_s: float = 0.0
    baseline: float = 1.0
    g: float = 0.0
    index: float = math.nan  # the newest material index (NaN: no cut predicted)
    soft_n: int = 0  # periods in a row below soft_index

    def step(self, f_meas: float, f_pred: float, cutting: bool) -> bool:
        """One period: f_meas, f_pred (N) the filtered measured and predicted |F| at the current feed;
        ``cutting``: the stream runs on the plan and the plan is not lifted here. True when it fires."""
        self.index = f_meas / f_pred if f_pred >= self.cfg.min_force else math.nan
        if not (cutting and f_pred >= self.cfg.min_force):
            self.engaged_s, self.g, self.soft_n = 0.0, 0.0, 0
            return False
        if self.engaged_s < self.cfg.settle_s:
            self.engaged_s += self.dt
            self.baseline = self.index if self.engaged_s <= self.dt else self.baseline + (
                self.index - self.baseline) * min(1.0, self.dt / (0.25 * self.cfg.settle_s + self.dt))
            return False
        self.soft_n = self.soft_n + 1 if self.index < self.cfg.soft_index else 0
        if self.soft_n >= self.cfg.soft_cycles:
            self.g, self.engaged_s, self.soft_n = 0.0, 0.0, 0
            return True
        drop = 1.0 - self.index / max(self.baseline, 1e-6)
        self.g = max(0.0, self.g + drop - self.cfg.drift)
        if self.g == 0.0:
            self.baseline += (self.index - self.baseline) * self.dt / (self.cfg.baseline_s + self.dt)
        if self.g > self.cfg.threshold:
            self.g, self.engaged_s = 0.0, 0.0
            return True
        return False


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
    xy: a ball whose footprint comes within rho of the region's edge reaches sqrt(r^2 - rho^2)
    below its centre there."""
    R = cfg.exclude_radius
    d = np.hypot(p_I[:, 0] - centre_I[0], p_I[:, 1] - centre_I[1])
    rho = np.maximum(d - R, 0.0)
    keep = bottom_z + cfg.clearance
    need = keep + np.sqrt(np.maximum(r * r - rho * rho, 0.0)) - p_I[:, 2]
    return np.where(rho < r, np.maximum(need, 0.0), 0.0)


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
