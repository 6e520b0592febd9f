"""The per-cycle corrector: planned (pre-compensated) setpoint + online corrections -> joint setpoint.

Each cycle (period dt) ``Corrector.step`` takes the latest F/T, tracker and robot samples and an
optional control command, and returns the joint setpoint to send and any state changes. Everything
it remembers is in ``Corrector.state``; it never sleeps, reads a clock or touches the network, so
the service, the dry run, the tests and the benchmarks drive the same code.

Per cycle:
1. Plan time tau advances at rate r in [0, 1], smoothed by ruckig (velocity interface, jerk
   limited): r -> 0 is a feed hold, a controlled stop on the path; r -> 1 runs. While running,
   a feed override lowers r where the measured force exceeds the force the plan was limited to
   (the paper's force-based speed control, online: force ~ feed^e).
2. Force correction (held while the F/T is stale), one of two kinds ("scale" by default):
   "measured" (the paper's): the measured force (tared at start, low-pass filtered, in W) instead of the
   predicted one: delta_F = (p_plan - p_cmd) - C(q) F_meas, i.e. -C (F_meas - F_pred) for a
   pre-compensated plan and -C F_meas (the paper) for an uncompensated one; across the feed only,
   rate limited. "scale": learn s = measured over predicted force (least squares with forgetting,
   where the plan predicts a cut) and sit at p_plan - s C(q) F_pred: a feed-forward with the plan's
   timing, in full, that does not chase the force its own correction causes (a burr pushed into
   the wall cuts more); only its magnitude is bounded. Along the planned feed the lead is scaled by
   the smaller of the fast ratio and its slow average (``along_feed_scale = "min"``): the bone only
   resists a burr moving into it, so a lead along the feed beyond the true deflection is not taken
   back by the cut. Where the feed stops or the burr breaks out of the stock, the burr springs
   forward by the excess and stays there; a fast ratio that spikes where a link meets more stock
   than planned would leave it ahead of the plan, in the wall the link ends at. "measured" is a
   positive feedback wherever the force comes from the burr's own motion into the stock: the bone
   pushes back on a burr driven into the wall, the correction drives it further in. On the
   simulated bone it runs into the force limit within seconds on a pre-compensated plan, so it is
   not the default.
3. Tracker correction: a slow first-order loop (gain tracker_gain, 1/s) on the frame error, the
   tracked burr centre in the patient's implant frame (via the patient DRB) against the robot's
   own estimate of it (measured joints plus the deflection under the measured force) in the
   registered frame, matched at the frame's capture time. It corrects patient drift and
   registration error but not the force errors, which both see alike; off while the tracker is stale.
4. The measured-force correction and the tracker loop are rate limited (the scale feed-forward, like
   the plan's own compensation, is not); their sum beyond max_correction stops the stream.
5. Envelope: the expected burr centre must stay within the margin of a planned centre. An online
   correction that would take it beyond is clamped to the margin (counted, and said on the status);
   only a plan setpoint that is itself outside (without correction) is refused and stops the stream.
   The force limit is judged before it: over the limit the stream always feed-holds and retracts.
6. One warm-started IK QP step from the last setpoint to the corrected target.

An exception inside a cycle (``fault``) puts the stream into a safe state instead: feed hold, then
stopped (retract where the force is over the limit), with Reason.INTERNAL_ERROR; a second one while
that feed hold runs stops it at once, holding the last setpoint sent.
"""

from __future__ import annotations

import math

import numpy as np

from ronaf.compensation.precomp.ik import DifferentialIK, IKParams
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.online.safety import DRBMonitor, Envelope, Reason, ft_sample_ok, ft_staleness, limit_rate, tracker_fresh
from ronaf.compensation.online.messages import (HOLDING, TERMINAL, TRANSITIONS, Command, RobotState, State, TrackerPose,
                                                 Wrench)
