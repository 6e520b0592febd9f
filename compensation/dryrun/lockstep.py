"""Running one variant: the streamer and the simulated cell in lockstep over embedded zenoh (or as separate nodes in real time), with a trace of every cycle."""

from __future__ import annotations

import io
import time
from dataclasses import dataclass

import numpy as np

from ronaf.compensation.sim.world import WorldParams, variant_cell
from ronaf.compensation.online.settings import CorrectorConfig
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.sim.cell import SimCell
from ronaf.models.milling import HeightMap
from ronaf.models.poses import invert_pose


class Lockstep:
    """Streamer and SimNode over embedded zenoh, advanced one period at a time on the simulated
    clock: the cell publishes its sensors, the streamer ticks once they have arrived, the cell
    waits for the setpoint. ``misses`` counts periods in which a message did not arrive in time.

    ``shared_session``: both nodes on one embedded zenoh session (one peer; the default). Every
    message still goes through zenoh (key expressions, encoding, the streamer's validation), but a
    local delivery takes ~3 us where a hop between two sessions over loopback takes ~100 us, and the
    lockstep waits for two per period. False: one session (peer) per node, connected over loopback."""

    def __init__(self, plan: StreamPlan, cell: SimCell, config: CorrectorConfig, port: int,
                 shared_session: bool = True) -> None:
        import zenoh

        from ronaf.compensation.service.config import make_config
        from ronaf.compensation.sim.simnode import SimNode
        from ronaf.compensation.service.streamer import Streamer

        self.a = zenoh.open(make_config(listen=[f"tcp/127.0.0.1:{port}"]))
        self.b = self.a if shared_session else zenoh.open(make_config(connect=[f"tcp/127.0.0.1:{port}"]))
        # both nodes polled: the inputs queue in zenoh channels and this thread handles them, so the
        # whole cycle runs on one Python thread
        self.node = SimNode(self.b, cell, ft_latest_only=True, polled=True)  # the streamer's inputs are the same
        self.streamer = Streamer(self.a, robot=cell.robot, config=config, polled=True)
        self.streamer.load(plan)
        self.misses = 0
        if not shared_session:
            time.sleep(0.3)  # the second session's connection and its subscribers' routes (one session delivers at once)

    @staticmethod
    def _wait(cond, poll, timeout: float = 0.5) -> bool:
        """Handle queued messages until cond() holds (at once in a shared session, where a put
        delivers into the channel before it returns; over loopback the message is on its way)."""
        t_end = time.perf_counter() + timeout
        while True:
            poll()
            if cond():
                return True
            if time.perf_counter() > t_end:
                return False
            time.sleep(0)

    def cycle(self, command=None):
        n_set = self.node.setpoints
        step = self.node.tick()
        seq_robot = self.node.sequencer.seq.get("robot", 0)
        if not self._wait(lambda: self.streamer.latest.robot is not None and self.streamer.latest.robot.seq >= seq_robot,
                          self.streamer.poll):
            self.misses += 1
        if command is not None:
            self.streamer.command(command)
        sp = self.streamer.tick(now=step.t)
        if sp is not None and not self._wait(lambda: self.node.setpoints > n_set, self.node.poll):
            self.misses += 1
        return step, sp

    def close(self) -> None:
        self.streamer.close()
        self.node.close()
        self.a.close()
        if self.b is not self.a:
            self.b.close()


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


