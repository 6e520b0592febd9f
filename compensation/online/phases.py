"""The phases of one corrector cycle before the setpoint is made, compiled (``online.step`` runs them
in order; the module docstring of ``online.corrector`` says what each is for). Each reads and writes
the state record ``st`` (``records.state_dtype``) under the settings ``cfg`` and says its changes of
state into ``out``."""

from __future__ import annotations

import math

import numpy as np

from ronaf.compensation.online.clock import rate_step
from ronaf.compensation.online.events import (
    S_AT_REST_PAUSED,
    S_AT_REST_RETRACT,
    S_AT_REST_STOPPED,
    S_CORRECTION_LIMIT,
    S_DRB_MOVED,
    S_FINISHED,
    S_FORCE_LIMIT,
    S_FT_FRESH,
    S_FT_REJECTED,
    S_FT_SILENT,
    S_FT_SILENT_EVER,
    S_FT_STALE_HOLD,
    S_NO_FT_YET,
    S_OPERATOR_LOST,
    S_PAUSE_REQUEST,
    S_RESUMED,
    S_RESUMED_DOWN,
    S_RESUMED_RESYNC,
    S_ROBOT_FAULT,
    S_ROBOT_FAULT_REFUSED,
    S_ROBOT_STALE,
    S_STARTED,
    S_STOP_REQUEST,
    S_TRACKER_OFF,
    S_TRACKER_ON,
    S_TRACKER_SILENT,
)
from ronaf.compensation.online.force import force_correction
from ronaf.compensation.online.records import HISTORY
from ronaf.compensation.online.statemachine import (
    FEED_HOLD,
    FINISHED,
    HOLD,
    IDLE,
    OPERATOR_LOST,
    PAUSE,
    PAUSED,
    R_CORRECTION_LIMIT,
    R_DRB_MOVED,
    R_FINISHED,
    R_FORCE_LIMIT,
    R_FT_RECOVERED,
    R_FT_STALE_FEED_HOLD,
    R_FT_STALE_HOLD,
    R_OPERATOR_LOST,
    R_PAUSE_REQUEST,
    R_RESUME_REQUEST,
    R_ROBOT_FAULT,
    R_ROBOT_STALE,
    R_STARTED,
    R_STOP_REQUEST,
    R_TRACKER_RECOVERED,
    R_TRACKER_SILENT,
    R_TRACKER_STALE,
    RESUME,
    RETRACT,
    RUNNING,
    START,
    STOP,
    STOPPED,
    event,
    feed_hold,
    holding,
    say,
    terminal,
)
from ronaf.models.jit import njit
from ronaf.models.poses import blend_pose, point_in, relative_pose

FT_STOP, FT_HOLD, FT_FRESH = 0, 1, 2  # the F/T's staleness (st.ft_state)
TOOL, PATIENT, BASE = 0, 1, 2  # the tracked bodies' slots in the input (records.BODIES)


@njit(cache=True)
def ft_verdict(st, cfg, f: np.ndarray, overrange: bool, dt_prev: float):
    """Why a new F/T force f (3,; N, sensor frame) may not be used: (0, 0, 0) when it may, else
    (code, value, value) of online.events.FT_REJECTIONS: over-range or non-finite, beyond the sensor
    range, or a jump faster than physical from the last sample taken (dt_prev s before it)."""
    fx, fy, fz = f[0], f[1], f[2]
    if overrange or not (math.isfinite(fx) and math.isfinite(fy) and math.isfinite(fz)):
        return 1, 0.0, 0.0
    biggest = max(abs(fx), abs(fy), abs(fz))
    if biggest > cfg.ft_range:
        return 2, biggest, cfg.ft_range
    if st.ft_has and dt_prev > 0:
        p = st.ft_f
        jump = math.sqrt((fx - p[0]) ** 2 + (fy - p[1]) ** 2 + (fz - p[2]) ** 2)
        if jump > cfg.max_force_rate * dt_prev + 5.0:
            return 3, jump, dt_prev * 1e3
    return 0, 0.0, 0.0


