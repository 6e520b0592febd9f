"""One corrector cycle, compiled whole: ``corrector_step`` (the phases in order, then the envelope and
one IK QP step) and ``corrector_fault`` (the safe state after an internal error). The streamer calls
them through ``online.corrector.Corrector``, the dry run's lockstep from its own compiled loop: one
implementation for both."""

from __future__ import annotations

import math

import numpy as np

from ronaf.compensation.online.envelope import judge, pull_within
from ronaf.compensation.online.events import S_ENVELOPE, S_ENVELOPE_CLAMP, S_ENVELOPE_CLEAR, S_FAULT
from ronaf.compensation.online.navigation import lift_at, phase_map, phase_retract
from ronaf.compensation.online.phases import (
    FT_STOP,
    feed_factor_of,
    phase_command,
    phase_correction_limit,
    phase_feed_override,
    phase_force_correction,
    phase_force_limit,
    phase_ft,
    phase_plan_time,
    phase_staleness,
    phase_tracker,
)
from ronaf.compensation.online.statemachine import (
    ERR_IK,
    FEED_HOLD,
    HOLD,
    PAUSED,
    R_ENVELOPE,
    R_ENVELOPE_CLAMP,
    R_INTERNAL_ERROR,
    RETRACT,
    RUNNING,
    STOPPED,
    event,
    holding,
    say,
    terminal,
)
from ronaf.compensation.precomp.ik import ik_stream_step_solved
from ronaf.models.chain import chain_fk_jacobian
from ronaf.models.jit import njit
from ronaf.models.stiffness import joint_compliance

FAULT_RETRACT, FAULT_FEED_HOLD, FAULT_STOPPED = 0, 1, 2  # what a fault leads to (the FAULT event's first value)


@njit(cache=True)
def compliance(cfg, X_WT: np.ndarray, J: np.ndarray) -> np.ndarray:
    """The model's C_W (3x3, m/N) at the burr pose X_WT with Jacobian J (records.config_dtype)."""
    C = joint_compliance(X_WT, J, cfg.inv_kq.copy(), cfg.C_T.copy())
    if cfg.c_scale != 1.0:
        C *= cfg.c_scale
    return C


@njit(cache=True)
def _mv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    out = np.empty(3)
    for i in range(3):
        out[i] = A[i, 0] * x[0] + A[i, 1] * x[1] + A[i, 2] * x[2]
    return out


@njit(cache=True)
def _emit(st, out, sent: bool) -> None:
    """The cycle's setpoint: the state's (the last one sent, or the new one)."""
    out.q[:] = st.q
    out.p_cmd_W[:] = st.p_cmd_W
    out.index, out.mode, out.sent = st.index, st.mode, sent


@njit(cache=True)
def envelope_clamp(st, cfg, plan, plan_target: np.ndarray, target: np.ndarray, deflection: np.ndarray,
                   plan_deflection: np.ndarray, k: int, lift: float, out):
    """The envelope check of one cycle (online.envelope.judge): (the setpoint to send, whether it may
    be sent). The plan's own setpoint outside: refused, the stream stops (Reason.ENVELOPE). The online
    correction beyond the margin: scaled back, counted in rejected[1] and said once per episode."""
    online = target - plan_target
    keep, dist = judge(plan.envelope, cfg.X_IW, plan_target, online, deflection, plan_deflection, lift, k)
    margin_mm = cfg.envelope_margin * 1e3
    if keep == 1.0:
        if st.clamped:
            st.clamped = False
            say(out, st.mode, R_ENVELOPE_CLAMP, S_ENVELOPE_CLEAR)
        return target, True
    if keep < 0.0:
        event(st, out, STOPPED, R_ENVELOPE, S_ENVELOPE, dist * 1e3, margin_mm)
        return target, False
    st.rejected[1] += 1
    if not st.clamped:
        st.clamped = True
        n = math.sqrt(online[0] * online[0] + online[1] * online[1] + online[2] * online[2])
        say(out, st.mode, R_ENVELOPE_CLAMP, S_ENVELOPE_CLAMP, n * 1e3, keep, margin_mm)
    return plan_target + keep * online, True


@njit(cache=True)
def unloaded_pull(st, cfg, plan, p_W: np.ndarray, k: int) -> np.ndarray:
    """SafetyLimits.unloaded_margin: the move (m, W) that keeps p_W, where the command would put the
    unloaded burr, within the margin of a planned centre; zero where it already is (counted in
    rejected[2] when it is not)."""
    X = cfg.X_IW
    p_I = np.empty(3)
    for r in range(3):
        p_I[r] = X[r, 0] * p_W[0] + X[r, 1] * p_W[1] + X[r, 2] * p_W[2] + X[r, 3]
    moved, q = pull_within(plan.envelope, p_I, cfg.unloaded_margin, k)
    if not moved:
        return np.zeros(3)
    st.rejected[2] += 1
    return _mv(cfg.X_WI[:3, :3].copy(), q - p_I)


@njit(cache=True)
def corrector_step(state: np.ndarray, config: np.ndarray, plan, inp: np.ndarray, out: np.ndarray) -> int:
    """``cycle`` on the one-element record arrays the Python side keeps (records.*_dtype): a record
    array crosses into compiled code in a microsecond, a bare record in ten."""
    return cycle(state[0], config[0], plan, inp[0], out[0])


@njit(cache=True)
def fault(state: np.ndarray, config: np.ndarray, out: np.ndarray, error: int) -> None:
    """``corrector_fault`` on the one-element record arrays."""
    corrector_fault(state[0], config[0], out[0], error)


