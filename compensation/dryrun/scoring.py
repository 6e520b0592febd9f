"""Scoring a variant: the planned bed, the overcut of the milled surface beyond it, the errors of the burr centre."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from ronaf.compensation.dryrun.lockstep import VariantRun
from ronaf.compensation.dryrun.world import true_stock
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.models.milling import HeightMap


def planned_bed(plan: StreamPlan, r: float) -> HeightMap:
    """The bed the plan mills, on the same grid as ``true_stock``."""
    bed = true_stock(plan, r)
    for p in plan.p_I:
        bed.cut_ball(p, r)
    return bed


def overcut_depth(planned: HeightMap, milled: HeightMap, search: float = 3e-3, centres: cKDTree | None = None,
                  r: float = 0.0) -> float:
    """How far (m) the milled surface reaches outside the planned bed: the distance from the deepest
    wrongly removed point to the planned cavity (so 0.5 mm into a vertical wall counts 0.5 mm, not
    the wall's height). Both maps on the same grid. Each wrongly removed surface point (a grid node
    at its milled height) is measured to the nearest planned column on the grid, and, with
    ``centres`` (a tree of the planned burr centres, m) and the burr radius ``r``, also exactly to
    the union of the planned balls; the smaller is its distance. The grid alone is coarse at a
    steep rim: the nearest planned column can be a whole cell (0.1 mm) away horizontally."""
    excess = planned.h - milled.h
    cand = np.argwhere(excess > 1e-7)
    if not len(cand):
        return 0.0
    cand = cand[np.argsort(-excess[cand[:, 0], cand[:, 1]])]
    n, res, best = int(np.ceil(search / planned.res)), planned.res, 0.0
    nx, ny = planned.h.shape
    for i, j in cand:
        if excess[i, j] <= best:  # the distance is at most the vertical excess: nothing deeper follows
            break
        i0, i1, j0, j1 = max(0, i - n), min(nx, i + n + 1), max(0, j - n), min(ny, j + n + 1)
        dx = res * (np.arange(i0, i1) - i)[:, None]
        dy = res * (np.arange(j0, j1) - j)[None, :]
        up = np.maximum(planned.h[i0:i1, j0:j1] - milled.h[i, j], 0.0)
        d = float(np.sqrt((dx * dx + dy * dy + up * up).min()))
        if centres is not None:
            q = np.array([planned.x0 + res * i, planned.y0 + res * j, milled.h[i, j]])
            d = min(d, max(float(centres.query(q)[0]) - r, 0.0))
        best = max(best, d)
    return best


def score(run: VariantRun, planned: HeightMap, tree: cKDTree, r: float) -> dict:
    """Errors of the burr centre while in the bone: against the planned path (the distance to the
    nearest planned centre: what shapes the bed; a lag along the path does not count) and, as
    ``*_tracking_error_mm``, against the planned setpoint of the same cycle (the paper's Fig. 6
    measure: expected against corrected position, lag included); overcut of the milled surface
    below the planned bed (toward the dura)."""
    cutting = run.actual_I[:, 2] - r < 0  # the burr in the bone
    err = tree.query(run.actual_I[cutting])[0] if cutting.any() else np.zeros(1)
    track = np.linalg.norm(run.actual_I[cutting] - run.planned_I[cutting], axis=1) if cutting.any() else np.zeros(1)
    over = overcut_depth(planned, run.milled, centres=tree, r=r)  # beyond the planned bed: toward the dura or into its walls
    return {"max_error_mm": float(err.max() * 1e3), "rms_error_mm": float(np.sqrt(np.mean(err**2)) * 1e3),
            "p95_error_mm": float(np.percentile(err, 95) * 1e3),
            "max_tracking_error_mm": float(track.max() * 1e3), "rms_tracking_error_mm": float(np.sqrt(np.mean(track**2)) * 1e3),
            "max_overcut_mm": float(over * 1e3),
            "max_force_n": float(np.linalg.norm(run.F_true_I, axis=1).max()), "milling_time_s": run.sim_time,
            "deadline_misses": int(run.misses), "finished": bool(run.finished),
            "final_state": run.state[-1].name.lower(), "sim_unsettled_pct": float(run.sim_unsettled_pct)}