@njit(cache=True)
def phase_ft(st, cfg, inp, X_WS: np.ndarray) -> None:
    """A new F/T sample: validated, tared (the mean of the first tare_s in the air, then frozen) and
    low-pass filtered into F_W (N, W); a refused one is counted and its reason kept."""
    if not inp.has_ft or (st.ft_has and inp.ft_counter == st.ft_counter):
        return
    f = inp.ft_w[:3]
    code, v0, v1 = ft_verdict(st, cfg, f, inp.ft_over, inp.ft_t - st.ft_t if st.ft_has else 0.0)
    if code != 0:
        st.rejected[0] += 1
        st.ft_rej, st.ft_rej_v[0], st.ft_rej_v[1] = code, v0, v1
        return
    Fp = st.F_pred_W
    in_air = st.mode == IDLE or Fp[0] * Fp[0] + Fp[1] * Fp[1] + Fp[2] * Fp[2] < 0.25  # |F_pred| < 0.5 N
    if not st.tare_set:
        st.tare[:] = f
        st.tare_set, st.tare_n, st.tare_t0 = True, 1, inp.ft_t
    elif st.tare_n > 0 and in_air and inp.ft_t - st.tare_t0 < cfg.tare_s:
        for i in range(3):
            st.tare[i] += (f[i] - st.tare[i]) / (st.tare_n + 1)
        st.tare_n += 1
    else:
        st.tare_n = 0
    for i in range(3):
        F = X_WS[i, 0] * (f[0] - st.tare[0]) + X_WS[i, 1] * (f[1] - st.tare[1]) + X_WS[i, 2] * (f[2] - st.tare[2])
        st.F_W[i] += cfg.a_force * (F - st.F_W[i])
    st.ft_has, st.ft_counter, st.ft_t = True, inp.ft_counter, inp.ft_t
    st.ft_f[:] = f
    st.ft_rej = 0


RESYNC_WINDOW_S = 2.0  # s of plan time searched back for where the robot stands (a lost link: < 0.5 s)


@njit(cache=True)
def resync(st, cfg, plan, p_robot_W: np.ndarray) -> float:
    """Put the plan clock back to the row whose commanded burr centre (plus the correction the last
    setpoint carried) is nearest to ``p_robot_W``, where the measured joints put it, within
    RESYNC_WINDOW_S behind the clock: after a lost robot state the arm held where its last setpoint
    reached it, behind the clock. Returns how far back that is (m, along the commands)."""
    k0, _ = row_at(cfg, st.tau)
    P = plan.p_cmd_W
    off = st.p_cmd_W - P[k0]
    first = max(0, k0 - int(RESYNC_WINDOW_S / cfg.plan_dt))
    best, best_d = k0, np.inf
    for j in range(first, k0 + 1):
        d = 0.0
        for i in range(3):
            e = P[j, i] + off[i] - p_robot_W[i]
            d += e * e
        if d < best_d:
            best, best_d = j, d
    back = 0.0
    for j in range(best, k0):
        back += math.sqrt((P[j + 1, 0] - P[j, 0]) ** 2 + (P[j + 1, 1] - P[j, 1]) ** 2 + (P[j + 1, 2] - P[j, 2]) ** 2)
    st.tau = min(st.tau, best * cfg.plan_dt)
    return back