class _Trace:
    """Per-cycle record of a variant: the simulator's truth and the corrector's state. Each cycle
    stores the raw values (W, plan time); ``run`` maps them into the implant frame I at once."""

    def __init__(self, plan: StreamPlan, cell: SimCell, X_WI_true: np.ndarray) -> None:
        self.plan, self.cell = plan, cell
        self.X_IW, self.X_DW0 = invert_pose(X_WI_true), invert_pose(cell.X_WD0)
        self.rows: dict[str, list] = {k: [] for k in ("t", "p_W", "tau", "F_W", "state", "row", "cf", "ct", "fm", "q",
                                                      "fs", "dfl", "bt", "mi", "up")}

    def add(self, step, corr) -> None:
        st, r = corr.state, self.rows
        r["t"].append(step.t)
        r["p_W"].append(step.X_WT_actual[:3, 3].copy())
        r["tau"].append(st.tau)
        r["F_W"].append(step.F_W.copy())
        r["state"].append(st.mode)
        r["row"].append(st.index)
        r["cf"].append(st.corr_force.copy())
        r["ct"].append(st.corr_tracker.copy())
        r["fm"].append(st.F_W.copy())
        r["q"].append(step.q_meas)
        r["fs"].append(step.ft[-1].wrench_S[:3] if step.ft else np.full(3, np.nan))
        r["dfl"].append(step.deflection_W if step.deflection_W is not None else np.zeros(3))
        r["bt"].append(st.breakthroughs)
        r["mi"].append(corr.detector.index)
        r["up"].append(st.retract + corr.lift_at())

    def run(self, name: str, misses: int, finished: bool, stock: HeightMap, reason: str = "none", corrector=None,
            resumes: int = 0) -> VariantRun:
        r, plan = self.rows, self.plan
        t = np.array(r["t"])
        R = self.X_IW[:3, :3]
        to_I = lambda key: np.array(r[key]).reshape(-1, 3) @ R.T  # noqa: E731 - directions W -> I
        # the true burr centre in the implant frame that moved with the patient's DRB: X_IW D(t)^-1 p_W
        # with D(t) = X_WD(t) X_DW0
        drift = self.cell.drift
        if drift is None:
            D = np.tile(self.cell.X_WD0 @ self.X_DW0, (len(t), 1, 1))
        elif hasattr(drift, "many"):  # X_WD(t) = drift(t) X_WD0, for all t at once
            D = drift.many(t) @ (self.cell.X_WD0 @ self.X_DW0)
        else:
            D = np.array([self.cell.X_WD(x) @ self.X_DW0 for x in t]).reshape(-1, 4, 4)
        p_W = np.array(r["p_W"]).reshape(-1, 3)
        p_undrifted = np.einsum("nji,nj->ni", D[:, :3, :3], p_W - D[:, :3, 3])
        actual = p_undrifted @ R.T + self.X_IW[:3, 3]
        # the planned centre at the corrector's plan time
        x = np.asarray(r["tau"], float) / plan.dt  # plan.row_at for every cycle at once
        k = np.minimum(x.astype(int), plan.n - 2)
        w = np.clip(x - k, 0.0, 1.0)[:, None]
        planned = (1 - w) * plan.p_I[k] + w * plan.p_I[k + 1]
        force = self.cell.force  # MillingForce counts the periods its fixed point left unsettled
        periods, unsettled = getattr(force, "periods", 0), getattr(force, "unsettled", 0)
        return VariantRun(name, t, actual, planned, to_I("F_W"), r["state"], np.array(r["row"]), misses, finished,
                          float(t[-1]) if len(t) else 0.0, stock, to_I("cf"), to_I("ct"), to_I("fm"),
                          100.0 * unsettled / periods if periods else 0.0, np.array(r["q"]).reshape(len(t), -1),
                          np.array(r["fs"]).reshape(-1, 3), np.array(r["dfl"]).reshape(-1, 3), reason,
                          np.array(r["bt"], int), corrector.map.arrays() if corrector is not None else None, resumes,
                          np.array(r["mi"], float), np.array(r["up"], float))


def run_variant(name: str, plan: StreamPlan, truth: WorldParams, X_WI_true: np.ndarray, config: CorrectorConfig,
                port: int, progress=None, material: str = "bone", tool_radius: float = 2.25e-3) -> VariantRun:
    """One variant in lockstep with the simulated clock (faster than real time)."""
    from ronaf.compensation.service.wire import Command, State

    cell, stock = variant_cell(plan, truth, X_WI_true, material, tool_radius)
    ls = Lockstep(plan, cell, config, port)
    trace = _Trace(plan, cell, X_WI_true)
    corr = ls.streamer.corrector
    operator = Operator(plan.dt)
    max_cycles = int(plan.duration / plan.dt * 1.5) + 500
    finished = False
    try:
        for k in range(max_cycles):
            step, _ = ls.cycle(Command.START if k == 1 else operator.command(corr.state))
            trace.add(step, corr)
            if progress is not None and k % 100 == 0:
                progress(min(corr.state.tau / plan.duration, 1.0))
            if operator.ended(corr.state) and k > 2:
                finished = corr.state.mode == State.FINISHED
                break
    finally:
        ls.close()
    return trace.run(name, ls.misses, finished, stock, corr.state.reason.name.lower(), corr, operator.resumes)


class Operator:
    """The dry run's operator: after a breakthrough the stream pauses, retracted; the operator looks
    for ``wait_s`` and resumes (the plan goes on with the region lifted over), at most
    ``max_resumes`` times. Any other pause or stop ends the run."""

    def __init__(self, dt: float, wait_s: float = 0.5, max_resumes: int = 20) -> None:
        self.wait, self.max_resumes, self.resumes, self._paused = int(round(wait_s / dt)), max_resumes, 0, 0

    def _breakthrough_pause(self, st) -> bool:
        from ronaf.compensation.online.safety import Reason
        from ronaf.compensation.service.wire import State

        return st.mode == State.PAUSED and st.reason == Reason.BREAKTHROUGH and self.resumes < self.max_resumes

    def command(self, st):
        """RESUME once a breakthrough pause has lasted ``wait_s``; else None."""
        from ronaf.compensation.service.wire import Command

        if not self._breakthrough_pause(st):
            self._paused = 0
            return None
        self._paused += 1
        if self._paused < self.wait:
            return None
        self._paused, self.resumes = 0, self.resumes + 1
        return Command.RESUME

    def ended(self, st) -> bool:
        from ronaf.compensation.service.wire import State

        return st.mode in (State.FINISHED, State.STOPPED) or (st.mode == State.PAUSED and not self._breakthrough_pause(st))


