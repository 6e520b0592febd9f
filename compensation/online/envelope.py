"""The envelope (dura protection): the expected burr centre stays within a margin of a planned burr
centre, in the implant frame I (compiled: the corrector checks it every cycle).

Every planned centre keeps the ball inside the cavity, so a centre within the margin of one keeps it
inside the cavity grown by the margin: a sufficient, conservative test (the planned centres are the
plan's setpoints, micrometres apart). A look around the streamer's current row decides nearly every
cycle; otherwise a uniform grid over the planned centres (cells of at least the margin) answers
exactly which centres lie within reach.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ronaf.models.jit import njit, warms_up
from ronaf.models.milling import bounds

MAX_CELLS = 2_000_000  # the grid's cells at most: coarser cells over a large plan


class EnvelopeGrid(NamedTuple):
    """The planned centres P (n, 3; m, I) and a uniform grid over them: cell (i, j, k) of edge ``cell``
    (m) from ``origin`` holds the centres order[starts[c]:starts[c + 1]] (c = (i dims_y + j) dims_z
    + k); ``window`` rows either side of a hint are looked at first; ``margin`` (m) the envelope's."""

    P: np.ndarray
    origin: np.ndarray
    cell: float
    dims: np.ndarray
    starts: np.ndarray
    order: np.ndarray
    window: int
    margin: float


def envelope_grid(p_I: np.ndarray, margin: float, window: int = 64) -> EnvelopeGrid:
    """The grid over the planned centres p_I (n, 3; m, I) for an envelope of ``margin`` (m)."""
    P = np.ascontiguousarray(p_I, float)
    lo, hi = bounds(P)
    ext = np.maximum(hi - lo, 1e-9)
    cell = max(float(margin), float(np.prod(ext + margin) / MAX_CELLS) ** (1.0 / 3.0), 1e-6)
    dims = np.floor(ext / cell).astype(np.int64) + 1
    ijk = np.minimum(np.floor((P - lo) / cell).astype(np.int64), dims - 1)
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    order = np.argsort(key, kind="stable").astype(np.int64)
    starts = np.searchsorted(key[order], np.arange(int(np.prod(dims)) + 1)).astype(np.int64)
    return EnvelopeGrid(P, lo.astype(float), cell, dims, starts, order, int(window), float(margin))


@njit(cache=True)
def min_sq_distance(P: np.ndarray, p: np.ndarray, lo: int, hi: int) -> float:
    """Smallest squared distance (m^2) from p (3,) to the rows lo..hi-1 of P (n, 3); inf if none."""
    best = np.inf
    for i in range(max(lo, 0), min(hi, P.shape[0])):
        dx, dy, dz = P[i, 0] - p[0], P[i, 1] - p[1], P[i, 2] - p[2]
        best = min(best, dx * dx + dy * dy + dz * dz)
    return best


@njit(cache=True)
def within(env: EnvelopeGrid, p: np.ndarray, radius: float, near: int) -> bool:
    """Whether a planned centre lies within ``radius`` (m) of p (m, I); ``near`` (a row, or < 0 for
    none) is looked around first (the answer is the same either way, only faster)."""
    r2 = radius * radius
    if near >= 0 and min_sq_distance(env.P, p, near - env.window, near + env.window) <= r2:
        return True
    reach = int(np.ceil(radius / env.cell))
    c = np.empty(3, np.int64)
    for a in range(3):
        c[a] = int(np.floor((p[a] - env.origin[a]) / env.cell))
    nx, ny, nz = env.dims[0], env.dims[1], env.dims[2]
    for i in range(max(c[0] - reach, 0), min(c[0] + reach + 1, nx)):
        for j in range(max(c[1] - reach, 0), min(c[1] + reach + 1, ny)):
            for k in range(max(c[2] - reach, 0), min(c[2] + reach + 1, nz)):
                key = (i * ny + j) * nz + k
                for m in range(env.starts[key], env.starts[key + 1]):
                    q = env.order[m]
                    dx, dy, dz = env.P[q, 0] - p[0], env.P[q, 1] - p[1], env.P[q, 2] - p[2]
                    if dx * dx + dy * dy + dz * dz <= r2:
                        return True
    return False


@njit(cache=True)
def nearest(env: EnvelopeGrid, p: np.ndarray):
    """(distance m, row) of the planned centre nearest p (every centre looked at: for the rare
    cycles that need the exact distance)."""
    best, k = np.inf, 0
    P = env.P
    for i in range(P.shape[0]):
        dx, dy, dz = P[i, 0] - p[0], P[i, 1] - p[1], P[i, 2] - p[2]
        d2 = dx * dx + dy * dy + dz * dz
        if d2 < best:
            best, k = d2, i
    return np.sqrt(best), k