@njit(cache=True)
def cycle(st, cfg, plan, inp, out) -> int:
    """One cycle at inp.now (s, the sensors' clock) with the cycle's samples and command: the phases of
    online.phases and online.navigation in order, then the setpoint (the plan's own at the current
    feed, lifted by a retract, plus the online correction) through the envelope and one warm-started
    IK QP step. Writes ``out``; returns 0, or an internal error (statemachine.ERRORS) after which the
    caller runs ``corrector_fault`` instead of sending."""
    out.n_events = 0
    st.error = 0
    q_meas = inp.robot_q.copy() if inp.has_robot else st.q.copy()
    X_WS, X_meas, J_meas = chain_fk_jacobian(q_meas, cfg.M, cfg.X_NS, cfg.X_NT)  # one kinematics pass
    C_meas = compliance(cfg, X_meas, J_meas)
    phase_ft(st, cfg, inp, X_WS)
    # the robot's own estimate of where the burr is (registered I): measured joints plus the deflection
    dfl = _mv(C_meas, st.F_W)
    for r in range(3):
        acc = cfg.X_IW[r, 3]
        for c in range(3):
            acc += cfg.X_IW[r, c] * (X_meas[c, 3] + dfl[c])
        st.p_est_I[r] = acc
    p_est_I = st.p_est_I.copy()
    phase_command(st, cfg, plan, out, inp.command, inp.operator_age, X_meas[:3, 3].copy(), q_meas,
                  inp.robot_flags if inp.has_robot else 0)
    active = not holding(st.mode)
    phase_staleness(st, cfg, inp, active, out)
    if st.robot_lost and st.mode == PAUSED and inp.has_robot and \
            inp.now - inp.robot_t <= (cfg.robot_stale_cycles + 0.5) * cfg.dt:
        st.q[:] = q_meas  # paused where the robot stands, so its controller takes the setpoint again
    f_norm = phase_force_limit(st, cfg, active, out)
    phase_feed_override(st, cfg, plan.F_ahead, f_norm)
    k, w = phase_plan_time(st, cfg, out)
    phase_tracker(st, cfg, inp, active, p_est_I, out)
    feed_factor = feed_factor_of(st, cfg)
    p_cmd, F_pred, unload, corr = phase_force_correction(st, cfg, plan, k, w, C_meas, feed_factor)
    phase_map(st, cfg, plan, k, p_est_I, feed_factor, out)
    phase_correction_limit(st, cfg, corr, out)
    phase_retract(st, cfg, out)
    if st.error:
        return st.error
    if holding(st.mode):  # hold the last setpoint
        _emit(st, out, True)
        return 0
    up = st.retract + lift_at(st, cfg, plan)
    plan_target = p_cmd + unload + up * cfg.z_W
    target = plan_target + corr
    if not math.isnan(cfg.unloaded_margin):  # a clamp on the lead, not a correction: outside the correction limit
        target = target + unloaded_pull(st, cfg, plan, p_cmd + unload + st.corr_force, k)
    # where the burr is expected to end up (measured force, or the predicted one)
    F_est = st.F_W.copy() if st.ft_state != FT_STOP else F_pred
    target, ok = envelope_clamp(st, cfg, plan, plan_target, target, _mv(C_meas, F_est), _mv(C_meas, feed_factor * F_pred), k,
                                up, out)
    if st.error:
        return st.error
    if not ok:
        _emit(st, out, False)
        return 0
    dq, solved = ik_stream_step_solved(st.q.copy(), cfg.M, cfg.X_NS, cfg.X_NT, target, cfg.z_W.copy(), cfg.q_ref.copy(),
                                       cfg.w_position, cfg.w_axis, cfg.w_reg, cfg.w_posture, cfg.q_min.copy(),
                                       cfg.q_max.copy(), cfg.limit_margin, cfg.v_max.copy(), cfg.ik_dt)
    if not solved:
        st.error = ERR_IK
        return st.error
    for i in range(dq.shape[0]):
        st.q[i] += dq[i]
    st.p_cmd_W[:] = target
    _emit(st, out, True)
    return 0


@njit(cache=True)
def corrector_fault(st, cfg, out, error: int) -> None:
    """The cycle raised or met an internal error (``error``: its code, 0 for one the caller names):
    go to a safe state, and send the last setpoint again (the controller holds still and sees no
    gap). Running (or holding): feed hold on the path, then stopped (Reason.INTERNAL_ERROR), or
    retract along the tool axis where the filtered force is over the limit; the following cycles run
    that feed hold. Already in that feed hold or retract, or idle or paused: stopped at once. The
    FAULT event's values: what it leads to (FAULT_*), the error's code."""
    out.n_events = 0
    st.error = 0
    F = st.F_W
    over = math.sqrt(F[0] * F[0] + F[1] * F[1] + F[2] * F[2]) > cfg.force_limit
    reason = R_INTERNAL_ERROR
    if st.mode == RUNNING or st.mode == HOLD or ((st.mode == FEED_HOLD or st.mode == RETRACT) and st.reason != reason):
        st.target_rate = 0.0
        if st.mode == RETRACT or st.after_feed_hold == RETRACT or over:
            st.after_feed_hold = RETRACT
            event(st, out, RETRACT if st.mode == RETRACT else FEED_HOLD, reason, S_FAULT, float(FAULT_RETRACT), float(error))
        else:
            st.after_feed_hold = STOPPED
            event(st, out, FEED_HOLD, reason, S_FAULT, float(FAULT_FEED_HOLD), float(error))
    elif not terminal(st.mode):
        event(st, out, STOPPED, reason, S_FAULT, float(FAULT_STOPPED), float(error))
    st.error = 0
    _emit(st, out, True)
