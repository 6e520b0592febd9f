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

The cycle is compiled whole (``online.step``: the phases in ``online.phases`` and
``online.navigation``, the envelope in ``online.envelope``, the IK step in ``precomp.ik``) and works on
typed records (``online.records``); this class builds them from the plan and the configuration and
turns the messages into the cycle's input and its events into sentences (``online.events``). The dry
run's lockstep runs the same compiled step from its own compiled loop.

An exception inside a cycle (``fault``) puts the stream into a safe state instead: feed hold, then
stopped (retract where the force is over the limit), with Reason.INTERNAL_ERROR; a second one while
that feed hold runs stops it at once, holding the last setpoint sent.
"""

from __future__ import annotations

import numpy as np

from ronaf.compensation.online import step as kernels
from ronaf.compensation.online.breakthrough import watched_rows
from ronaf.compensation.online.envelope import envelope_grid
from ronaf.compensation.online.events import text
from ronaf.compensation.online.localmap import LocalMap
from ronaf.compensation.online.messages import Command, RobotState, State, TrackerPose, Wrench
from ronaf.compensation.online.records import (
    BODIES,
    HISTORY,
    REJECTED,
    PlanArrays,
    config_dtype,
    input_dtype,
    output_dtype,
    state_dtype,
)
from ronaf.compensation.online.safety import Reason
from ronaf.compensation.online.settings import CorrectorConfig
from ronaf.compensation.online.state import StateView, StepOut
from ronaf.compensation.online.statemachine import ERRORS
from ronaf.compensation.precomp.ik import IKParams
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.models.errors import RonafValueError
from ronaf.models.jit import warm_up as warm_up_kernels
from ronaf.models.milling import MATERIALS
from ronaf.models.poses import invert_pose
from ronaf.models.robot import Robot
from ronaf.models.stiffness import JointStiffness, compliance_fields

BREAKTHROUGH_ACCEL, BREAKTHROUGH_JERK = 50.0, 5000.0  # 1/s^2, 1/s^3 on the plan-time rate: a stop in ~30 ms


def config_record(plan: StreamPlan, robot: Robot, config: CorrectorConfig, model) -> np.ndarray:
    """The compiled step's settings (records.config_dtype, a one-element array) for ``plan`` on ``robot``."""
    if robot.chain is None:
        raise RonafValueError("the streaming corrector needs a serial arm of revolute joints about their z axes "
                              "(any arm built from a DH table)")
    nq, lim, dt = robot.nq, config.limits, config.limits.dt
    rec = np.zeros(1, config_dtype(nq))
    c = rec[0]
    for k in ("dt", "ft_hold_cycles", "ft_stop_cycles", "ft_recover_cycles", "tracker_period",
              "tracker_stale_periods", "max_correction",
              "max_correction_rate", "envelope_margin", "force_limit", "ft_range", "max_force_rate", "retract_distance",
              "retract_speed", "drb_translation", "drb_rotation", "robot_stale_cycles", "tracker_silent_cycles"):
        c[k] = getattr(lim, k)
    c["unloaded_margin"] = np.nan if lim.unloaded_margin is None else lim.unloaded_margin
    X_WI = np.asarray(plan.X_WI, float)
    c["X_WI"], c["X_IW"], c["z_W"] = X_WI, invert_pose(X_WI), X_WI[:3, 2]
    c["duration"], c["plan_dt"], c["n_rows"], c["tool_radius"] = plan.duration, plan.dt, plan.n, plan.tool_radius
    inv_kq, C_T, c["c_scale"] = compliance_fields(model)
    c["inv_kq"] = np.zeros(nq) if inv_kq is None else inv_kq
    c["C_T"] = C_T
    M, X_NS, X_NT = robot.chain
    prm = IKParams(dt=dt)
    lo, hi = robot.q_bounds
    c["M"], c["X_NS"], c["X_NT"], c["q_ref"] = M, X_NS, X_NT, robot.nominal_q
    c["q_min"], c["q_max"], c["v_max"] = lo, hi, robot.v_max
    c["w_position"], c["w_axis"] = prm.w_position, prm.w_axis
    c["w_reg"], c["w_posture"] = prm.w_posture + prm.damping, prm.w_posture
    c["limit_margin"], c["ik_dt"] = prm.limit_margin, dt
    c["tracking"] = config.X_MT is not None and config.X_DI is not None
    c["X_MT"] = config.X_MT if config.X_MT is not None else np.eye(4)
    c["X_ID"] = invert_pose(config.X_DI) if config.X_DI is not None else np.eye(4)
    c["tracker_gain"], c["drb_filter_s"] = config.tracker_gain, config.drb_filter_s
    c["unseen_c"] = config.unseen_tool_um_per_n * 1e-6
    c["drb_reference_frames"] = config.drb_reference_frames
    c["a_force"] = dt / (config.force_filter_s + dt)
    c["min_sq"] = config.scale_min_force**2
    c["b_fast"], c["b_slow"] = dt / (config.scale_filter_s + dt), dt / (config.scale_slow_filter_s + dt)
    c["force_mode"] = 0 if not config.use_force else (1 if config.force_correction == "scale" else 2)
    c["along_min"] = config.along_feed_scale == "min"
    c["max_step"], c["release_factor"] = lim.max_correction_rate * dt, config.release_factor
    c["measured_gain"], c["lateral_gain"], c["tare_s"] = config.measured_gain, config.lateral_gain, config.tare_s
    c["exponent"] = MATERIALS[plan.material].exponent if plan.material in MATERIALS else 0.6  # force ~ feed^e
    c["feed_accel"], c["feed_jerk"] = config.feed_accel, config.feed_jerk
    c["stop_accel"], c["stop_jerk"] = BREAKTHROUGH_ACCEL, BREAKTHROUGH_JERK
    c["feed_override"], c["force_target"] = config.feed_override, config.force_target or plan.force_limit
    c["override_filter_s"], c["override_lookahead_margin"], c["override_min"] = (
        config.override_filter_s, config.override_lookahead_margin, config.override_min)
    bc = config.breakthrough
    for k in ("enabled", "min_force", "settle_s", "baseline_s", "drift", "threshold", "soft_index", "soft_cycles",
              "exclude_radius", "clearance", "lift_speed"):
        c[f"bt_{k}"] = getattr(bc, k)
    return rec