@njit(cache=True)
def phase_command(st, cfg, plan, out, command: int, operator_age: float, p_robot_W: np.ndarray, q_meas: np.ndarray,
                  robot_flags: int) -> None:
    """start, pause, resume, stop from the control channel; the streamer's own operator-lost (the
    heartbeat ``operator_age`` s old); the robot's controller reporting a fault (``robot_flags``,
    messages.ROBOT_FAULTS): feed hold, paused, and no start or resume while it lasts. A resume
    after the robot's state was lost or the robot stopped for a fault goes on from where the robot
    stands (``p_robot_W``, ``q_meas``: the measured joints' burr centre and joints)."""
    if robot_flags and (command == START and st.mode == IDLE or command == RESUME and st.mode == PAUSED):
        say(out, st.mode, R_ROBOT_FAULT, S_ROBOT_FAULT_REFUSED, float(robot_flags), 1.0 if command == RESUME else 0.0)
    elif command == START and st.mode == IDLE:
        if not st.ft_has:
            say(out, IDLE, R_FT_STALE_FEED_HOLD, S_NO_FT_YET)
        else:
            st.target_rate = 1.0
            event(st, out, RUNNING, R_STARTED, S_STARTED)
    elif command == PAUSE and (st.mode == RUNNING or st.mode == HOLD):
        feed_hold(st, out, PAUSED, R_PAUSE_REQUEST, S_PAUSE_REQUEST)
    elif command == RESUME and st.mode == PAUSED:
        if st.reason == R_DRB_MOVED and st.drb_set:
            st.drb_set, st.drb_avg_set, st.drb_n = False, False, 0  # re-referenced: the operator re-registered
        st.target_rate = 1.0 if st.retract <= 0.0 else 0.0  # retracted: the burr comes down first (phase_retract)
        st.after_feed_hold = PAUSED
        if st.robot_lost:
            back = resync(st, cfg, plan, p_robot_W)
            st.q[:] = q_meas
            st.robot_lost = False
            event(st, out, RUNNING, R_RESUME_REQUEST, S_RESUMED_RESYNC, back * 1e3, float(st.robot_gaps))
        elif st.retract <= 0.0:
            event(st, out, RUNNING, R_RESUME_REQUEST, S_RESUMED)
        else:
            event(st, out, RUNNING, R_RESUME_REQUEST, S_RESUMED_DOWN, st.retract * 1e3)
    elif command == STOP and not terminal(st.mode):
        feed_hold(st, out, STOPPED, R_STOP_REQUEST, S_STOP_REQUEST)
    elif command == OPERATOR_LOST and (st.mode == RUNNING or st.mode == HOLD or st.mode == FEED_HOLD) and \
            st.after_feed_hold != RETRACT:
        feed_hold(st, out, PAUSED, R_OPERATOR_LOST, S_OPERATOR_LOST, operator_age * 1e3)
    if robot_flags and (st.mode == RUNNING or st.mode == HOLD or st.mode == FEED_HOLD) and \
            st.after_feed_hold != RETRACT and st.reason != R_ROBOT_FAULT:
        feed_hold(st, out, PAUSED, R_ROBOT_FAULT, S_ROBOT_FAULT, float(robot_flags))
        if not st.robot_lost:  # it stopped where it was: the resume goes on from there
            st.robot_lost = True
            st.robot_gaps += 1


@njit(cache=True)
def ft_staleness(age: float, has: bool, cfg) -> int:
    """FT_FRESH, FT_HOLD or FT_STOP for an F/T sample of this age (s; ``has`` False: never received).
    The age counts in whole periods (rounded): a sensor on the cycle's clock gives ages of exact
    multiples of dt, where comparing the raw quotient would leave the verdict to rounding."""
    if not has:
        return FT_STOP
    cycles = age / cfg.dt
    if cycles > cfg.ft_stop_cycles + 0.5:
        return FT_STOP
    if cycles > cfg.ft_hold_cycles + 0.5:
        return FT_HOLD
    return FT_FRESH