@njit(cache=True)
def expected_at(X_IW: np.ndarray, target_W: np.ndarray, deflection_W: np.ndarray, lift: float) -> np.ndarray:
    """Where the burr commanded to target_W and deflected by deflection_W (m, W) lies in I, a
    retract's ``lift`` (m, straight up the tool axis, inside the column the burr has milled) taken off."""
    p = np.empty(3)
    for r in range(3):
        p[r] = X_IW[r, 3]
        for c in range(3):
            p[r] += X_IW[r, c] * (target_W[c] + deflection_W[c])
    p[2] -= lift
    return p


@njit(cache=True)
def expected_inside(env: EnvelopeGrid, X_IW: np.ndarray, target_W: np.ndarray, deflection_W: np.ndarray, lift: float,
                    near: int) -> bool:
    """Whether the burr commanded to target_W and deflected by deflection_W lies within the margin
    of a planned centre (``expected_at``)."""
    return within(env, expected_at(X_IW, target_W, deflection_W, lift), env.margin, near)


@njit(cache=True)
def judge(env: EnvelopeGrid, X_IW: np.ndarray, plan_target: np.ndarray, online: np.ndarray, deflection: np.ndarray,
          plan_deflection: np.ndarray, lift: float, near: int):
    """The envelope's verdict on one setpoint (W, m): (the fraction of the online correction that may
    be kept, the distance (m) of the plan's own expected burr from the planned path).

    1.0: the corrected setpoint (plan_target + online) with the deflection under the measured force
    is inside (nearly every cycle; one look-up). -1.0: the plan's own setpoint with the deflection the
    plan predicts is outside; the setpoint must be refused. Else the largest fraction (to 1/1024)
    that keeps the expected burr inside, 0 where even the plan's own setpoint under the measured
    force is outside (the force, not ronaf's correction, moves the burr there)."""
    if expected_inside(env, X_IW, plan_target + online, deflection, lift, near):
        return 1.0, 0.0
    if not expected_inside(env, X_IW, plan_target, plan_deflection, lift, near):
        return -1.0, nearest(env, expected_at(X_IW, plan_target, plan_deflection, lift))[0]
    lo, hi = 0.0, 1.0
    if expected_inside(env, X_IW, plan_target, deflection, lift, near):
        for _ in range(10):
            mid = 0.5 * (lo + hi)
            if expected_inside(env, X_IW, plan_target + mid * online, deflection, lift, near):
                lo = mid
            else:
                hi = mid
    return lo, 0.0


@njit(cache=True)
def pull_within(env: EnvelopeGrid, p: np.ndarray, margin: float, near: int):
    """(moved, point): p (m, I) moved toward its nearest planned centre until within ``margin`` of
    it; moved False (and p itself) when it already is within the margin of one."""
    if within(env, p, margin, near):
        return False, p.copy()
    d, i = nearest(env, p)
    out = np.empty(3)
    for a in range(3):
        out[a] = env.P[i, a] + (p[a] - env.P[i, a]) * (margin / d)
    return True, out


class Envelope:
    """The envelope over the planned centres p_I (n, 3; m, I) with ``margin`` (m), for Python callers
    (the compiled corrector takes ``grid``)."""

    def __init__(self, p_I: np.ndarray, margin: float, window: int = 64) -> None:
        self.grid = envelope_grid(p_I, margin, window)
        self.margin = margin

    def inside(self, p_I: np.ndarray, near: int | None = None) -> bool:
        """Within the margin of a planned centre (``near``: a row to look around first)."""
        return bool(within(self.grid, np.asarray(p_I, float), self.margin, -1 if near is None else int(near)))

    def distance(self, p_I: np.ndarray) -> float:
        """The distance (m) to the nearest planned centre."""
        return float(nearest(self.grid, np.asarray(p_I, float))[0])

    def pull_within(self, p_I: np.ndarray, margin: float, near: int) -> np.ndarray | None:
        """p_I moved to within ``margin`` of its nearest planned centre, or None when it is within it."""
        moved, q = pull_within(self.grid, np.asarray(p_I, float), float(margin), int(near))
        return q if moved else None


@warms_up
def _warm_up() -> None:
    env = envelope_grid(np.array([[0.0, 0.0, 0.0], [1e-3, 0.0, 0.0]]), 0.5e-3)
    p, X = np.zeros(3), np.eye(4)
    within(env, p, 0.5e-3, 0)
    judge(env, X, p, p, p, p, 0.0, 0)
    pull_within(env, p, 0.5e-3, 0)
