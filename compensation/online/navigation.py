"""The corrector's local navigation, compiled: the local map filled every cycle, the breakthrough
detector (``online.breakthrough``), what a breakthrough does to the stream and the plan, and the
retract along the tool axis."""

from __future__ import annotations

import math

import numpy as np

from ronaf.compensation.online.breakthrough import detector_step, ramped, region_lift_rows
from ronaf.compensation.online.events import S_BREAKTHROUGH, S_RETRACTED, S_RETRACTED_PAUSED
from ronaf.compensation.online.localmap import map_ball, mark_disc
from ronaf.compensation.online.phases import FT_FRESH, row_at
from ronaf.compensation.online.records import MAX_BREACHES
from ronaf.compensation.online.statemachine import (
    HOLD,
    IDLE,
    PAUSED,
    R_BREAKTHROUGH,
    R_RETRACTED,
    RETRACT,
    RUNNING,
    STOPPED,
    event,
)
from ronaf.models.jit import njit


@njit(cache=True)
def mark_region(st, plan, x: float, y: float, bottom_z: float, radius: float) -> None:
    """A breakthrough region: the map's cells within ``radius`` (m) of (x, y) marked, with the depth
    ``bottom_z`` (m, z of I) at which the burr left bone kept in st.breaches."""
    mark_disc(plan.map_breach, plan.map_changed, plan.map_grid[0], plan.map_grid[1], plan.map_grid[2], x, y, radius)
    n = min(st.n_breaches, MAX_BREACHES - 1)  # the last slot is overwritten beyond MAX_BREACHES
    st.breaches[n, 0], st.breaches[n, 1], st.breaches[n, 2], st.breaches[n, 3] = x, y, bottom_z, radius
    st.n_breaches = n + 1


@njit(cache=True)
def breakthrough(st, cfg, plan, k: int, p_I: np.ndarray, f_meas: float, f_pred: float, out) -> None:
    """The burr left bone at p_I (I): mark the region, lift the rest of the plan over it, stop within
    ~30 ms and retract along the tool axis; paused at the end of the retract."""
    r = cfg.tool_radius
    bottom = p_I[2] - r
    mark_region(st, plan, p_I[0], p_I[1], bottom, cfg.bt_exclude_radius)
    lift = region_lift_rows(plan.p_I[k:], p_I[0], p_I[1], bottom, r, cfg.bt_exclude_radius, cfg.bt_clearance)
    rows = plan.lift[k:]
    for i in range(rows.shape[0]):
        lift[i] = max(lift[i], rows[i])
    rows[:] = ramped(lift, cfg.bt_lift_speed * cfg.plan_dt)
    n = plan.lift.shape[0]
    for i in range(n):  # a lifted row's predicted force is not what the burr meets
        if plan.lift[i] > 0.0 or (i + 1 < n and plan.lift[i + 1] > 0.0):
            plan.watch[i] = False
    st.breakthroughs += 1
    st.target_rate, st.after_feed_hold, st.retract_then = 0.0, RETRACT, PAUSED
    event(st, out, RETRACT, R_BREAKTHROUGH, S_BREAKTHROUGH, p_I[0] * 1e3, p_I[1] * 1e3,
          (p_I[2] - r) * 1e3, f_meas / f_pred, st.det_baseline, f_meas, f_pred)


@njit(cache=True)
def phase_map(st, cfg, plan, k: int, p_est_I: np.ndarray, feed_factor: float, out) -> None:
    """The local map and the breakthrough detector: the burr where the encoders, the deflection under
    the measured force and the tracker's frame correction put it enters the map with the force met
    and the material index; the detector fires -> retract."""
    if st.mode == IDLE:
        return
    p_I = p_est_I.copy()
    if cfg.tracking:
        for i in range(3):
            for j in range(3):
                p_I[i] -= cfg.X_WI[j, i] * st.corr_tracker[j]
    F, P = st.F_W, st.F_pred_W
    f_meas = math.sqrt(F[0] * F[0] + F[1] * F[1] + F[2] * F[2])
    f_pred = math.sqrt(P[0] * P[0] + P[1] * P[1] + P[2] * P[2]) * feed_factor
    # a held (stale) force says nothing of the bone
    cutting = (st.mode == RUNNING and st.ft_state == FT_FRESH and st.target_rate > 0.0 and st.retract == 0.0
               and plan.watch[k] and cfg.bt_enabled)
    fired = detector_step(st, cfg, f_meas, f_pred, cutting)
    map_ball(plan.map_h, plan.map_tm, plan.map_force, plan.map_index, plan.map_changed, plan.map_grid[0], plan.map_grid[1],
             plan.map_grid[2], p_I[0], p_I[1], p_I[2], cfg.tool_radius, f_meas, st.det_index, plan.map_last)
    if fired:
        breakthrough(st, cfg, plan, k, p_I, f_meas, f_pred, out)


@njit(cache=True)
def lift_at(st, cfg, plan) -> float:
    """The plan's lift over excluded regions (m) at plan time tau."""
    if st.breakthroughs == 0:
        return 0.0
    k, w = row_at(cfg, st.tau)
    return (1.0 - w) * plan.lift[k] + w * plan.lift[k + 1]


@njit(cache=True)
def phase_retract(st, cfg, out) -> None:
    """A retract lifts the burr along the tool axis at retract_speed, then stops (paused, out of a
    breakthrough); resumed after one, the burr comes down at the same speed before the plan goes on."""
    if st.mode == RETRACT:
        st.retract = min(st.retract + cfg.retract_speed * cfg.dt, cfg.retract_distance)
        if st.retract >= cfg.retract_distance:
            if st.retract_then == PAUSED:
                b = st.breaches[max(st.n_breaches - 1, 0)]
                event(st, out, PAUSED, R_BREAKTHROUGH, S_RETRACTED_PAUSED, cfg.retract_distance * 1e3,
                      b[0] * 1e3, b[1] * 1e3, b[2] * 1e3)
            else:
                event(st, out, STOPPED, R_RETRACTED, S_RETRACTED, cfg.retract_distance * 1e3)
    elif (st.mode == RUNNING or st.mode == HOLD) and st.retract > 0.0:
        st.retract = max(st.retract - cfg.retract_speed * cfg.dt, 0.0)
        if st.retract == 0.0:
            st.retract_then, st.target_rate = STOPPED, 1.0