@njit(cache=True)
def phase_staleness(st, cfg, inp, active: bool, out) -> None:
    """Stale F/T: hold the last correction, then feed hold; stale robot state: feed hold. Ages on the
    sensors' clock, in whole periods."""
    now = inp.now
    age = now - st.ft_t
    stale = ft_staleness(age, st.ft_has, cfg)
    if active:
        if stale == FT_STOP and st.mode != FEED_HOLD:
            reason = R_FT_STALE_FEED_HOLD
            if not st.ft_has and st.ft_rej == 0:
                feed_hold(st, out, PAUSED, reason, S_FT_SILENT_EVER)
            elif st.ft_rej == 0:
                feed_hold(st, out, PAUSED, reason, S_FT_SILENT, age * 1e3)
            else:
                feed_hold(st, out, PAUSED, reason, S_FT_REJECTED, age * 1e3 if st.ft_has else math.inf,
                          float(st.ft_rej), st.ft_rej_v[0], st.ft_rej_v[1])
        elif stale == FT_HOLD and st.mode == RUNNING:
            event(st, out, HOLD, R_FT_STALE_HOLD, S_FT_STALE_HOLD, age * 1e3)
        elif stale == FT_FRESH and st.mode == HOLD and st.ft_fresh_n + 1 >= cfg.ft_recover_cycles:
            event(st, out, RUNNING, R_FT_RECOVERED, S_FT_FRESH)  # fresh for a while: not back and forth
    st.ft_fresh_n = st.ft_fresh_n + 1 if stale == FT_FRESH else 0
    st.ft_state = stale
    # without fresh encoder readings the arm's pose is unknown (and, the link gone, the arm holds
    # where its last setpoint took it: robot_lost, for the resume)
    robot_old = inp.has_robot and now - inp.robot_t > (cfg.robot_stale_cycles + 0.5) * cfg.dt  # whole periods
    if robot_old and st.mode != IDLE and not terminal(st.mode) and not st.robot_lost:
        st.robot_lost = True
        st.robot_gaps += 1
    if active and robot_old and st.mode != FEED_HOLD and st.mode != RETRACT:
        feed_hold(st, out, PAUSED, R_ROBOT_STALE, S_ROBOT_STALE, (now - inp.robot_t) * 1e3)


@njit(cache=True)
def phase_force_limit(st, cfg, active: bool, out) -> float:
    """Over the force limit: feed hold, then retract (also out of a feed hold for another reason).
    Returns the filtered |F| (N)."""
    F = st.F_W
    f_norm = math.sqrt(F[0] * F[0] + F[1] * F[1] + F[2] * F[2])
    retracting = st.mode == RETRACT or st.after_feed_hold == RETRACT
    if active and f_norm > cfg.force_limit and not retracting:
        feed_hold(st, out, RETRACT, R_FORCE_LIMIT, S_FORCE_LIMIT, f_norm, cfg.force_limit)
        st.after_feed_hold = RETRACT
    return f_norm


@njit(cache=True)
def row_at(cfg, tau: float):
    """(k, w): plan time tau (s) lies between rows k and k + 1, at fraction w in [0, 1]."""
    x = tau / cfg.plan_dt
    k = min(int(x), cfg.n_rows - 2)
    return k, min(max(x - k, 0.0), 1.0)


@njit(cache=True)
def phase_feed_override(st, cfg, F_ahead: np.ndarray, f_norm: float) -> None:
    """Force-based feed override: where the true force exceeds what the plan was limited to, slow the
    plan down (the force falls with the feed as v^e); recover toward full feed below it. Ahead, the
    plan's force over the look-ahead times the learnt scale, so an entry into a full-width cut is met
    slowed down rather than caught after the force has risen."""
    if not (cfg.feed_override and (st.mode == RUNNING or st.mode == HOLD) and st.target_rate > 0.0):
        return
    e = cfg.exponent
    want = 1.0 if f_norm < 1e-6 else min(1.0, max(st.rate, 1e-3) * (cfg.force_target / f_norm) ** (1.0 / e))
    k0, _ = row_at(cfg, st.tau)
    ahead = F_ahead[k0] * max(st.force_scale, st.force_scale_slow)
    lead = cfg.override_lookahead_margin * cfg.force_target  # the learnt scale is an average
    if ahead > lead:
        want = min(want, (lead / ahead) ** (1.0 / e))
    b = cfg.dt / (cfg.override_filter_s + cfg.dt)
    st.override = min(max(st.override + b * (want - st.override), cfg.override_min), 1.0)
    st.target_rate = st.override