def run_variant_realtime(name: str, plan: StreamPlan, truth: WorldParams, X_WI_true: np.ndarray, config: CorrectorConfig,
                         listen: str, cell_name: str, progress=None, material: str = "bone",
                         tool_radius: float = 2.25e-3, wire=None, zenoh_config=None) -> VariantRun:
    """One variant at wall-clock pace: the simulated cell and the streamer each tick on their own
    thread (as ``ronaf sim`` and ``ronaf serve`` do), the streamer's session listening on ``listen``,
    so another process can connect there and watch ``ronaf/<cell>/...`` (or, with the ros2 ``wire``
    profile, the ROS 2 topics). ``zenoh_config``: a file whose [zenoh] table both sessions take
    (TLS and access control). Deadline misses are the streamer's and the cell's late ticks."""
    import threading

    import zenoh

    from ronaf.compensation.service.config import make_config
    from ronaf.compensation.sim.simnode import SimNode
    from ronaf.compensation.service.streamer import Streamer
    from ronaf.compensation.service.wire import Command, State

    cell, stock = variant_cell(plan, truth, X_WI_true, material, tool_radius)
    a = zenoh.open(make_config(listen=[listen], config_file=zenoh_config))
    b = zenoh.open(make_config(connect=[listen], config_file=zenoh_config))
    node = SimNode(b, cell, cell=cell_name, wire=wire)
    streamer = Streamer(a, cell=cell_name, robot=cell.robot, config=config, wire=wire)
    streamer.load(plan)
    corr = streamer.corrector
    trace = _Trace(plan, cell, X_WI_true)
    tick = node.tick

    def recorded_tick():
        step = tick()
        trace.add(step, corr)
        return step

    node.tick = recorded_tick
    stop = threading.Event()
    threads = [threading.Thread(target=node.run, args=(stop,), daemon=True),
               threading.Thread(target=streamer.run, args=(stop,), daemon=True)]
    for th in threads:
        th.start()
    try:
        t_end = time.monotonic() + 20.0  # at once on an idle machine; discovery takes longer on a busy one
        while (streamer.latest.ft is None or streamer.latest.robot is None) and time.monotonic() < t_end:  # sensors flowing
            time.sleep(0.01)
        streamer.command(Command.START)
        operator = Operator(0.1)
        t_end = time.monotonic() + plan.duration * 1.5 + 10.0
        while time.monotonic() < t_end:
            time.sleep(0.1)
            if progress is not None:
                progress(min(corr.state.tau / plan.duration, 1.0))
            if (cmd := operator.command(corr.state)) is not None:
                streamer.command(cmd)
            if operator.ended(corr.state):
                break
    finally:
        stop.set()
        for th in threads:
            th.join(timeout=2.0)
        streamer.close()
        node.close()
        a.close()
        b.close()
    misses = streamer.stats.deadline_misses + node.stats.deadline_misses
    return trace.run(name, misses, corr.state.mode == State.FINISHED, stock, corr.state.reason.name.lower(), corr,
                     operator.resumes)


def variant_job(name: str, plan: StreamPlan, truth: WorldParams, X_WI_true: np.ndarray, config: CorrectorConfig, port: int,
                material: str, tool_radius: float, shared=None) -> VariantRun:
    """run_variant in a worker process; progress (0..1) goes to ``shared[name]``."""

    def progress(frac: float) -> None:
        if shared is not None:
            shared[name] = frac

    run = run_variant(name, plan, truth, X_WI_true, config, port, progress, material, tool_radius)
    progress(1.0)
    return run


def save_trace(run: VariantRun, path) -> None:
    """Everything a variant recorded per cycle, as compressed numpy arrays (SI, frame I), atomically:
    t, actual_I (true burr centre), planned_I, F_true_I, F_meas_I, corr_force_I, corr_tracker_I,
    plan_row, state (names), the milled height map (h, x0, y0, res), material_index, lift (m) and
    breakthroughs (the detector's running count)."""
    from ronaf.models.io import atomic_write_bytes

    buf = io.BytesIO()
    np.savez_compressed(buf, t=run.t, actual_I=run.actual_I, planned_I=run.planned_I, F_true_I=run.F_true_I,
                        F_meas_I=run.F_meas_I, corr_force_I=run.corr_force_I, corr_tracker_I=run.corr_tracker_I,
                        plan_row=run.plan_rows, state=np.array([m.name.lower() for m in run.state]),
                        milled_h=run.milled.h, milled_origin=np.array([run.milled.x0, run.milled.y0]),
                        milled_res=np.array(run.milled.res), material_index=run.material_index, lift=run.lift,
                        breakthroughs=run.detections)
    atomic_write_bytes(path, buf.getvalue())
