"""The typed records the compiled corrector step reads and writes (numpy structured arrays of one
element, SI, frames in the names): what it remembers (``state_dtype``), how it is set up
(``config_dtype``), one cycle's samples and command (``input_dtype``) and what the cycle sends and
says (``output_dtype``). The plan's per-row arrays travel beside them in ``PlanArrays``.

The Python side (``online.corrector.Corrector``) builds them once per run and fills the input each
cycle; the dry run's compiled lockstep fills it in compiled code. One step, either way.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from ronaf.compensation.online.envelope import EnvelopeGrid

BODIES = ("tool", "patient", "base")  # the tracked bodies the corrector reads, in the input's order
HISTORY = 256  # cycles of robot estimates kept (1 s at 4 ms: tracker latency is tens of ms)
MAX_EVENTS = 8  # state changes one cycle may say
EVENT_VALUES = 7  # numbers an event carries for its text (online.events)
MAX_BREACHES = 64  # breakthrough regions one run keeps
REJECTED = ("ft", "envelope_clamp", "unloaded_guard")  # what the corrector counts as refused (state.rejected)


def state_dtype(nq: int) -> np.dtype:
    """What the corrector remembers between cycles (``online.step``'s phases say what each is)."""
    return np.dtype([
        ("mode", "i8"), ("reason", "i8"), ("after_feed_hold", "i8"), ("retract_then", "i8"),
        ("tau", "f8"), ("rate", "f8"), ("rate_acc", "f8"), ("target_rate", "f8"),
        ("q", "f8", (nq,)), ("p_cmd_W", "f8", (3,)), ("p_est_I", "f8", (3,)), ("index", "i8"),
        # the F/T zero (N, sensor frame) and the last sample taken; why the newest was refused (code, values)
        ("tare", "f8", (3,)), ("tare_set", "u1"), ("tare_n", "i8"), ("tare_t0", "f8"),
        ("ft_has", "u1"), ("ft_counter", "i8"), ("ft_t", "f8"), ("ft_f", "f8", (3,)),
        ("ft_rej", "i8"), ("ft_rej_v", "f8", (2,)), ("ft_state", "i8"), ("ft_fresh_n", "i8"),
        # the robot's state went stale during the run (the link may be gone: the robot may have held
        # where it was); how often that happened
        ("robot_lost", "u1"), ("robot_gaps", "i8"),
        ("F_W", "f8", (3,)), ("F_pred_W", "f8", (3,)),
        ("force_scale", "f8"), ("override", "f8"), ("scale_num", "f8"), ("scale_den", "f8"),
        ("force_scale_slow", "f8"), ("slow_num", "f8"), ("slow_den", "f8"),
        ("corr_force", "f8", (3,)), ("corr_tracker", "f8", (3,)), ("corr_lateral", "f8", (3,)), ("retract", "f8"),
        ("tracker_on", "u1"), ("tracker_frame", "i8"),
        # the patient reference against the base reference: averaged, and the reference to check it by
        ("drb_set", "u1"), ("drb_ref", "f8", (4, 4)), ("drb_frames", "i8", (2,)), ("drb_avg", "f8", (4, 4)),
        ("drb_avg_set", "u1"), ("drb_n", "i8"),
        ("rejected", "i8", (len(REJECTED),)),
        ("hist_t", "f8", (HISTORY,)), ("hist_p", "f8", (HISTORY, 3)), ("hist_n", "i8"),
        ("clamped", "u1"), ("breakthroughs", "i8"), ("n_breaches", "i8"), ("breaches", "f8", (MAX_BREACHES, 4)),
        # the breakthrough detector (online.breakthrough)
        ("det_engaged", "f8"), ("det_baseline", "f8"), ("det_g", "f8"), ("det_index", "f8"), ("det_soft_n", "i8"),
        ("error", "i8"),  # an internal error of the cycle (online.statemachine.ERRORS), 0: none
    ], align=True)


def config_dtype(nq: int) -> np.dtype:
    """How the corrector is set up: the safety limits, the plan's frame, the compensation model, the
    IK, the gains, the breakthrough detector (CorrectorConfig and SafetyLimits, in SI)."""
    return np.dtype([
        # limits
        ("dt", "f8"), ("ft_hold_cycles", "f8"), ("ft_stop_cycles", "f8"), ("ft_recover_cycles", "f8"), ("tracker_period", "f8"),
        ("tracker_stale_periods", "f8"), ("max_correction", "f8"), ("max_correction_rate", "f8"),
        ("envelope_margin", "f8"), ("force_limit", "f8"), ("ft_range", "f8"), ("max_force_rate", "f8"),
        ("retract_distance", "f8"), ("retract_speed", "f8"), ("drb_translation", "f8"), ("drb_rotation", "f8"),
        ("robot_stale_cycles", "f8"), ("tracker_silent_cycles", "f8"), ("unloaded_margin", "f8"),  # NaN: off
        # the plan's frame and timing, the tool
        ("X_WI", "f8", (4, 4)), ("X_IW", "f8", (4, 4)), ("z_W", "f8", (3,)), ("duration", "f8"), ("plan_dt", "f8"),
        ("n_rows", "i8"), ("tool_radius", "f8"),
        # the compliance model: C_W = scale (Jv diag(inv_kq) Jv^T + R_WT C_T R_WT^T)
        ("inv_kq", "f8", (nq,)), ("C_T", "f8", (3, 3)), ("c_scale", "f8"),
        # the robot's chain and the streaming IK (precomp.ik)
        ("M", "f8", (nq, 4, 4)), ("X_NS", "f8", (4, 4)), ("X_NT", "f8", (4, 4)), ("q_ref", "f8", (nq,)),
        ("q_min", "f8", (nq,)), ("q_max", "f8", (nq,)), ("v_max", "f8", (nq,)), ("w_position", "f8"), ("w_axis", "f8"),
        ("w_reg", "f8"), ("w_posture", "f8"), ("limit_margin", "f8"), ("ik_dt", "f8"),
        # the tracker loop
        ("tracking", "u1"), ("X_MT", "f8", (4, 4)), ("X_ID", "f8", (4, 4)), ("tracker_gain", "f8"), ("unseen_c", "f8"),
        ("drb_filter_s", "f8"), ("drb_reference_frames", "i8"),
        # the force correction (online.force.ForceGains) and the filters
        ("a_force", "f8"), ("min_sq", "f8"), ("b_fast", "f8"), ("b_slow", "f8"), ("force_mode", "i8"),
        ("along_min", "u1"), ("max_step", "f8"), ("release_factor", "f8"), ("measured_gain", "f8"),
        ("lateral_gain", "f8"), ("tare_s", "f8"), ("exponent", "f8"),
        # the plan clock and the feed override
        ("feed_accel", "f8"), ("feed_jerk", "f8"), ("stop_accel", "f8"), ("stop_jerk", "f8"),
        ("feed_override", "u1"), ("force_target", "f8"), ("override_filter_s", "f8"),
        ("override_lookahead_margin", "f8"), ("override_min", "f8"),
        # the breakthrough detector and the region it excludes (online.breakthrough.BreakthroughConfig)
        ("bt_enabled", "u1"), ("bt_min_force", "f8"), ("bt_settle_s", "f8"), ("bt_baseline_s", "f8"), ("bt_drift", "f8"),
        ("bt_threshold", "f8"), ("bt_soft_index", "f8"), ("bt_soft_cycles", "i8"), ("bt_exclude_radius", "f8"),
        ("bt_clearance", "f8"), ("bt_lift_speed", "f8"),
    ], align=True)


def input_dtype(nq: int) -> np.dtype:
    """One cycle's inputs: the time (s, the sensors' clock), a control command (0 none, else
    messages.Command or statemachine.OPERATOR_LOST, with the age of the operator's heartbeat, s),
    the newest F/T sample, robot state (with its fault flags) and frame of each tracked body (``BODIES``; quat w, x, y, z),
    each with ``has_*`` False where there is none."""
    nb = len(BODIES)
    return np.dtype([
        ("now", "f8"), ("command", "i8"), ("operator_age", "f8"),
        ("has_ft", "u1"), ("ft_counter", "i8"), ("ft_t", "f8"), ("ft_over", "u1"), ("ft_w", "f8", (6,)),
        ("has_robot", "u1"), ("robot_t", "f8"), ("robot_q", "f8", (nq,)), ("robot_flags", "i8"),
        ("has_tr", "u1", (nb,)), ("tr_t", "f8", (nb,)), ("tr_frame", "i8", (nb,)), ("tr_visible", "u1", (nb,)),
        ("tr_p", "f8", (nb, 3)), ("tr_quat", "f8", (nb, 4)),
    ], align=True)


def output_dtype(nq: int) -> np.dtype:
    """What one cycle sends and says: the joint setpoint q (rad; the last one again while holding),
    the commanded burr p_cmd_W (m), the plan row, the state, whether the setpoint may be sent
    (False: refused by the envelope), and the state changes: each (state, reason, event code,
    EVENT_VALUES numbers for its text)."""
    return np.dtype([
        ("q", "f8", (nq,)), ("p_cmd_W", "f8", (3,)), ("index", "i8"), ("mode", "i8"), ("sent", "u1"),
        ("n_events", "i8"), ("ev", "f8", (MAX_EVENTS, 3 + EVENT_VALUES)),
    ], align=True)


class PlanArrays(NamedTuple):
    """The plan as the step reads it, per row: planned burr centres p_I (n, 3; m, I), commands
    p_cmd_W (n, 3; m, W), predicted forces F_W (n, 3; N, W), feed directions u_W (n - 1, 3; W, zero
    where the plan stands still), the largest planned |F| over the feed override's look-ahead
    F_ahead (n,; N), where the breakthrough detector may watch (n,), the lift over excluded regions
    (n,; m, along the tool axis); the envelope's grid; the local map's grids (online.localmap) and
    its origin and cell (m); map_tm the surface's tile grid (models.milling.tile_max); map_last the
    last ball the map was lowered under."""

    p_I: np.ndarray
    p_cmd_W: np.ndarray
    F_W: np.ndarray
    u_W: np.ndarray
    F_ahead: np.ndarray
    watch: np.ndarray
    lift: np.ndarray
    envelope: EnvelopeGrid
    map_h: np.ndarray
    map_tm: np.ndarray
    map_force: np.ndarray
    map_index: np.ndarray
    map_breach: np.ndarray
    map_changed: np.ndarray
    map_grid: np.ndarray  # x0, y0, res (m)
    map_last: np.ndarray  # the ball the surface was lowered under last (x, y, z, r; m; online.localmap.map_ball)