@njit(cache=True)
def advance_clock(st, cfg, accel: float, jerk: float) -> None:
    """One period of the plan clock: rate toward target_rate (jerk limited), tau on by rate dt."""
    if not (st.rate == st.target_rate and st.rate_acc == 0.0):  # at the target rate, at rest: most cycles
        v, a = rate_step(st.rate, st.rate_acc, st.target_rate, accel, jerk, cfg.dt)
        st.rate, st.rate_acc = min(max(v, 0.0), 1.0), a
    st.tau = min(st.tau + st.rate * cfg.dt, cfg.duration)


@njit(cache=True)
def phase_plan_time(st, cfg, out):
    """Plan time tau at the (jerk-limited) rate; a feed hold that has come to rest moves on to what it
    was for; the end of the plan finishes. Returns (k, w): tau between rows k, k + 1."""
    if st.mode != IDLE and st.mode != STOPPED and st.mode != FINISHED:
        if st.mode == RETRACT and st.retract_then == PAUSED:  # out of a breakthrough: stopped within ~30 ms
            advance_clock(st, cfg, cfg.stop_accel, cfg.stop_jerk)
        else:
            advance_clock(st, cfg, cfg.feed_accel, cfg.feed_jerk)
    if st.mode == FEED_HOLD and st.rate <= 1e-9:
        st.rate = st.rate_acc = 0.0
        nxt = st.after_feed_hold
        code = S_AT_REST_RETRACT if nxt == RETRACT else (S_AT_REST_PAUSED if nxt == PAUSED else S_AT_REST_STOPPED)
        event(st, out, nxt, st.reason, code)
    k, w = row_at(cfg, st.tau)
    st.index = k + (1 if w > 0.5 else 0)
    if st.tau >= cfg.duration - 1e-12 and (st.mode == RUNNING or st.mode == HOLD):
        event(st, out, FINISHED, R_FINISHED, S_FINISHED)
    return k, w


@njit(cache=True)
def pose_of(p: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """The 4x4 pose of a position p (m) and a unit quaternion (w, x, y, z), as messages.TrackerPose.X."""
    w, x, y, z = quat[0], quat[1], quat[2], quat[3]
    X = np.eye(4)
    X[0, 0], X[0, 1], X[0, 2] = 1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)
    X[1, 0], X[1, 1], X[1, 2] = 2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)
    X[2, 0], X[2, 1], X[2, 2] = 2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)
    X[0, 3], X[1, 3], X[2, 3] = p[0], p[1], p[2]
    return X


@njit(cache=True)
def phase_drb(st, cfg, inp, active: bool, out) -> None:
    """A new frame of the patient reference relative to the base reference: averaged over
    ~drb_filter_s (the base DRB is half a metre from the patient's, so the tracker's rotation noise
    alone moves their relative position by ~0.25 mm per frame), the reference taken after
    drb_reference_frames, then checked: moved beyond the limits -> feed hold, paused."""
    if not (inp.has_tr[PATIENT] and inp.has_tr[BASE] and inp.tr_visible[PATIENT] and inp.tr_visible[BASE]):
        return
    if inp.tr_frame[PATIENT] == st.drb_frames[0] and inp.tr_frame[BASE] == st.drb_frames[1]:
        return
    st.drb_frames[0], st.drb_frames[1] = inp.tr_frame[PATIENT], inp.tr_frame[BASE]
    X_BD = relative_pose(pose_of(inp.tr_p[BASE], inp.tr_quat[BASE]), pose_of(inp.tr_p[PATIENT], inp.tr_quat[PATIENT]))
    if not st.drb_avg_set:
        st.drb_avg[:, :] = X_BD
        st.drb_avg_set, st.drb_n = True, 1
    else:
        a = max(1.0 / (st.drb_n + 1), cfg.tracker_period / (cfg.drb_filter_s + cfg.tracker_period))
        st.drb_avg[:, :] = blend_pose(st.drb_avg.copy(), X_BD, a)
        st.drb_n += 1
    if not st.drb_set and st.drb_n >= cfg.drb_reference_frames:
        st.drb_ref[:, :] = st.drb_avg
        st.drb_set = True
    elif st.drb_set and active and st.mode != FEED_HOLD and st.mode != RETRACT:
        A, B = st.drb_ref, st.drb_avg
        dx, dy, dz = B[0, 3] - A[0, 3], B[1, 3] - A[1, 3], B[2, 3] - A[2, 3]
        d = math.sqrt(dx * dx + dy * dy + dz * dz)
        tr = 0.0
        for r in range(3):
            for c in range(3):
                tr += A[r, c] * B[r, c]
        ang = math.acos(min(max((tr - 1.0) / 2.0, -1.0), 1.0))
        if d > cfg.drb_translation or ang > cfg.drb_rotation:
            feed_hold(st, out, PAUSED, R_DRB_MOVED, S_DRB_MOVED, d * 1e3, math.degrees(ang))