def window_max(x: np.ndarray, n: int) -> np.ndarray:
    """max(x[k:k + n]) for every k (the window cut short at the end), by doubling: log2(n) passes."""
    out = np.array(x, float)
    covered = 1
    while covered < n:
        s = min(covered, n - covered)
        np.maximum(out[:-s], out[s:], out=out[:-s])
        covered += s
    return out


def plan_arrays(plan: StreamPlan, config: CorrectorConfig, local_map: LocalMap) -> PlanArrays:
    """The plan's rows as the compiled step reads them (records.PlanArrays)."""
    R_WI = plan.X_WI[:3, :3]
    lookahead = max(1, int(round(config.override_lookahead_s / config.limits.dt)))
    F_norm = np.linalg.norm(plan.F_I, axis=1)
    # the burr's planned feed direction toward the next row (W; zero where the plan stands still): the
    # planned path, not the command's, which also moves by the change of the compensated deflection
    du = np.diff(plan.p_I, axis=0) @ R_WI.T
    nu = np.linalg.norm(du, axis=1, keepdims=True)
    s = local_map.surface
    return PlanArrays(
        p_I=np.ascontiguousarray(plan.p_I, float), p_cmd_W=np.ascontiguousarray(plan.p_cmd_I @ R_WI.T + plan.X_WI[:3, 3]),
        F_W=np.ascontiguousarray(plan.F_I @ R_WI.T),
        u_W=np.ascontiguousarray(np.where(nu > 1e-9, du / np.maximum(nu, 1e-300), 0.0)),
        F_ahead=window_max(F_norm, lookahead),
        watch=watched_rows(plan.p_I, F_norm, plan.tool_radius, plan.dt, config.breakthrough),
        lift=np.zeros(plan.n), envelope=envelope_grid(plan.p_I, config.limits.envelope_margin),
        map_h=s.h, map_tm=local_map.tiles, map_force=local_map.force, map_index=local_map.index, map_breach=local_map.breach,
        map_changed=local_map.changed, map_grid=np.array([s.x0, s.y0, s.res]), map_last=local_map.last)


