"""Scoring a variant: the planned bed, the overcut of the milled surface beyond it, the errors of the burr centre, each twice:
against the implant as the system registered it (the compensation error: what ronaf controls) and against the bed where it
truly is in the bone (the anatomical error, which adds the registration's)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from scipy.spatial import cKDTree

from ronaf.compensation.dryrun.lockstep import VariantRun
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.sim.world import true_stock
from ronaf.models.jit import njit
from ronaf.models.milling import HeightMap, bounds

GRID_CELL = 0.25e-3  # m: the cells of a CentreGrid (a few burr centres deep along the path)
_MAX_CELLS = 8_000_000  # a grid of more cells is made coarser


class CentreGrid(NamedTuple):
    """Points (m) bucketed in a uniform grid for exact nearest-point distances from a query whose
    distance to some point is known (``nearest_within``): the points sorted by cell, each cell's
    first index (``start``, one more than the cells), the grid's corner ``lo`` (m), its cells per
    axis and the cell size (m)."""

    pts: np.ndarray
    start: np.ndarray
    lo: np.ndarray
    dims: np.ndarray
    size: float


def centre_grid(points: np.ndarray, size: float = GRID_CELL) -> CentreGrid:
    """The CentreGrid of ``points`` (n, 3; m)."""
    points = np.ascontiguousarray(points, float)
    lo, hi = bounds(points)
    span = hi - lo
    while np.prod(np.floor(span / size) + 1) > _MAX_CELLS:
        size *= 2.0
    dims = (np.floor(span / size) + 1).astype(np.int64)
    ijk = np.minimum(np.floor((points - lo) / size).astype(np.int64), dims - 1)
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    order = np.argsort(key, kind="stable")
    start = np.searchsorted(key[order], np.arange(int(np.prod(dims)) + 1)).astype(np.int64)
    return CentreGrid(points[order], start, lo, dims, float(size))


@njit(cache=True)
def _nearest_within(pts: np.ndarray, start: np.ndarray, lo: np.ndarray, dims: np.ndarray, size: float, q: np.ndarray,
                    bound: np.ndarray) -> np.ndarray:
    out = np.empty(q.shape[0])
    for k in range(q.shape[0]):
        x, y, z, b = q[k, 0], q[k, 1], q[k, 2], bound[k]
        i0, i1 = max(0, int(math.floor((x - b - lo[0]) / size))), min(dims[0] - 1, int(math.floor((x + b - lo[0]) / size)))
        j0, j1 = max(0, int(math.floor((y - b - lo[1]) / size))), min(dims[1] - 1, int(math.floor((y + b - lo[1]) / size)))
        l0, l1 = max(0, int(math.floor((z - b - lo[2]) / size))), min(dims[2] - 1, int(math.floor((z + b - lo[2]) / size)))
        best = np.inf
        for i in range(i0, i1 + 1):
            for j in range(j0, j1 + 1):
                c = (i * dims[1] + j) * dims[2]
                for m in range(start[c + l0], start[c + l1 + 1]):
                    d0, d1, d2 = pts[m, 0] - x, pts[m, 1] - y, pts[m, 2] - z
                    d = d0 * d0 + d1 * d1 + d2 * d2
                    if d < best:
                        best = d
        out[k] = math.sqrt(best)
    return out


def nearest_within(grid: CentreGrid, q: np.ndarray, known: np.ndarray) -> np.ndarray:
    """The distance (m) from each query q (n, 3; m) to the nearest of the grid's points, exactly,
    given ``known`` (n, 3): a point of the grid for each query (any one: the nearer, the faster),
    whose distance bounds the search."""
    q = np.ascontiguousarray(q, float)
    bound = np.linalg.norm(q - known, axis=1) * (1.0 + 1e-9) + 1e-12  # the rounding of the cells' bounds
    return _nearest_within(grid.pts, grid.start, grid.lo, grid.dims, grid.size, q, bound)


def planned_bed(plan: StreamPlan, r: float, X_IP: np.ndarray | None = None) -> HeightMap:
    """The bed the plan mills, on the same grid as ``true_stock``; with ``X_IP`` the plan's frame P
    placed in the true implant frame (the plan's centres mapped by it)."""
    bed = true_stock(plan, r)
    bed.lower_path(_centres(plan, X_IP), r)
    return bed


def _centres(plan: StreamPlan, X_IP: np.ndarray | None) -> np.ndarray:
    return plan.p_I if X_IP is None else plan.p_I @ X_IP[:3, :3].T + X_IP[:3, 3]


@dataclass(frozen=True)
class Bed:
    """The planned bed placed in the true implant frame: its height map and a tree of its centres
    (m), and the placement X_IP of the plan's frame (identity: the bed where it truly belongs)."""

    map: HeightMap
    tree: cKDTree
    X_IP: np.ndarray
    centres: np.ndarray  # (n, 3) m: the plan's centres in this placement, row by row
    grid: CentreGrid  # the same, for nearest_within

    @classmethod
    def of(cls, plan: StreamPlan, r: float, X_IP: np.ndarray | None = None) -> "Bed":
        X = np.eye(4) if X_IP is None else np.asarray(X_IP, float)
        c = _centres(plan, X)
        return cls(planned_bed(plan, r, X), cKDTree(c), X, c, centre_grid(c))


FLOOR_COS = math.cos(math.radians(30.0))  # the bed's outward normal within 30 degrees of straight down: its floor


def overcut_depth(planned: HeightMap, milled: HeightMap, search: float = 3e-3, centres: cKDTree | None = None,
                  r: float = 0.0, where: bool = False):
    """How far (m) the milled surface reaches outside the planned bed: the distance from the deepest
    wrongly removed point to the planned cavity (so 0.5 mm into a vertical wall counts 0.5 mm, not
    the wall's height). Both maps on the same grid. Each wrongly removed surface point (a grid node
    at its milled height) is measured to the nearest planned column on the grid, and, with
    ``centres`` (a tree of the planned burr centres, m) and the burr radius ``r``, also exactly to
    the union of the planned balls; the smaller is its distance. The grid alone is coarse at a
    steep rim: the nearest planned column can be a whole cell (0.1 mm) away horizontally. With
    ``where``: (depth, the point (x, y, z) m of the worst one, or None)."""
    excess = planned.h - milled.h
    cand = np.argwhere(excess > 1e-7)
    best, at = _deepest(planned, milled, cand, excess, search, centres, r)
    return (best, at) if where else best


def overcut_by_region(planned: HeightMap, milled: HeightMap, centres: cKDTree, r: float, search: float = 3e-3,
                      where: bool = False) -> dict:
    """``overcut_depth`` (m) apart for the bed's floor and its walls: a wrongly removed point is on the
    floor where the planned cavity's outward normal at its nearest planned ball (the direction from
    that ball's centre to the point) lies within 30 degrees of straight down (toward the dura), else
    on a wall. {"floor": m, "walls": m}; with ``where`` each a (depth, the worst point or None) pair.
    The larger of the two is ``overcut_depth``."""
    excess = planned.h - milled.h
    cand = np.argwhere(excess > 1e-7)
    out = {"floor": (0.0, None), "walls": (0.0, None)}
    if len(cand):
        q = np.column_stack([planned.x0 + planned.res * cand[:, 0], planned.y0 + planned.res * cand[:, 1],
                             milled.h[cand[:, 0], cand[:, 1]]])
        d, j = centres.query(q)
        down = (q[:, 2] - centres.data[j, 2]) < -FLOOR_COS * np.maximum(d, 1e-12)
        for name, mask in (("floor", down), ("walls", ~down)):
            out[name] = _deepest(planned, milled, cand[mask], excess, search, centres, r)
    return out if where else {k: v[0] for k, v in out.items()}


def _deepest(planned: HeightMap, milled: HeightMap, cand: np.ndarray, excess: np.ndarray, search: float,
             centres: cKDTree | None, r: float) -> tuple:
    """The deepest of the wrongly removed grid nodes ``cand`` (``overcut_depth``'s measure): (m, the
    point or None)."""
    if not len(cand):
        return 0.0, None
    cand = cand[np.argsort(-excess[cand[:, 0], cand[:, 1]])]
    n, res, best, at = int(np.ceil(search / planned.res)), planned.res, 0.0, None
    nx, ny = planned.h.shape
    for i, j in cand:
        if excess[i, j] <= best:  # the distance is at most the vertical excess: nothing deeper follows
            break
        i0, i1, j0, j1 = max(0, i - n), min(nx, i + n + 1), max(0, j - n), min(ny, j + n + 1)
        dx = res * (np.arange(i0, i1) - i)[:, None]
        dy = res * (np.arange(j0, j1) - j)[None, :]
        up = np.maximum(planned.h[i0:i1, j0:j1] - milled.h[i, j], 0.0)
        d = float(np.sqrt((dx * dx + dy * dy + up * up).min()))
        q = np.array([planned.x0 + res * i, planned.y0 + res * j, milled.h[i, j]])
        if centres is not None:
            d = min(d, max(float(centres.query(q)[0]) - r, 0.0))
        if d > best:
            best, at = d, q
    return best, at


def _errors(actual: np.ndarray, planned: np.ndarray, rows: np.ndarray, bed: Bed) -> tuple[np.ndarray, np.ndarray]:
    """Distance to the nearest planned centre, and to the same cycle's setpoint (m), in ``bed``'s
    placement; ``rows``: each cycle's plan row (its centre bounds the search)."""
    if not len(actual):
        return np.zeros(1), np.zeros(1)
    setpoint = planned @ bed.X_IP[:3, :3].T + bed.X_IP[:3, 3]
    known = bed.centres[np.clip(rows, 0, len(bed.centres) - 1)]
    return nearest_within(bed.grid, actual, known), np.linalg.norm(actual - setpoint, axis=1)


def _mm(p: np.ndarray | None, X_PI: np.ndarray) -> list | None:
    """A point of the true implant frame in the plan's frame, mm."""
    return None if p is None else [round(float(v) * 1e3, 3) for v in X_PI[:3, :3] @ p + X_PI[:3, 3]]


def score(run: VariantRun, registered: Bed, true: Bed, r: float) -> dict:
    """Errors of the burr centre while in the bone: against the planned path (the distance to the
    nearest planned centre: what shapes the bed; a lag along the path does not count) and, as
    ``*_tracking_error_mm``, against the planned setpoint of the same cycle (the paper's Fig. 6
    measure: expected against corrected position, lag included); overcut of the milled surface
    beyond the planned bed (toward the dura). Cycles in which the plan is lifted (a retract, a region a
    breakthrough excluded) do not count: the burr is not meant to be on the plan there. The plain
    names are the compensation error (the plan in the implant frame as the system registered it:
    ``registered``), ``anatomical_*`` the same
    against the bed where it truly belongs (``true``). Where the worst error and overcut are: in the
    plan's frame, mm."""
    cutting = run.actual_I[:, 2] - r < 0  # the burr in the bone, on the plan (not lifted over an excluded region)
    if run.lift is not None:
        cutting &= run.lift < 1e-6
    act, plan, rows = run.actual_I[cutting], run.planned_I[cutting], run.plan_rows[cutting]
    err, track = _errors(act, plan, rows, registered)
    a_err, a_track = _errors(act, plan, rows, true)
    region = overcut_by_region(registered.map, run.milled, registered.tree, r, where=True)  # overcut_depth, split
    a_region = overcut_by_region(true.map, run.milled, true.tree, r)
    over, at = max(region.values(), key=lambda v: v[0])
    a_over = max(a_region.values())
    X_PI = np.linalg.inv(registered.X_IP)
    rms = lambda x: float(np.sqrt(np.mean(x**2)) * 1e3)  # noqa: E731
    return {"max_error_mm": float(err.max() * 1e3), "rms_error_mm": rms(err), "p95_error_mm": float(np.percentile(err, 95) * 1e3),
            "max_tracking_error_mm": float(track.max() * 1e3), "rms_tracking_error_mm": rms(track),
            "max_overcut_mm": float(over * 1e3),
            "anatomical_max_error_mm": float(a_err.max() * 1e3), "anatomical_rms_error_mm": rms(a_err),
            "anatomical_max_overcut_mm": float(a_over * 1e3),
            "floor_overcut_mm": float(region["floor"][0] * 1e3), "wall_overcut_mm": float(region["walls"][0] * 1e3),
            "anatomical_floor_overcut_mm": float(a_region["floor"] * 1e3),
            "anatomical_wall_overcut_mm": float(a_region["walls"] * 1e3),
            "worst_error_at_mm": _mm(act[int(np.argmax(err))] if len(act) else None, X_PI),
            "worst_overcut_at_mm": _mm(at, X_PI),
            "max_force_n": float(np.linalg.norm(run.F_true_I, axis=1).max()), "milling_time_s": run.sim_time,
            "deadline_misses": int(run.misses), "finished": bool(run.finished),
            "final_state": run.state[-1].name.lower(), "sim_unsettled_pct": float(run.sim_unsettled_pct)}