@njit(cache=True)
def _nearest_slot(t: np.ndarray, t0: float) -> int:
    best, k = np.inf, 0
    for i in range(t.shape[0]):
        d = abs(t[i] - t0)
        if d < best:
            best, k = d, i
    return k


@njit(cache=True)
def unseen_tool_deflection(cfg, X_DM: np.ndarray, F_W: np.ndarray, p_IT: np.ndarray) -> None:
    """Add to the tracked burr centre p_IT (m, I) what the marker does not see: the tool's compliance
    across its axis (cfg.unseen_c, m/N) times the measured force F_W (N, W), the axis (z of T) as
    the tracked marker puts it in I (X_ID X_DM X_MT)."""
    a = np.zeros(3)
    for r in range(3):
        for k in range(3):
            for m in range(3):
                a[r] += cfg.X_ID[r, k] * X_DM[k, m] * cfg.X_MT[m, 2]
    F = np.zeros(3)
    for r in range(3):
        for k in range(3):
            F[r] += cfg.X_WI[k, r] * F_W[k]  # R_WI^T F
    along = F[0] * a[0] + F[1] * a[1] + F[2] * a[2]
    for r in range(3):
        p_IT[r] += cfg.unseen_c * (F[r] - along * a[r])


@njit(cache=True)
def phase_tracker(st, cfg, inp, active: bool, p_est_I: np.ndarray, out) -> None:
    """The patient reference's moved check, and the tracker's frame loop: the tracked burr centre in
    the patient's implant frame (via the patient DRB) against the robot's own estimate of it
    (measured joints plus the deflection under the measured force) in the registered frame, matched
    at the frame's capture time (a history of the estimates); a slow first-order loop on that error,
    rate limited; off while the tracker is stale."""
    phase_drb(st, cfg, inp, active, out)
    if cfg.tracking and active and st.mode != FEED_HOLD and st.mode != RETRACT:
        newest, heard = -np.inf, False  # the newest frame of any body, visible or not
        for b in range(inp.has_tr.shape[0]):
            if inp.has_tr[b]:
                heard = True
                newest = max(newest, inp.tr_t[b])
        if heard and inp.now - newest > (cfg.tracker_silent_cycles + 0.5) * cfg.dt:
            feed_hold(st, out, PAUSED, R_TRACKER_SILENT, S_TRACKER_SILENT, (inp.now - newest) * 1e3)
    if cfg.tracking:
        tool_ok = inp.has_tr[TOOL] and inp.tr_visible[TOOL]
        pat_ok = inp.has_tr[PATIENT] and inp.tr_visible[PATIENT]
        fresh = tool_ok and pat_ok and \
            inp.now - min(inp.tr_t[TOOL], inp.tr_t[PATIENT]) <= cfg.tracker_period * cfg.tracker_stale_periods
        if active:
            if fresh != st.tracker_on:
                st.tracker_on = fresh
                if fresh:
                    say(out, st.mode, R_TRACKER_RECOVERED, S_TRACKER_ON)
                else:
                    say(out, st.mode, R_TRACKER_STALE, S_TRACKER_OFF)
            if fresh and inp.tr_frame[TOOL] != st.tracker_frame:
                st.tracker_frame = inp.tr_frame[TOOL]
                X_DM = relative_pose(pose_of(inp.tr_p[PATIENT], inp.tr_quat[PATIENT]), pose_of(inp.tr_p[TOOL], inp.tr_quat[TOOL]))
                p_IT = point_in(cfg.X_ID, X_DM, cfg.X_MT)  # X_ID X_DO X_OM X_MT
                if cfg.unseen_c > 0.0:
                    unseen_tool_deflection(cfg, X_DM, st.F_W, p_IT)
                est = p_est_I if st.hist_n == 0 else st.hist_p[_nearest_slot(st.hist_t, inp.tr_t[TOOL])]
                b = min(1.0, cfg.tracker_gain * cfg.tracker_period)
                d = np.empty(3)
                for r in range(3):
                    e = 0.0
                    for c in range(3):
                        e += cfg.X_WI[r, c] * (est[c] - p_IT[c])
                    d[r] = b * (e - st.corr_tracker[r])  # desired - current
                n = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
                step = cfg.max_correction_rate * cfg.tracker_period
                for r in range(3):
                    st.corr_tracker[r] += d[r] if n <= step else d[r] * (step / n)
    i = st.hist_n % HISTORY
    st.hist_t[i] = inp.now
    st.hist_p[i, :] = p_est_I
    st.hist_n += 1