from ronaf.models.errors import InternalError
from ronaf.compensation.online.breakthrough import Detector, watched_rows
from ronaf.compensation.online.force import ForceGains, PlanRows, force_correction, nearest_index, tare_update
from ronaf.compensation.online.localmap import LocalMap
from ronaf.compensation.online.navigation import LocalNavigation
from ronaf.models.poses import blend_pose, point_in, relative_pose
from ronaf.models.jit import warm_up as warm_up_kernels
from ronaf.models.milling import MATERIALS
from ronaf.models.poses import invert_pose
from ronaf.models.robot import Robot
from ronaf.models.stiffness import JointStiffness
from ronaf.compensation.online.settings import CorrectorConfig
from ronaf.compensation.online.state import PlanClock, CorrectorState, HISTORY, StepOut


_ZERO3 = np.zeros(3)
BREAKTHROUGH_ACCEL, BREAKTHROUGH_JERK = 50.0, 5000.0  # 1/s^2, 1/s^3 on the plan-time rate: a stop in ~30 ms


class Corrector(LocalNavigation):
    """The online corrector for one plan run."""

    def __init__(self, plan: StreamPlan, robot: Robot | None = None, config: CorrectorConfig = CorrectorConfig()) -> None:
        self.plan = plan
        self.robot = robot or Robot()
        self.cfg = config
        self.lim = config.limits
        self.model = config.model or plan.model or JointStiffness()
        self.force_target = config.force_target or plan.force_limit
        self._e = MATERIALS[plan.material].exponent if plan.material in MATERIALS else 0.6  # force ~ feed^e
        self.ik = DifferentialIK(self.robot, IKParams(dt=self.lim.dt))
        self.R_WI = plan.X_WI[:3, :3]
        self.z_W = self.R_WI @ np.array([0.0, 0.0, 1.0])
        self.envelope = Envelope(plan.p_I, self.lim.envelope_margin)
        self.p_cmd_W_rows = plan.p_cmd_I @ self.R_WI.T + plan.X_WI[:3, 3]
        self.F_W_rows = plan.F_I @ self.R_WI.T
        self._lookahead = max(1, int(round(config.override_lookahead_s / config.limits.dt)))
        # per row: the largest planned |F| over the look-ahead (rows k .. k + lookahead - 1), N
        F_norm = np.linalg.norm(plan.F_I, axis=1)
        padded = np.concatenate([F_norm, np.full(self._lookahead - 1, -np.inf)])
        self._F_ahead_rows = np.lib.stride_tricks.sliding_window_view(padded, self._lookahead).max(axis=1)
        # per row: the burr's planned feed direction toward the next row (W; zero where the plan stands
        # still). The planned path, not the command's: the command also moves by the change of the
        # compensated deflection, and where the force winds up (a link into the stock) that can turn
        # it far off, or against, the way the burr goes
        du = np.diff(plan.p_I, axis=0) @ self.R_WI.T
        nu = np.linalg.norm(du, axis=1, keepdims=True)
        self._u_rows = np.where(nu > 1e-9, du / np.maximum(nu, 1e-300), 0.0)
        self.X_IW = invert_pose(plan.X_WI)
        self._rows = tuple(PlanRows(plan.p_I, self.p_cmd_W_rows, self.F_W_rows, self._u_rows, np.ascontiguousarray(self.R_WI),
                                    np.ascontiguousarray(plan.X_WI[:3, 3])))
        self._tracking = config.X_MT is not None and config.X_DI is not None  # the tracker's frame loop is on
        # the force filter's gain and the force correction's constants (online.force.force_correction):
        # mode 0 none, 1 scale, 2 measured
        dt = self.lim.dt
        self._a_force = dt / (config.force_filter_s + dt)
        # plain tuples of the records' fields: numba's dispatcher types a plain tuple faster (~3 us a call)
        self._gains = tuple(ForceGains(
            a=self._a_force, min_sq=config.scale_min_force**2, b_fast=dt / (config.scale_filter_s + dt),
            b_slow=dt / (config.scale_slow_filter_s + dt),
            mode=0 if not config.use_force else (1 if config.force_correction == "scale" else 2),
            along_min=config.along_feed_scale == "min", max_step=self.lim.max_correction_rate * dt,
            release_factor=config.release_factor, measured_gain=config.measured_gain, lateral_gain=config.lateral_gain))
        self._X_ID = invert_pose(config.X_DI) if config.X_DI is not None else None
        self.state = CorrectorState(q=plan.q[0].copy(), p_cmd_W=self.p_cmd_W_rows[0].copy())
        self._clock = PlanClock(self.lim.dt, config.feed_accel, config.feed_jerk, plan.duration)
        # a breakthrough stops the plan within ~30 ms: the compensation's lead, which scales with the
        # feed, goes with it, so the burr the soft tissue no longer holds does not spring on
        self._stop_clock = PlanClock(self.lim.dt, BREAKTHROUGH_ACCEL, BREAKTHROUGH_JERK, plan.duration)
        self.r = plan.tool_radius
        self.map = LocalMap.over(plan.p_I, self.r)  # what the cell measured, where the burr was (I)
        self.detector = Detector(config.breakthrough, dt)
        self.watch_rows = watched_rows(plan.p_I, F_norm, self.r, plan.dt, config.breakthrough)
        self.lift_rows = np.zeros(plan.n)  # m along the tool axis: the plan lifted over excluded regions

    def warm_up(self) -> None:
        """Run a few cycles of a throwaway corrector on the plan's first rows (synthetic samples:
        F/T, robot, tracker frames, a start), so that every compiled kernel the step uses is
        compiled or loaded before a real cycle needs it. Leaves this corrector untouched."""
        from dataclasses import replace

        warm_up_kernels()
        m = min(self.plan.n, 64)
        head = replace(self.plan, t=self.plan.t[:m], p_I=self.plan.p_I[:m], p_cmd_I=self.plan.p_cmd_I[:m],
                       F_I=self.plan.F_I[:m], q=self.plan.q[:m])
        c = Corrector(head, self.robot, self.cfg)
        X = self.robot.X_WT(self.plan.q[0])
        p = X[:3, 3]
        quat = np.array([1.0, 0.0, 0.0, 0.0])
        for k in range(4):
            t = k * self.lim.dt
            frames = {b: TrackerPose(k + 1, t, b, k, True, p.copy(), quat) for b in ("tool", "patient", "base")}
            c.step(t, Wrench(k + 1, t, k + 1, False, np.zeros(6)), frames, RobotState(k + 1, t, self.plan.q[0]),
                   Command.START if k == 0 else None)

    # ------------------------------------------------------------------ helpers
    def _interp(self, tau: float) -> tuple[int, float]:
        return self.plan.row_at(tau)

    def _event(self, events: list, mode: State, reason: Reason, text: str) -> None:
        """Change to ``mode`` for ``reason`` (said once: nothing when both are as they are); only the
        changes TRANSITIONS allows."""
        s = self.state
        if s.mode != mode and mode not in TRANSITIONS[s.mode]:
            raise InternalError(f"the stream cannot change from {s.mode.name} to {mode.name} ({reason.name}: {text})")
        if s.mode != mode or s.reason != reason:
            s.mode, s.reason = mode, reason
            events.append((mode, reason, text))

    def _feed_hold(self, events: list, then: State, reason: Reason, text: str) -> None:
        s = self.state
        if s.mode in TERMINAL:
            return
        s.target_rate = 0.0
        s.after_feed_hold = then if s.after_feed_hold != State.RETRACT else State.RETRACT
        self._event(events, State.FEED_HOLD if s.mode not in (State.RETRACT,) else s.mode, reason, text)

    def _count(self, what: str) -> None:
        self.state.rejected[what] = self.state.rejected.get(what, 0) + 1

    # ------------------------------------------------------------------ the step
    def step(self, now: float, ft: Wrench | None = None, tracker: dict[str, TrackerPose] | None = None,
             robot: RobotState | None = None, command: Command | None = None) -> StepOut:
        """One cycle at time ``now`` (s, the sensors' clock) with the latest samples, in named phases
        (the module docstring says what each does; docs/PROTOCOL.md the order of the safety rules)."""
        s, events = self.state, []
        q_meas = robot.q if robot is not None else s.q
        X_WS, X_meas, J_meas = self.robot.fk_sensor_jacobian(q_meas)  # one kinematics pass at the measured joints
        C_meas = self.model.compliance_from_fk(X_meas, J_meas)
        self._phase_ft(ft, X_WS)
        # the robot's own estimate of where the burr is (registered I): measured joints plus the
        # deflection; for the tracker loop, and kept for what shows the cut (ronaf serve --igtl-port)
        p_est_I = self.X_IW[:3, :3] @ (X_meas[:3, 3] + C_meas @ s.F_W) + self.X_IW[:3, 3]
        s.p_est_I = p_est_I
        self._phase_command(command, events)
        active = s.mode not in HOLDING
        self._phase_staleness(now, robot, active, events)
        f_norm = self._phase_force_limit(active, events)
        self._phase_feed_override(f_norm)
        k, w = self._phase_plan_time(events)
        self._phase_tracker(now, tracker or {}, active, p_est_I if self._tracking else None, events)
        feed_factor = s.rate**self._e if s.mode not in HOLDING else 1.0  # the force's fraction at this feed
        p_cmd, F_pred, unload, corr = self._phase_force_correction(k, w, C_meas, feed_factor)
        self._phase_map(k, w, p_est_I, feed_factor, events)
        self._phase_correction_limit(corr, events)
        self._phase_retract(events)
        if s.mode in HOLDING:  # hold the last setpoint
            return StepOut(s.q.copy(), s.p_cmd_W.copy(), s.index, s.mode, True, events)
        return self._phase_envelope_and_ik(k, p_cmd, F_pred, unload, corr, C_meas, feed_factor, events)

    # ------------------------------------------------------------------ the phases of a step
    def _phase_ft(self, ft: Wrench | None, X_WS: np.ndarray) -> None:
        """F/T: a new sample is validated, tared (``tare_update``: the mean of the first tare_s in the
        air) and low-pass filtered into F_W (N, W); a rejected one is counted."""
        s, lim = self.state, self.lim
        if ft is None or (s.ft_last is not None and ft.counter == s.ft_last.counter):
            return
        f_S = ft.wrench[:3]
        prev = s.ft_last.wrench[:3] if s.ft_last is not None else None
        why = ft_sample_ok(f_S, ft.overrange, prev, ft.t_source - s.ft_last.t_source if s.ft_last else 0.0, lim)
        if why is None:
            in_air = s.mode == State.IDLE or float(s.F_pred_W @ s.F_pred_W) < 0.25  # |F_pred| < 0.5 N
            s.tare, s.tare_n, s.tare_t0 = tare_update(s.tare, s.tare_n, s.tare_t0, f_S, ft.t_source, in_air, self.cfg.tare_s)
            F = X_WS[:3, :3] @ (f_S - s.tare)
            s.F_W = s.F_W + self._a_force * (F - s.F_W)
            s.ft_last, s.ft_rejected = ft, None
        else:
            self._count("ft")
            s.ft_rejected = why

    def _phase_command(self, command: Command | None, events: list) -> None:
        """start, pause, resume, stop from the control channel."""
        s = self.state
        if command == Command.START and s.mode == State.IDLE:
            if s.ft_last is None:
                events.append((State.IDLE, Reason.FT_STALE_FEED_HOLD, "cannot start: no F/T data yet"))
            else:
                s.target_rate = 1.0
                self._event(events, State.RUNNING, Reason.STARTED, "started")
        elif command == Command.PAUSE and s.mode in (State.RUNNING, State.HOLD):
            self._feed_hold(events, State.PAUSED, Reason.PAUSE_REQUEST, "pause requested")
        elif command == Command.RESUME and s.mode == State.PAUSED:
            if s.reason in (Reason.DRB_MOVED,) and s.drb is not None:
                s.drb, s.drb_avg, s.drb_n = None, None, 0  # re-referenced: the operator re-registered
            s.target_rate = 1.0 if s.retract <= 0.0 else 0.0  # retracted: the burr comes down first (_phase_retract)
            s.after_feed_hold = State.PAUSED
            self._event(events, State.RUNNING, Reason.RESUME_REQUEST, "resumed" if s.retract <= 0.0 else
                        f"resumed: coming down {s.retract * 1e3:.1f} mm, then on with the excluded region lifted over")
        elif command == Command.STOP and s.mode not in TERMINAL:
            self._feed_hold(events, State.STOPPED, Reason.STOP_REQUEST, "stop requested")

    def _phase_staleness(self, now: float, robot: RobotState | None, active: bool, events: list) -> None:
        """Stale F/T: hold the last correction, then feed hold; stale robot state: feed hold. Ages on
        the sensors' clock, in whole periods."""
        s, lim = self.state, self.lim
        age = None if s.ft_last is None else now - s.ft_last.t_source
        stale = ft_staleness(age, lim)
        if active:
            if stale == "stop" and s.mode != State.FEED_HOLD:
                what = "silent" if s.ft_rejected is None else f"samples rejected ({s.ft_rejected})"
                self._feed_hold(events, State.PAUSED, Reason.FT_STALE_FEED_HOLD,
                                f"F/T {what} for {'ever' if age is None else f'{age * 1e3:.0f} ms'}: feed hold")
            elif stale == "hold" and s.mode == State.RUNNING:
                self._event(events, State.HOLD, Reason.FT_STALE_HOLD, f"F/T {age * 1e3:.0f} ms old: holding the last correction")
            elif stale == "fresh" and s.mode == State.HOLD:
                self._event(events, State.RUNNING, Reason.FT_RECOVERED, "F/T fresh again")
        s.ft_state = stale
        # without fresh encoder readings the arm's pose is unknown
        if active and robot is not None and s.mode not in (State.FEED_HOLD, State.RETRACT) and \
                now - robot.t_source > (lim.robot_stale_cycles + 0.5) * lim.dt:  # whole periods, as ft_staleness
            self._feed_hold(events, State.PAUSED, Reason.ROBOT_STALE,
                            f"robot state {(now - robot.t_source) * 1e3:.0f} ms old: feed hold")

    def _phase_force_limit(self, active: bool, events: list) -> float:
        """Over the force limit: feed hold, then retract (also out of a feed hold for another
        reason). Returns the filtered |F| (N)."""
        s, lim = self.state, self.lim
        f_norm = math.sqrt(float(s.F_W @ s.F_W))
        retracting = s.mode == State.RETRACT or s.after_feed_hold == State.RETRACT
        if active and f_norm > lim.force_limit and not retracting:
            self._feed_hold(events, State.RETRACT, Reason.FORCE_LIMIT,
                            f"|F| {f_norm:.1f} N above {lim.force_limit:g} N: feed hold, then retract")
            s.after_feed_hold = State.RETRACT
        return f_norm

    def _phase_feed_override(self, f_norm: float) -> None:
        """Force-based feed override: where the true force exceeds what the plan was limited to, slow
        the plan down (the force falls with the feed as v^e); recover toward full feed below it."""
        s, lim = self.state, self.lim
        if not (self.cfg.feed_override and s.mode in (State.RUNNING, State.HOLD) and s.target_rate > 0.0):
            return
        f = f_norm
        want = 1.0 if f < 1e-6 else min(1.0, max(s.rate, 1e-3) * (self.force_target / f) ** (1.0 / self._e))
        # and ahead: the plan's force over the look-ahead times the learnt scale, so an entry into a
        # full-width cut is met slowed down rather than caught after the force has risen
        k0, _ = self._interp(s.tau)
        ahead = float(self._F_ahead_rows[k0]) * max(s.force_scale, s.force_scale_slow)
        lead = self.cfg.override_lookahead_margin * self.force_target  # the learnt scale is an average
        if ahead > lead:
            want = min(want, (lead / ahead) ** (1.0 / self._e))
        b = lim.dt / (self.cfg.override_filter_s + lim.dt)
        s.override = min(max(s.override + b * (want - s.override), self.cfg.override_min), 1.0)
        s.target_rate = s.override

    def _phase_plan_time(self, events: list) -> tuple[int, float]:
        """Plan time tau at the (ruckig-smoothed) rate; a feed hold that has come to rest moves on
        to what it was for; the end of the plan finishes. Returns (k, w): tau between rows k, k + 1."""
        s = self.state
        if s.mode not in (State.IDLE, State.STOPPED, State.FINISHED):
            (self._stop_clock if s.mode == State.RETRACT and s.retract_then == State.PAUSED else self._clock).advance(s)
        if s.mode == State.FEED_HOLD and s.rate <= 1e-9:
            s.rate = s.rate_acc = 0.0
            nxt = s.after_feed_hold
            text = {State.RETRACT: "stopped on the path: retracting along the tool axis", State.PAUSED: "paused on the path",
                    State.STOPPED: "stopped on the path"}[nxt]
            self._event(events, nxt, s.reason, text)
        k, w = self._interp(s.tau)
        s.index = k + (w > 0.5)
        if s.tau >= self.plan.duration - 1e-12 and s.mode in (State.RUNNING, State.HOLD):
            self._event(events, State.FINISHED, Reason.FINISHED, "plan finished")
        return k, w

    def _phase_tracker(self, now: float, tr: dict, active: bool, p_est_I: np.ndarray | None, events: list) -> None:
        """The patient reference's moved check, and the tracker's frame loop (with its history of the
        robot's burr estimates, to match a frame to the cycle it was captured in)."""
        s, lim = self.state, self.lim
        tool, patient, base = tr.get("tool"), tr.get("patient"), tr.get("base")
        if patient is not None and base is not None and patient.visible and base.visible and \
                (patient.frame, base.frame) != s.drb_frames:
            self._drb_frame(patient, base, active, events)
        if not self._tracking:
            return
        fresh = (tool is not None and patient is not None and tool.visible and patient.visible
                 and tracker_fresh(now - min(tool.t_source, patient.t_source), lim))
        if active:
            if fresh != s.tracker_on:
                s.tracker_on = fresh
                events.append((s.mode, Reason.TRACKER_RECOVERED if fresh else Reason.TRACKER_STALE,
                               "tracker correction on" if fresh else "tracker stale: tracker correction off"))
            if fresh and tool.frame != s.tracker_frame:
                s.tracker_frame = tool.frame
                p_IT = point_in(self._X_ID, relative_pose(patient.X(), tool.X()), self.cfg.X_MT)  # X_ID X_DO X_OM X_MT
                # the frame error: where the tracker sees the burr in the patient's implant frame against
                # where the robot puts it (measured joints plus the deflection under the measured force)
                # in the registered one, both when the frame was taken. It does not contain the force
                # errors (both see those alike), so the loop tracks registration and drift only.
                e_W = self.R_WI @ (self._estimated_at(tool.t_source, p_est_I) - p_IT)
                b = min(1.0, self.cfg.tracker_gain * lim.tracker_period)
                desired = s.corr_tracker + b * (e_W - s.corr_tracker)
                s.corr_tracker = limit_rate(s.corr_tracker, desired, lim.max_correction_rate, lim.tracker_period)
        i = s.hist_n % HISTORY
        s.hist_t[i] = now
        s.hist_p[i] = p_est_I
        s.hist_n += 1

    def _drb_frame(self, patient: TrackerPose, base: TrackerPose, active: bool, events: list) -> None:
        """A new frame of the patient reference relative to the base reference: averaged over
        ~drb_filter_s (the base DRB is half a metre from the patient's, so the tracker's rotation
        noise alone moves their relative position by ~0.25 mm per frame), the reference taken after
        drb_reference_frames, then checked: moved beyond the limits -> feed hold, paused."""
        s, lim = self.state, self.lim
        s.drb_frames = (patient.frame, base.frame)
        X_BD = relative_pose(base.X(), patient.X())
        if s.drb_avg is None:
            s.drb_avg, s.drb_n = X_BD.copy(), 1
        else:
            a = max(1.0 / (s.drb_n + 1), lim.tracker_period / (self.cfg.drb_filter_s + lim.tracker_period))
            s.drb_avg, s.drb_n = blend_pose(s.drb_avg, X_BD, a), s.drb_n + 1
        if s.drb is None and s.drb_n >= self.cfg.drb_reference_frames:
            s.drb = DRBMonitor(s.drb_avg.copy(), lim.drb_translation, lim.drb_rotation)
        elif s.drb is not None and active and s.mode not in (State.FEED_HOLD, State.RETRACT):
            moved, d, ang = s.drb.check(s.drb_avg)
            if moved:
                self._feed_hold(events, State.PAUSED, Reason.DRB_MOVED,
                                f"patient DRB moved {d * 1e3:.2f} mm / {np.degrees(ang):.2f} deg: re-register, then resume")

    def _phase_force_correction(self, k: int, w: float, C_meas: np.ndarray, feed_factor: float):
        """The online force correction (held while the F/T is stale), one compiled call
        (online.force.force_correction):
        - the plan's command and force at tau; the predicted force through the measurement's filter
        - p_plan - p_cmd is what the plan already compensated (C F_pred, or nothing), at full feed: the
          force falls with the feed as rate^e, so does what is needed (a feed hold unloads the tool)
        - learnt: measured over predicted force, least squares with forgetting weighted by |F_pred|^2,
          where the plan predicts a real cut (for "scale" and the feed override's look-ahead); fast and
          slow averages
        - "scale": a model-based feed-forward like the plan's own compensation, in full (the arm must
          lead along the feed to wind up the deflection) and in time, where the plan is minus the
          deflection; along the feed (the plan's feed direction: zero where it stands still) with the
          smaller of the two ratios when along_feed_scale is "min"; bounded in magnitude (below)
        - "measured": the command sits where the plan is minus the deflection under the measured
          force, only across the feed (a deflection along the path shifts timing, not the milled
          shape, and correcting it would change the feed, hence the force, hence the correction: a
          loop that oscillates with speed-dependent cutting forces), rate-limited, frozen while
          holding or stopping
        - unload: the plan's own compensation at the current feed (not with "measured": a measured
          force falls with the feed by itself).
        Returns (p_cmd, F_pred, unload, corr) in W (m, N)."""
        s = self.state
        fresh_running = s.ft_state == "fresh" and s.mode == State.RUNNING
        s.F_pred_W, p_cmd, F_pred, s.corr_force, unload, corr, learnt, s.corr_lateral = force_correction(
            self._rows, k, w, C_meas, s.F_W, s.F_pred_W, s.corr_force, s.corr_tracker, feed_factor, fresh_running, self._gains,
            (s.scale_num, s.scale_den, s.slow_num, s.slow_den, s.force_scale, s.force_scale_slow), s.corr_lateral)
        s.scale_num, s.scale_den, s.slow_num, s.slow_den, s.force_scale, s.force_scale_slow = learnt
        return p_cmd, F_pred, unload, corr

    def _phase_correction_limit(self, corr: np.ndarray, events: list) -> None:
        """The online correction beyond max_correction stops the stream (a retract runs to its end)."""
        s, lim = self.state, self.lim
        corr_norm = math.sqrt(float(corr @ corr))
        if corr_norm > lim.max_correction and s.mode not in TERMINAL and not (
                s.mode == State.RETRACT or s.after_feed_hold == State.RETRACT):
            self._event(events, State.STOPPED, Reason.CORRECTION_LIMIT,
                        f"correction {corr_norm * 1e3:.2f} mm beyond {lim.max_correction * 1e3:.2f} mm: stopped")

    def _phase_envelope_and_ik(self, k: int, p_cmd: np.ndarray, F_pred: np.ndarray, unload: np.ndarray, corr: np.ndarray,
                               C_meas: np.ndarray, feed_factor: float, events: list) -> StepOut:
        """The setpoint: the plan's own (at the current feed, lifted by the retract) plus the online
        correction, through the envelope (``_envelope``), then one warm-started IK QP step."""
        s, lim = self.state, self.lim
        up = s.retract + self.lift_at()
        lift = up * self.z_W
        plan_target = p_cmd + unload + lift  # the plan's own setpoint at the current feed, without online correction
        target = plan_target + corr
        if lim.unloaded_margin is not None:  # a clamp on the lead, not a correction: outside the correction limit
            target = target + self._unloaded_pull(p_cmd + unload + s.corr_force, k)
        # where the burr is expected to end up (measured force, or the predicted one)
        F_est = s.F_W if s.ft_state != "stop" else F_pred
        target, ok = self._envelope(events, plan_target, target, C_meas @ F_est, C_meas @ (feed_factor * F_pred), k, up)
        if not ok:
            return StepOut(s.q.copy(), s.p_cmd_W.copy(), s.index, s.mode, False, events)
        q_new = self.ik.stream_step(s.q, target, self.z_W)
        s.q, s.p_cmd_W = q_new, target
        return StepOut(q_new.copy(), target.copy(), s.index, s.mode, True, events)

    def fault(self, now: float, error: BaseException) -> StepOut:
        """The cycle at ``now`` raised ``error``: go to a safe state and return what to send instead.

        Running (or holding): feed hold on the path, then stopped (Reason.INTERNAL_ERROR), or
        retract along the tool axis where the filtered force is over the limit; the following cycles
        run that feed hold through ``step``. Already in that feed hold or retract, or idle or paused:
        stopped at once. The setpoint returned is the last one sent (s.q, which a failed step has
        not changed), so the controller holds still and sees no gap."""
        s, events = self.state, []
        text = f"internal error in the cycle: {type(error).__name__}: {error}"
        over = math.sqrt(float(s.F_W @ s.F_W)) > self.lim.force_limit
        if s.mode in (State.RUNNING, State.HOLD) or (s.mode in (State.FEED_HOLD, State.RETRACT) and s.reason != Reason.INTERNAL_ERROR):
            if s.mode == State.RETRACT or s.after_feed_hold == State.RETRACT or over:
                s.target_rate, s.after_feed_hold = 0.0, State.RETRACT
                self._event(events, State.RETRACT if s.mode == State.RETRACT else State.FEED_HOLD, Reason.INTERNAL_ERROR,
                            text + "; feed hold, then retract")
            else:
                s.target_rate, s.after_feed_hold = 0.0, State.STOPPED
                self._event(events, State.FEED_HOLD, Reason.INTERNAL_ERROR, text + "; feed hold, then stop")
        elif s.mode not in TERMINAL:
            self._event(events, State.STOPPED, Reason.INTERNAL_ERROR, text + "; stopped")
        return StepOut(s.q.copy(), s.p_cmd_W.copy(), s.index, s.mode, True, events)

    def _unloaded_pull(self, p_W: np.ndarray, k: int) -> np.ndarray:
        """SafetyLimits.unloaded_margin: the move (m, W) that keeps p_W, where the command would put
        the unloaded burr (the plan's command and the force correction; the tracker's frame
        correction is not a lead), within the margin of a planned centre; zero where it already is.
        Counted in ``rejected["unloaded_guard"]`` when it is not."""
        p_I = self.X_IW[:3, :3] @ p_W + self.X_IW[:3, 3]
        pulled = self.envelope.pull_within(p_I, self.lim.unloaded_margin, k)
        if pulled is None:
            return _ZERO3
        self._count("unloaded_guard")
        return self.R_WI @ (pulled - p_I)

    def _envelope(self, events: list, plan_target: np.ndarray, target: np.ndarray, deflection: np.ndarray,
                  plan_deflection: np.ndarray, k: int, lift: float) -> tuple[np.ndarray, bool]:
        """The envelope check of one cycle (``Envelope.judge``): (the setpoint to send, whether it
        may be sent). The plan's own setpoint outside: refused, the stream stops (Reason.ENVELOPE).
        The online correction beyond the margin: scaled back, counted in
        ``rejected["envelope_clamp"]`` and said once per episode (Reason.ENVELOPE_CLAMP)."""
        s, margin_mm = self.state, self.lim.envelope_margin * 1e3
        online = target - plan_target
        keep, dist = self.envelope.judge(self.X_IW, plan_target, online, deflection, plan_deflection, lift, k)
        if keep == 1.0:
            if s.clamped:
                s.clamped = False
                events.append((s.mode, Reason.ENVELOPE_CLAMP, "online correction within the envelope again"))
            return target, True
        if keep is None:
            self._event(events, State.STOPPED, Reason.ENVELOPE, f"setpoint refused: the plan's own setpoint puts the burr "
                        f"{dist * 1e3:.2f} mm from the planned path (margin {margin_mm:.2f} mm)")
            return target, False
        self._count("envelope_clamp")
        if not s.clamped:
            s.clamped = True
            events.append((s.mode, Reason.ENVELOPE_CLAMP, f"online correction {math.sqrt(float(online @ online)) * 1e3:.2f} mm "
                           f"clamped to {keep:.0%} to keep the burr within {margin_mm:.2f} mm of the planned path"))
        return plan_target + keep * online, True

    def _estimated_at(self, t_capture: float, fallback: np.ndarray) -> np.ndarray:
        """The robot's estimate of the burr centre (registered I) at the cycle closest to a tracker
        frame's capture time."""
        s = self.state
        if s.hist_n == 0:
            return fallback
        i = nearest_index(s.hist_t, t_capture)  # unfilled slots are at -inf
        return s.hist_p[i].copy()