def initial_state(plan: StreamPlan, plan_rows: PlanArrays, nq: int) -> np.ndarray:
    """The state before the first cycle: idle at the plan's first setpoint."""
    st = np.zeros(1, state_dtype(nq))
    s = st[0]
    s["mode"], s["reason"], s["after_feed_hold"], s["retract_then"] = State.IDLE, Reason.NONE, State.PAUSED, State.STOPPED
    s["q"], s["p_cmd_W"] = plan.q[0], plan_rows.p_cmd_W[0]
    s["force_scale"] = s["override"] = s["force_scale_slow"] = 1.0
    s["tracker_frame"], s["drb_frames"] = -1, (-1, -1)
    s["hist_t"] = np.full(HISTORY, -np.inf)
    s["det_baseline"], s["det_index"] = 1.0, np.nan
    return st


class Corrector:
    """The online corrector for one plan run: ``step`` once per cycle."""

    def __init__(self, plan: StreamPlan, robot: Robot | None = None, config: CorrectorConfig = CorrectorConfig()) -> None:
        self.plan = plan
        self.robot = robot or Robot()
        self.cfg = config
        self.lim = config.limits
        self.model = config.model or plan.model or JointStiffness()
        self.r = plan.tool_radius
        self.X_IW = invert_pose(plan.X_WI)
        self._map = LocalMap.over(plan.p_I, self.r)  # what the cell measured, where the burr was (I)
        self.config = config_record(plan, self.robot, config, self.model)
        self.rows = plan_arrays(plan, config, self._map)
        self._state = initial_state(plan, self.rows, self.robot.nq)
        self._inp = np.zeros(1, input_dtype(self.robot.nq))
        self._out = np.zeros(1, output_dtype(self.robot.nq))
        self.state = StateView(self._state)
        self._kernel = kernels.corrector_step  # the compiled cycle (a test may wrap it)

    @property
    def map(self) -> LocalMap:
        """The local map of the cut (online.localmap), with the breakthrough regions met so far."""
        s = self._state[0]
        self._map.breaches = [tuple(float(v) for v in b) for b in s["breaches"][:int(s["n_breaches"])]]
        return self._map

    @property
    def lift_rows(self) -> np.ndarray:
        """The plan's lift over excluded regions per row (m along the tool axis)."""
        return self.rows.lift

    @property
    def watch_rows(self) -> np.ndarray:
        """Per row: whether the breakthrough detector may watch there."""
        return self.rows.watch

    def warm_up(self) -> None:
        """Run a few cycles of a throwaway corrector on the plan's first rows (synthetic samples: F/T,
        robot, tracker frames, a start), so that every compiled kernel the step uses is compiled or
        loaded before a real cycle needs it. Leaves this corrector untouched."""
        from dataclasses import replace

        warm_up_kernels()
        m = min(self.plan.n, 64)
        head = replace(self.plan, t=self.plan.t[:m], p_I=self.plan.p_I[:m], p_cmd_I=self.plan.p_cmd_I[:m],
                       F_I=self.plan.F_I[:m], q=self.plan.q[:m])
        c = Corrector(head, self.robot, self.cfg)
        p = self.robot.X_WT(self.plan.q[0])[:3, 3]
        quat = np.array([1.0, 0.0, 0.0, 0.0])
        for k in range(4):
            t = k * self.lim.dt
            frames = {b: TrackerPose(k + 1, t, b, k, True, p.copy(), quat) for b in BODIES}
            c.step(t, Wrench(k + 1, t, k + 1, False, np.zeros(6)), frames, RobotState(k + 1, t, self.plan.q[0]),
                   Command.START if k == 0 else None)
        c.fault(4 * self.lim.dt, RuntimeError("warm-up"))

    def _fill(self, now: float, ft: Wrench | None, tracker: dict | None, robot: RobotState | None,
              command: Command | None) -> None:
        """The cycle's input record from the messages."""
        x = self._inp[0]
        x["now"], x["command"] = now, 0 if command is None else int(command)
        x["has_ft"] = ft is not None
        if ft is not None:
            x["ft_counter"], x["ft_t"], x["ft_over"], x["ft_w"] = ft.counter, ft.t_source, ft.overrange, ft.wrench
        x["has_robot"] = robot is not None
        if robot is not None:
            x["robot_t"], x["robot_q"], x["robot_flags"] = robot.t_source, robot.q, robot.flags
        tracker = tracker or {}
        for i, b in enumerate(BODIES):
            f = tracker.get(b)
            x["has_tr"][i] = f is not None
            if f is not None:
                x["tr_t"][i], x["tr_frame"][i], x["tr_visible"][i] = f.t_source, f.frame, f.visible
                x["tr_p"][i], x["tr_quat"][i] = f.p, f.quat

    def step(self, now: float, ft: Wrench | None = None, tracker: dict[str, TrackerPose] | None = None,
             robot: RobotState | None = None, command: Command | int | None = None,
             operator_age: float = 0.0) -> StepOut:
        """One cycle at time ``now`` (s, the sensors' clock) with the latest samples (the module
        docstring says what it does; docs/PROTOCOL.md the order of the safety rules). ``command``: a
        control command, or ``statemachine.OPERATOR_LOST`` with the heartbeat ``operator_age`` s old."""
        self._fill(now, ft, tracker, robot, command)
        self._inp[0]["operator_age"] = operator_age
        error = self._kernel(self._state, self.config, self.rows, self._inp, self._out)
        if error:
            return self._fault(ERRORS[int(error)], int(error))
        return self._step_out()

    def fault(self, now: float, error: BaseException) -> StepOut:
        """The cycle at ``now`` raised ``error``: go to a safe state and return what to send instead.

        Running (or holding): feed hold on the path, then stopped (Reason.INTERNAL_ERROR), or retract
        along the tool axis where the filtered force is over the limit; the following cycles run that
        feed hold through ``step``. Already in that feed hold or retract, or idle or paused: stopped
        at once. The setpoint returned is the last one sent, so the controller holds still and sees
        no gap."""
        return self._fault(f"{type(error).__name__}: {error}", 0)

    def _fault(self, what: str, code: int) -> StepOut:
        kernels.fault(self._state, self.config, self._out, code)
        return self._step_out(what)

    def _step_out(self, fault: str = "") -> StepOut:
        o = self._out[0]
        return StepOut(o["q"].copy(), o["p_cmd_W"].copy(), int(o["index"]), State(int(o["mode"])), bool(o["sent"]),
                       events_of(o["ev"][:int(o["n_events"])], fault))

    def lift_at(self) -> float:
        """The plan's lift over excluded regions (m) at plan time tau."""
        s = self._state[0]
        if not s["breakthroughs"]:
            return 0.0
        k, w = self.plan.row_at(float(s["tau"]))
        return float((1.0 - w) * self.rows.lift[k] + w * self.rows.lift[k + 1])


def events_of(ev: np.ndarray, fault: str = "") -> list:
    """(State, Reason, text) of each event row (records.output_dtype's ``ev``); a FAULT event says
    ``fault`` (the error in words; else the compiled step's own code's)."""
    return [(State(int(e[0])), Reason(int(e[1])), text(int(e[2]), e[3:], fault, int(e[1]))) for e in ev]


def rejected_counts(state: np.ndarray) -> dict[str, int]:
    """The corrector's refusals by kind (records.REJECTED) from its state record."""
    return {k: int(v) for k, v in zip(REJECTED, state["rejected"])}