@njit(cache=True)
def phase_force_correction(st, cfg, plan, k: int, w: float, C_meas: np.ndarray, feed_factor: float):
    """The online force correction (online.force.force_correction; held while the F/T is stale).
    Returns (p_cmd, F_pred, unload, corr) in W (m, N)."""
    fresh_running = st.ft_state == FT_FRESH and st.mode == RUNNING
    rows = (plan.p_I, plan.p_cmd_W, plan.F_W, plan.u_W, cfg.X_WI[:3, :3].copy(), cfg.X_WI[:3, 3].copy())
    gains = (cfg.a_force, cfg.min_sq, cfg.b_fast, cfg.b_slow, cfg.force_mode, bool(cfg.along_min), cfg.max_step,
             cfg.release_factor, cfg.measured_gain, cfg.lateral_gain)
    learnt = (st.scale_num, st.scale_den, st.slow_num, st.slow_den, st.force_scale, st.force_scale_slow)
    Ff, p_cmd, F_pred, cf, unload, corr, lt, lat = force_correction(
        rows, k, w, C_meas, st.F_W.copy(), st.F_pred_W.copy(), st.corr_force.copy(), st.corr_tracker.copy(), feed_factor,
        fresh_running, gains, learnt, st.corr_lateral.copy())
    st.F_pred_W[:] = Ff
    st.corr_force[:] = cf
    st.corr_lateral[:] = lat
    st.scale_num, st.scale_den, st.slow_num, st.slow_den, st.force_scale, st.force_scale_slow = lt
    return p_cmd, F_pred, unload, corr


@njit(cache=True)
def phase_correction_limit(st, cfg, corr: np.ndarray, out) -> None:
    """The online correction beyond max_correction stops the stream (a retract runs to its end)."""
    n = math.sqrt(corr[0] * corr[0] + corr[1] * corr[1] + corr[2] * corr[2])
    if n > cfg.max_correction and not terminal(st.mode) and not (st.mode == RETRACT or st.after_feed_hold == RETRACT):
        event(st, out, STOPPED, R_CORRECTION_LIMIT, S_CORRECTION_LIMIT, n * 1e3, cfg.max_correction * 1e3)


@njit(cache=True)
def feed_factor_of(st, cfg) -> float:
    """The force's fraction at the current feed (force ~ feed^e); 1 while the last setpoint is held."""
    return st.rate ** cfg.exponent if not holding(st.mode) else 1.0
