"""Running one variant: the simulated cell and the corrector in lockstep, compiled whole (or as
separate nodes over zenoh at wall-clock pace), with a trace of every cycle.

The lockstep runs the streamer's own corrector step (``online.step``) against the simulated cell's
own period (``sim.step``) in one compiled loop, a block of cycles per call: each cycle the cell
executes the newest setpoint and its sensors sample, the cycle's input is what the streamer's
``Latest`` would hold (the newest F/T sample of the period, the robot state, per tracked body the
newest frame, its pose through a quaternion as on the wire), the corrector steps, and the simulated
operator decides. No message is lost and nothing waits: faster than real time, the same run for the
same seed in any process.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from ronaf.compensation.online.corrector import Corrector
from ronaf.compensation.online.navigation import lift_at
from ronaf.compensation.online.settings import CorrectorConfig
from ronaf.compensation.online.statemachine import FINISHED, PAUSED, R_BREAKTHROUGH, RESUME, START, STOPPED
from ronaf.compensation.online.step import corrector_fault, cycle
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.sim.cell import SimCell
from ronaf.compensation.sim.simworld import WorldParams
from ronaf.compensation.sim.step import X_WD_at, cell_step
from ronaf.compensation.sim.world import variant_cell
from ronaf.models.jit import njit, warms_up
from ronaf.models.milling import HeightMap
from ronaf.models.poses import invert_pose, quat_of

BLOCK = 2048  # cycles per compiled call (progress is reported between calls)
MAX_EVENTS = 4096  # state changes a run keeps (the last one always)

# the dry run's operator: after a breakthrough the stream pauses, retracted; the operator looks for
# ``wait`` cycles and resumes (the plan goes on with the region lifted over), at most max_resumes
# times; any other pause or stop ends the run
OPERATOR_DTYPE = np.dtype([("wait", "i8"), ("max_resumes", "i8"), ("resumes", "i8"), ("paused", "i8")])


def operator_record(dt: float, wait_s: float = 0.5, max_resumes: int = 20) -> np.ndarray:
    """The simulated operator (one-element record array) polled every dt (s)."""
    op = np.zeros(1, OPERATOR_DTYPE)
    op["wait"], op["max_resumes"] = int(round(wait_s / dt)), max_resumes
    return op


@njit(cache=True)
def _breakthrough_pause(op, mode: int, reason: int) -> bool:
    return mode == PAUSED and reason == R_BREAKTHROUGH and op.resumes < op.max_resumes


@njit(cache=True)
def operator_command(op, mode: int, reason: int) -> int:
    """RESUME (messages.Command) once a breakthrough pause has lasted ``wait`` polls; else 0."""
    if not _breakthrough_pause(op, mode, reason):
        op.paused = 0
        return 0
    op.paused += 1
    if op.paused < op.wait:
        return 0
    op.paused, op.resumes = 0, op.resumes + 1
    return RESUME


@njit(cache=True)
def operator_ended(op, mode: int, reason: int) -> bool:
    """The run has ended: finished, stopped, or paused for anything but a breakthrough."""
    return mode == FINISHED or mode == STOPPED or (mode == PAUSED and not _breakthrough_pause(op, mode, reason))


class Trace(NamedTuple):
    """Every cycle of a variant (SI, the simulated truth in W, the corrector's state): time t, the
    true burr centre p_W, plan time tau, the true force F_W, the stream's state and plan row, the
    corrector's force and tracker corrections (W), its filtered measured force (W), the encoders q,
    the newest raw F/T force (sensor frame), the burr's true deflection (W), the breakthrough
    detector's count and material index, and the plan's lift (retract and excluded regions, m)."""

    t: np.ndarray
    p_W: np.ndarray
    tau: np.ndarray
    F_W: np.ndarray
    mode: np.ndarray
    row: np.ndarray
    cf: np.ndarray
    ct: np.ndarray
    fm: np.ndarray
    q: np.ndarray
    fs: np.ndarray
    dfl: np.ndarray
    bt: np.ndarray
    mi: np.ndarray
    up: np.ndarray


def empty_trace(n: int, nq: int) -> Trace:
    """A trace of room for n cycles."""
    v3 = lambda: np.zeros((n, 3))  # noqa: E731
    return Trace(np.zeros(n), v3(), np.zeros(n), v3(), np.zeros(n, np.int64), np.zeros(n, np.int64), v3(), v3(), v3(),
                 np.zeros((n, nq)), v3(), v3(), np.zeros(n, np.int64), np.zeros(n), np.zeros(n))


def cut_trace(tr: Trace, n: int) -> Trace:
    """The first n cycles of a trace."""
    return Trace(*(a[:n].copy() for a in tr))


@njit(cache=True)
def take_sensors(inp, w, n_ft: int) -> None:
    """The cycle's input as the streamer's ``Latest`` holds it after the cell's period ``w``: the
    period's newest F/T sample, the robot state, per body the newest frame (a pose through its
    quaternion, as on the wire; an unseen body's pose as the wire sends it)."""
    j = n_ft - 1
    inp.now = w.t
    inp.has_ft, inp.ft_counter, inp.ft_t, inp.ft_over = True, w.ft_counter[j], w.ft_t[j], w.ft_over[j]
    inp.ft_w[:] = w.ft_w[j]
    inp.has_robot, inp.robot_t = True, w.t
    inp.robot_q[:] = w.q_meas
    for i in range(w.n_tr):
        b = w.tr_body[i]
        if b >= inp.has_tr.shape[0] or (inp.has_tr[b] and w.tr_frame[i] < inp.tr_frame[b]):
            continue
        inp.has_tr[b], inp.tr_t[b], inp.tr_frame[b], inp.tr_visible[b] = True, w.tr_t[i], w.tr_frame[i], w.tr_visible[i]
        if w.tr_visible[i]:
            X = w.tr_X[i]
            inp.tr_p[b, :] = X[:3, 3]
            inp.tr_quat[b, :] = quat_of(X[:3, :3].copy())
        else:
            inp.tr_p[b, :] = 0.0
            inp.tr_quat[b, 0], inp.tr_quat[b, 1], inp.tr_quat[b, 2], inp.tr_quat[b, 3] = 1.0, 0.0, 0.0, 0.0


@njit(cache=True)
def _record(tr: Trace, k: int, w, st, cfg, plan, n_ft: int) -> None:
    tr.t[k] = w.t
    tr.p_W[k, :] = w.X_act[:3, 3]
    tr.tau[k] = st.tau
    tr.F_W[k, :] = w.F_W
    tr.mode[k], tr.row[k] = st.mode, st.index
    tr.cf[k, :], tr.ct[k, :], tr.fm[k, :] = st.corr_force, st.corr_tracker, st.F_W
    tr.q[k, :] = w.q_meas
    tr.fs[k, :] = w.ft_w[n_ft - 1, :3]
    tr.dfl[k, :] = w.deflection
    tr.bt[k], tr.mi[k] = st.breakthroughs, st.det_index
    tr.up[k] = st.retract + lift_at(st, cfg, plan)


@njit(cache=True)
def run_block(cell, stock, corr_state, corr_config, plan, inp_a, out_a, wout_a, q_set, z_ft, z_vib, d_tr, tr: Trace,
              events, counts, op_a, k0: int) -> int:
    """Up to len(z_ft) cycles from cycle k0 (the cell's draws for each): the cell's period on the
    newest setpoint q_set, the cycle's input from what it produced, the corrector's cycle (its fault
    after an internal error), the setpoint kept where it was sent, the trace row, the state changes
    into ``events`` (cycle, then the output's event row; counts[0] of them, counts[1] all told), the
    operator's decision. Returns the next cycle's index, or -(it + 1) once the run has ended."""
    st, cfg, inp, out, w, op = corr_state[0], corr_config[0], inp_a[0], out_a[0], wout_a[0], op_a[0]
    c, n_ft = cell.cell[0], cell.cell[0].n_ft
    k = k0
    for b in range(z_ft.shape[0]):
        if k >= tr.t.shape[0]:
            return -(k + 1)
        command = START if k == 1 else operator_command(op, st.mode, st.reason)
        X_WD = X_WD_at(c, c.t + c.dt)
        cell_step(cell, stock, q_set, X_WD, z_ft[b], z_vib[b], d_tr[b], w)
        take_sensors(inp, w, n_ft)
        inp.command = command
        if cycle(st, cfg, plan, inp, out) != 0:
            corrector_fault(st, cfg, out, st.error)
        if out.sent:
            q_set[:] = out.q
        _record(tr, k, w, st, cfg, plan, n_ft)
        for e in range(out.n_events):
            n = counts[0]
            if n >= events.shape[0]:
                n = events.shape[0] - 1  # full: the last row keeps the newest
            else:
                counts[0] = n + 1
            events[n, 0] = k
            events[n, 1:] = out.ev[e]
            counts[1] += 1
        k += 1
        if k > 3 and operator_ended(op, st.mode, st.reason):
            return -(k + 1)
    return k


@dataclass
class VariantRun:
    name: str
    t: np.ndarray
    actual_I: np.ndarray
    planned_I: np.ndarray
    F_true_I: np.ndarray
    state: list
    plan_rows: np.ndarray
    misses: int
    finished: bool
    sim_time: float
    milled: HeightMap  # the stock after the run: the milled surface (I)
    corr_force_I: np.ndarray  # online corrections (m, I): from the measured force, from the tracker
    corr_tracker_I: np.ndarray
    F_meas_I: np.ndarray  # the corrector's filtered, tared measured force (N, I)
    sim_unsettled_pct: float = 0.0  # the simulated cut's periods whose fixed point did not settle (%)
    q_meas: np.ndarray | None = None  # encoders per cycle (rad)
    ft_S: np.ndarray | None = None  # the newest raw F/T force of each cycle (N, sensor frame)
    deflection_W: np.ndarray | None = None  # the burr's true displacement under the force (m, W)
    reason: str = "none"  # the corrector's last reason (why it stopped, where it did)
    detections: np.ndarray | None = None  # the breakthrough detector's running count per cycle
    map: dict | None = None  # the corrector's local map at the end (online.localmap.LocalMap.arrays)
    resumes: int = 0  # the operator's resumes after a breakthrough
    material_index: np.ndarray | None = None  # measured over predicted force per cycle (NaN: no cut predicted)
    lift: np.ndarray | None = None  # the plan's lift per cycle (m, retract and excluded regions)
    events: list | None = None  # (t s, state, reason, text) of every state change (the last MAX_EVENTS)


def variant_run(name: str, tr: Trace, plan: StreamPlan, cell: SimCell, X_WI_true: np.ndarray, corr: Corrector,
                stock: HeightMap, misses: int, resumes: int, events: list) -> VariantRun:
    """The run of a variant from its trace: the true burr centre in the implant frame that moved with
    the patient's DRB, the plan at the corrector's plan time, forces and corrections in I."""
    from ronaf.compensation.online.messages import State

    t, X_IW, X_DW0 = tr.t, invert_pose(X_WI_true), invert_pose(cell.X_WD0)
    R = X_IW[:3, :3]
    # the true burr centre in the implant frame that moved with the patient's DRB: X_IW D(t)^-1 p_W
    # with D(t) = X_WD(t) X_DW0
    drift = cell.drift
    if drift is None:
        D = np.tile(cell.X_WD0 @ X_DW0, (len(t), 1, 1))
    elif hasattr(drift, "many"):  # X_WD(t) = drift(t) X_WD0, for all t at once
        D = drift.many(t) @ (cell.X_WD0 @ X_DW0)
    else:
        D = np.array([cell.X_WD(x) @ X_DW0 for x in t]).reshape(-1, 4, 4)
    p_undrifted = np.einsum("nji,nj->ni", D[:, :3, :3], tr.p_W - D[:, :3, 3])
    actual = p_undrifted @ R.T + X_IW[:3, 3]
    x = tr.tau / plan.dt  # plan.row_at for every cycle at once
    k = np.minimum(x.astype(int), plan.n - 2)
    w = np.clip(x - k, 0.0, 1.0)[:, None]
    planned = (1 - w) * plan.p_I[k] + w * plan.p_I[k + 1]
    force = cell.force
    periods, unsettled = getattr(force, "periods", 0), getattr(force, "unsettled", 0)
    by_value = {int(m): m for m in State}
    states = [by_value[m] for m in tr.mode.tolist()]
    return VariantRun(name, t, actual, planned, tr.F_W @ R.T, states, tr.row, misses,
                      bool(states) and states[-1] == State.FINISHED, float(t[-1]) if len(t) else 0.0, stock,
                      tr.cf @ R.T, tr.ct @ R.T, tr.fm @ R.T, 100.0 * unsettled / periods if periods else 0.0, tr.q, tr.fs,
                      tr.dfl, corr.state.reason.name.lower(), tr.bt, corr.map.arrays(), resumes, tr.mi, tr.up, events)


def run_variant(name: str, plan: StreamPlan, truth: WorldParams, X_WI_true: np.ndarray, config: CorrectorConfig,
                progress=None, material: str = "bone", tool_radius: float = 2.25e-3) -> VariantRun:
    """One variant in lockstep with the simulated clock (faster than real time), compiled a block of
    cycles at a time."""
    from ronaf.compensation.online.corrector import events_of

    cell, stock = variant_cell(plan, truth, X_WI_true, material, tool_radius)
    corr = Corrector(plan, cell.robot, config)
    recs, arrays = cell.records(), cell.force.stock_arrays()
    max_cycles = int(plan.duration / plan.dt * 1.5) + 500
    tr = empty_trace(max_cycles, cell.robot.nq)
    events, counts = np.zeros((MAX_EVENTS, 1 + corr._out.dtype["ev"].shape[1])), np.zeros(2, np.int64)
    op = operator_record(plan.dt)
    wout = cell._out
    q_set = plan.q[0].copy()
    k = 0
    while k >= 0:
        z_ft, z_vib, d_tr = cell.draws.refill(BLOCK)
        k = run_block(recs, arrays, corr._state, corr.config, corr.rows, corr._inp, corr._out, wout, q_set, z_ft, z_vib, d_tr,
                      tr, events, counts, op, k)
        if progress is not None:
            progress(min(corr.state.tau / plan.duration, 1.0))
    n = -k - 1
    ev = events[:int(counts[0])]
    said = [(float(tr.t[int(e[0])]),) + x for e, x in zip(ev, events_of(ev[:, 1:]))]
    return variant_run(name, cut_trace(tr, n), plan, cell, X_WI_true, corr, stock, 0, int(op[0]["resumes"]), said)


def run_variant_realtime(name: str, plan: StreamPlan, truth: WorldParams, X_WI_true: np.ndarray, config: CorrectorConfig,
                         listen: str, cell_name: str, progress=None, material: str = "bone",
                         tool_radius: float = 2.25e-3, wire=None, zenoh_config=None, robot: str | None = None) -> VariantRun:
    """One variant at wall-clock pace: the simulated cell and the streamer each tick on their own
    thread (as ``ronaf sim`` and ``ronaf serve`` do), the streamer's session listening on ``listen``,
    so another process can connect there and watch ``ronaf/<cell>/...`` (or, with the ros2 ``wire``
    profile, the ROS 2 topics). ``zenoh_config``: a file whose [zenoh] table both sessions take
    (TLS and access control). ``robot``: the cell behind a controller's interface ("rsi", "staubli")
    with ronaf's bridge in front of it (dryrun.robotside). Deadline misses are the streamer's and the
    cell's late ticks."""
    import threading
    import time

    import zenoh

    from ronaf.compensation.dryrun.robotside import robot_side
    from ronaf.compensation.service.config import make_config
    from ronaf.compensation.service.streamer import Streamer
    from ronaf.compensation.service.wire import Command
    from ronaf.compensation.sim.simnode import SimNode

    behind = dict(sensors=("ft", "tracker"), wall_clock=True, setpoints=None)  # the robot's state from the bridge

    cell, stock = variant_cell(plan, truth, X_WI_true, material, tool_radius)
    a = zenoh.open(make_config(listen=[listen], config_file=zenoh_config))
    b = zenoh.open(make_config(connect=[listen], config_file=zenoh_config))
    # the robot's watchdog at the streamer's own robot-stale limit: the threads share the machine
    hold = config.limits.robot_stale_cycles
    node = SimNode(b, cell, cell=cell_name, wire=wire, hold_cycles=hold, **({} if robot is None else behind))
    c = zenoh.open(make_config(connect=[listen], config_file=zenoh_config)) if robot else None
    side = robot_side(robot, node, c, wire, cell_name, hold)
    streamer = Streamer(a, cell=cell_name, robot=cell.robot, config=config, wire=wire)
    streamer.load(plan)
    corr = streamer.corrector
    tr = empty_trace(int(plan.duration / plan.dt * 1.5) + 5000, cell.robot.nq)
    n = [0]
    tick = node.tick

    def recorded_tick():
        step = tick()
        if n[0] < len(tr.t):
            _record(tr, n[0], cell._out[0], corr._state[0], corr.config[0], corr.rows, cell.n_ft)
            n[0] += 1
        return step

    node.tick = recorded_tick
    stop = threading.Event()
    threads = [threading.Thread(target=f, args=(stop,), daemon=True) for f in side.loops + [streamer.run]]
    for th in threads:
        th.start()
    op = operator_record(0.1)
    try:
        t_end = time.monotonic() + 20.0  # at once on an idle machine; discovery takes longer on a busy one
        while (streamer.latest.ft is None or streamer.latest.robot is None) and time.monotonic() < t_end:  # sensors flowing
            time.sleep(0.01)
        streamer.command(Command.START)
        t_end = time.monotonic() + plan.duration * 1.5 + 10.0
        while time.monotonic() < t_end:
            time.sleep(0.1)
            if progress is not None:
                progress(min(corr.state.tau / plan.duration, 1.0))
            s = corr._state[0]
            if (cmd := operator_command(op[0], int(s["mode"]), int(s["reason"]))) != 0:
                streamer.command(Command(cmd))
            if operator_ended(op[0], int(s["mode"]), int(s["reason"])):
                break
    finally:
        stop.set()
        for th in threads:
            th.join(timeout=2.0)
        streamer.close()
        side.close()
        node.close()
        for z in (a, b, c):
            if z is not None:
                z.close()
    misses = streamer.stats.deadline_misses + node.stats.deadline_misses
    return variant_run(name, cut_trace(tr, n[0]), plan, cell, X_WI_true, corr, stock, misses, int(op[0]["resumes"]), [])


def save_trace(run: VariantRun, path) -> None:
    """Everything a variant recorded per cycle, as compressed numpy arrays (SI, frame I; an .npz
    ``numpy.load`` reads), atomically: t, actual_I (true burr centre), planned_I, F_true_I, F_meas_I,
    corr_force_I, corr_tracker_I, plan_row, state (names), the milled height map (h, x0, y0, res),
    material_index, lift (m) and breakthroughs (the detector's running count)."""
    import zipfile

    from ronaf.models.io import atomic_write_bytes

    arrays = dict(t=run.t, actual_I=run.actual_I, planned_I=run.planned_I, F_true_I=run.F_true_I, F_meas_I=run.F_meas_I,
                  corr_force_I=run.corr_force_I, corr_tracker_I=run.corr_tracker_I, plan_row=run.plan_rows,
                  state=_state_names(run.state), milled_h=run.milled.h,
                  milled_origin=np.array([run.milled.x0, run.milled.y0]), milled_res=np.array(run.milled.res),
                  material_index=run.material_index, lift=run.lift, breakthroughs=run.detections)
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED, compresslevel=1) as z:  # level 1: a third of the time of 6
        for k, v in arrays.items():
            with z.open(f"{k}.npy", "w") as f:
                np.lib.format.write_array(f, np.asanyarray(v), allow_pickle=False)
    atomic_write_bytes(path, buf.getvalue())


def _state_names(states: list) -> np.ndarray:
    """The states' names (lower case), as one array."""
    from ronaf.compensation.online.messages import State

    order = list(State)
    where = {m: i for i, m in enumerate(order)}
    return np.array([m.name.lower() for m in order])[np.array([where[m] for m in states], np.intp)]


@warms_up
def _warm_up() -> None:
    """The lockstep on a plan of a few rows at the nominal pose, above the bone and into it."""
    from ronaf.compensation.sim.simworld import world_params
    from ronaf.models.robot import Robot

    robot = Robot()
    X_WI = robot.X_WT(robot.nominal_q)
    n = 64
    p_I = np.column_stack([np.zeros(n), np.linspace(0.0, 1e-3, n), np.linspace(3e-3, 1.5e-3, n)])
    q = np.tile(robot.nominal_q, (n, 1))
    plan = StreamPlan(np.arange(n) * 0.004, p_I, p_I.copy(), np.zeros((n, 3)), q, X_WI, None, 0.004)
    run_variant("warm-up", plan, world_params({"drift_mm": 0.1}), X_WI, CorrectorConfig())
