"""The local map and the breakthrough detector judged against the simulated world's truth.

- ``breakthrough_mm``: how far the burr reached below the skull's true inner surface (the deepest
  point of the ball under it, over the run; 0 if never).
- ``breached_area_mm2``: the area where the milled surface ends below the inner surface.
- A detection is true when the ball reaches below the inner surface at the time, or did within
  ``RECENT_S`` before (the retract is under way); every other detection is a false alarm.
  ``breakthrough_detected``: a breakthrough happened and a true detection came in it;
  ``detection_latency_ms``: from the start of the penetration the first true detection ended to
  the detection, with ``penetration_at_detection_mm`` how deep the ball was then.
- ``map_rms_error_mm`` / ``map_max_error_mm``: the map's milled surface (in the implant frame as
  the system registered it) against the true milled surface, over the cells either milled, as
  the distance along the true surface's normal.
"""

from __future__ import annotations

import numpy as np

from ronaf.compensation.sim.bone import inner_surface_grid, penetration
from ronaf.compensation.sim.simworld import WorldParams
from ronaf.models.milling import HeightMap

RECENT_S = 0.1  # s: a detection this soon after the ball was below the inner surface is a true one
MILLED = 0.02e-3  # m: a cell lowered by more than this is milled


def breakthrough_metrics(t: np.ndarray, actual_I: np.ndarray, detections: np.ndarray, milled: HeightMap,
                         world: WorldParams, r: float) -> dict:
    """The breakthrough figures of one variant (module docstring): t (s) and the true burr centre
    actual_I (m, true I) per cycle, ``detections`` the detector's running count per cycle."""
    zin = inner_surface_grid(milled, world)
    pen = penetration(zin, milled.x0, milled.y0, milled.res, np.ascontiguousarray(actual_I, float), r) \
        if len(t) else np.zeros(0)
    below = pen > 0.0
    fired = np.flatnonzero(np.diff(np.concatenate([[0], np.asarray(detections, int)])) > 0)
    recent = max(1, int(round(RECENT_S / (t[1] - t[0])))) if len(t) > 1 else 1
    true_hits, false_alarms = [], 0
    for i in fired:
        if below[max(0, i - recent):i + 1].any():
            true_hits.append(i)
        else:
            false_alarms += 1
    breached = milled.h < zin  # cells milled below the inner surface
    out = {"breakthrough_mm": float(max(pen.max(), 0.0) * 1e3) if len(pen) else 0.0,
           "breached_area_mm2": float(breached.sum() * (milled.res * 1e3) ** 2),
           "breakthrough_detected": bool(below.any() and true_hits), "detections": int(len(fired)),
           "false_alarms": int(false_alarms), "detection_latency_ms": None, "penetration_at_detection_mm": None}
    if true_hits:
        i = true_hits[0]
        j = i if below[i] else i - int(np.argmax(below[:i + 1][::-1]))  # the last cycle below, at or before it
        start = j
        while start > 0 and below[start - 1]:
            start -= 1
        out["detection_latency_ms"] = float((t[i] - t[start]) * 1e3)
        out["penetration_at_detection_mm"] = float(max(pen[i], 0.0) * 1e3)
    return out


def map_error(surface: np.ndarray, origin: np.ndarray, res: float, milled: HeightMap, X_IP: np.ndarray) -> tuple[float, float]:
    """(rms, max) in mm of the map's surface (heights on its grid, in the frame as registered)
    against the true milled surface ``milled`` (true I); X_IP places the registered frame in the
    true one. Over the true grid's cells where either surface is milled; each vertical difference
    times the cosine of the true surface's slope there (the distance along its normal)."""
    x, y = milled.coords()
    X, Y = np.meshgrid(x, y, indexing="ij")
    P = np.column_stack([X.ravel(), Y.ravel(), milled.h.ravel()])
    X_PI = np.linalg.inv(X_IP)
    Q = P @ X_PI[:3, :3].T + X_PI[:3, 3]  # the true surface's points in the registered frame
    h_map = _bilinear(surface, origin, res, Q[:, 0], Q[:, 1])
    gx, gy = np.gradient(milled.h, milled.res)
    cos = 1.0 / np.sqrt(1.0 + gx.ravel() ** 2 + gy.ravel() ** 2)
    sel = np.isfinite(h_map) & ((milled.h.ravel() < -MILLED) | (h_map < -MILLED))
    if not sel.any():
        return 0.0, 0.0
    e = np.abs(Q[sel, 2] - h_map[sel]) * cos[sel]
    return float(np.sqrt(np.mean(e**2)) * 1e3), float(e.max() * 1e3)


def _bilinear(h: np.ndarray, origin: np.ndarray, res: float, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """h (on the grid at origin + res (i, j)) at the points (x, y); NaN outside."""
    fi, fj = (x - origin[0]) / res, (y - origin[1]) / res
    i, j = np.floor(fi).astype(int), np.floor(fj).astype(int)
    ok = (i >= 0) & (j >= 0) & (i < h.shape[0] - 1) & (j < h.shape[1] - 1)
    i, j = np.where(ok, i, 0), np.where(ok, j, 0)
    a, b = fi - i, fj - j
    v = (h[i, j] * (1 - a) * (1 - b) + h[i + 1, j] * a * (1 - b) + h[i, j + 1] * (1 - a) * b + h[i + 1, j + 1] * a * b)
    return np.where(ok, v, np.nan)
