"""The dry run: the whole workflow against the simulated cell, four ways, with a report.

1. Calibrate on the simulated cell as a user would: the stiffness from pushes, the tool by pivoting,
   robot-tracker registration from tool-tip points, the patient/implant frame from landmarks
   touched with the burr (seen by the tracker). Nothing of the simulator's truth is used after that.
2. Plan with what was identified, then stream each variant through the real service code over
   embedded zenoh (two peer sessions on loopback, lockstep with the simulated clock, so faster
   than real time) into the simulated cell, whose "true" parameters come from the config's [sim]:
   none (no compensation), paper (the paper's diagonal stiffness, correction from the measured
   force only), precomp (pre-compensation alone), full (pre-compensation + online correction from
   F/T and tracker).
3. Score against the plan and write metrics.json and a self-contained report.html.
"""

from __future__ import annotations

import base64
import io
import time
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial import cKDTree

from ronaf.compensation.calibration.experiments import calibrate_tool, simulate_push_experiment, simulate_robot_tracker, simulate_tool_pivot
from ronaf.compensation.calibration.identify import identify
from ronaf.compensation.online.corrector import CorrectorConfig, nearest_rotation
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.calibration.registration import assess, paired_point
from ronaf.models.cell import MillingForce, SimCell
from ronaf.models.errors import RonafValueError
from ronaf.models.milling import MATERIALS, CuttingForceModel, HeightMap
from ronaf.models.poses import invert_pose, make_pose
from ronaf.models.sensors import TrackerConfig
from ronaf.models.stiffness import JointStiffness, Scaled

MM = 1e-3
VARIANTS = ("none", "paper", "precomp", "full")


@dataclass(frozen=True)
class SimTruth:
    """The simulated world's true parameters ([sim] table)."""

    seed: int = 0
    force_scale: float = 1.2
    compliance_scale: float = 1.1
    tracker_noise_mm: float = 0.05
    drift_mm: float = 0.1
    drift_time_s: float = 60.0

    @classmethod
    def from_config(cls, cfg: dict) -> "SimTruth":
        sim = cfg.get("sim", {})
        unknown = set(sim) - set(cls.__dataclass_fields__)
        if unknown:
            raise RonafValueError(f"[sim]: unknown keys {sorted(unknown)} (known: {sorted(cls.__dataclass_fields__)})")
        t = cls(**sim)
        if not (t.force_scale > 0 and t.compliance_scale > 0 and t.tracker_noise_mm >= 0 and t.drift_time_s > 0):
            raise RonafValueError("[sim]: force_scale and compliance_scale must be > 0, tracker_noise_mm >= 0")
        return t


def true_X_WI(robot) -> np.ndarray:
    """Where the implant really is: a little off the nominal pose, turned 8 degrees about z."""
    c, s = np.cos(np.radians(8)), np.sin(np.radians(8))
    R = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
    return make_pose(R, robot.X_WT(robot.nominal_q)[:3, 3] + np.array([0.004, -0.003, -0.002]))


_EYE4 = np.eye(4)
_EYE4.setflags(write=False)


@dataclass(frozen=True)
class LinearDrift:
    """The patient's slow shift in W: along x by ``d`` (m), linearly over ``T`` (s), then held."""

    d: float
    T: float

    def __call__(self, t: float) -> np.ndarray:
        """The shift at time t (s) as a 4x4 applied in W."""
        X = _EYE4.copy()  # asked once per period: np.eye alone costs 2 us
        X[0, 3] = self.d * min(t / self.T, 1.0)
        return X

    def many(self, t: np.ndarray) -> np.ndarray:
        """The shifts at the times t (n,), (n, 4, 4) at once."""
        X = np.tile(np.eye(4), (len(t), 1, 1))
        X[:, 0, 3] = self.d * np.minimum(np.asarray(t, float) / self.T, 1.0)
        return X


def make_cell(truth: SimTruth, X_WI: np.ndarray, dt: float = 0.004) -> SimCell:
    drift = LinearDrift(truth.drift_mm * MM, truth.drift_time_s) if truth.drift_mm else None
    cell = SimCell(compliance=Scaled(JointStiffness(), truth.compliance_scale), dt=dt, seed=truth.seed, drift=drift,
                   tracker_config=TrackerConfig(noise_rms=truth.tracker_noise_mm * MM))
    cell.X_WD0 = X_WI @ make_pose(np.eye(3), np.array([0.03, 0.02, 0.0]))  # the patient DRB on the skull
    return cell


# ----------------------------------------------------------------------------- calibration
@dataclass
class Calibration:
    stiffness: dict
    X_MT: np.ndarray
    X_WO: np.ndarray
    X_WI: np.ndarray
    X_DI: np.ndarray
    figures: dict = field(default_factory=dict)


def _landmarks_I(p_I: np.ndarray) -> np.ndarray:
    """Five landmarks in I around the bed on the bone surface (z = 0) and one at the bed's centre."""
    lo, hi = p_I[:, :2].min(0) - 3e-3, p_I[:, :2].max(0) + 3e-3
    c = 0.5 * (lo + hi)
    return np.array([[lo[0], lo[1], 0], [hi[0], lo[1], 0], [hi[0], hi[1], 0], [lo[0], hi[1], 0], [c[0], c[1], 0.002]])


def calibrate(truth: SimTruth, X_WI_true: np.ndarray, bed_I: np.ndarray, log=print) -> Calibration:
    """The user's calibration workflow on the simulated cell (the truth only moves the world). The
    patient holds still while it is registered; its drift belongs to the milling runs."""
    from dataclasses import replace

    cell = make_cell(replace(truth, drift_mm=0.0), X_WI_true)
    robot = cell.robot
    q0 = robot.nominal_q
    poses = [q0 + np.deg2rad(d) for d in ([0, 0, 0, 0, 0, 0], [20, -10, 10, 30, 10, -30], [-20, 10, -15, -30, -10, 30],
                                          [10, 15, -20, 60, 20, 45], [-10, -15, 20, -45, -15, -60])]
    dirs = np.vstack([np.eye(3), -np.eye(3), np.array([[1, 1, 0], [0, 1, 1], [1, 0, 1]]) / np.sqrt(2)])
    ident = identify(simulate_push_experiment(cell, poses, 25.0 * dirs), robot)
    log(f"stiffness       k {' '.join(f'{v / 1e3:.2f}' for v in ident.k)} N/mm; joint model R^2 "
        f"{ident.r2_joint.min() if ident.r2_joint is not None else float('nan'):.4f}")
    piv_poses, p0, px, py, R_OM = simulate_tool_pivot(cell)
    X_MT, piv = calibrate_tool(piv_poses, p0, px, py, R_OM)
    log(f"tool pivot      {piv.n_poses} poses, spread {piv.angular_spread_deg:.0f} deg, RMS {piv.rms_error * 1e3:.3f} mm")
    reg_rt, _, _ = simulate_robot_tracker(cell, X_MT)
    X_WO = reg_rt.X_AB
    log(f"robot-tracker   FRE {reg_rt.fre * 1e3:.3f} mm over {reg_rt.n} points")
    # patient: touch each landmark with the burr (a surgeon guides the robot there), read the tracker
    L_I = _landmarks_I(bed_I)
    measured_W, X_OD = [], []
    from ronaf.compensation.calibration.experiments import _hold  # the same settle-and-average as the other procedures

    q = q0
    for p in L_I:
        X_t = X_WI_true @ make_pose(np.eye(3), p)
        X_t[:3, :3] = robot.X_WT(q0)[:3, :3]
        q = robot.ik_pose(X_t, q)
        _, tool_poses = _hold(cell, q, 0.3, "tool")
        _, drb = _hold(cell, q, 0.3, "patient")
        measured_W.append(np.mean([(X_WO @ X @ X_MT)[:3, 3] for X in tool_poses], axis=0))
        X_OD.extend(drb)
    reg = paired_point(np.array(measured_W), L_I)
    verdict = assess(reg, L_I, np.zeros(3), fle=max(truth.tracker_noise_mm, 0.05) * MM / 3)
    log(f"patient         FRE {reg.fre * 1e3:.3f} mm, expected TRE {verdict.tre * 1e3:.3f} mm: {'GO' if verdict.go else 'NO-GO'}")
    if not verdict.go:
        raise RonafValueError(f"patient registration is a no-go: {verdict.reason}")
    X_WI = reg.X_AB
    # the patient's DRB while it held still, averaged over every frame taken (one frame alone is off
    # by the tracker's noise, ~0.05 mm, and the tracker loop would carry that offset all run)
    X_OD_mean = np.mean(X_OD, axis=0)
    X_OD_mean[:3, :3] = nearest_rotation(X_OD_mean[:3, :3])
    X_DI = invert_pose(X_OD_mean) @ invert_pose(X_WO) @ X_WI
    return Calibration(ident.to_json(), X_MT, X_WO, X_WI, X_DI)


# ----------------------------------------------------------------------------- running a variant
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

        from ronaf.compensation.service.nodes import SimNode, Streamer, make_config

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
        seq_robot = self.node._seq.seq.get("robot", 0)
        if not self._wait(lambda: self.streamer.latest.robot is not None and self.streamer.latest.robot.seq >= seq_robot,
                          self.streamer.poll):
            self.misses += 1
        if command is not None:
            with self.streamer.lock:
                self.streamer._command = command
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


def true_stock(plan: StreamPlan, r: float, res: float = 0.1e-3) -> HeightMap:
    """Fresh bone (flat at z = 0 in I) over the bed plus a margin."""
    lo, hi = plan.p_I[:, :2].min(0) - r - 1e-3, plan.p_I[:, :2].max(0) + r + 1e-3
    return HeightMap.flat(lo, hi, res)


def attach_true_force(cell: SimCell, plan: StreamPlan, X_WI_true: np.ndarray, force_scale: float, material: str,
                      tool_radius: float) -> HeightMap:
    """Make the cell's force the cutting model on the stock the burr really meets (true over nominal
    ``force_scale``), in the implant frame that moves with the patient's DRB; return the stock."""
    X_DW0 = invert_pose(cell.X_WD0)
    X_WI_at = lambda t: cell.X_WD(t) @ X_DW0 @ X_WI_true  # noqa: E731
    stock = true_stock(plan, tool_radius)
    cell.force = MillingForce(stock, X_WI_at, CuttingForceModel(MATERIALS[material], tool_radius, force_scale), plan.dt)
    return stock


class _Trace:
    """Per-cycle record of a variant: the simulator's truth and the corrector's state. Each cycle
    stores the raw values (W, plan time); ``run`` maps them into the implant frame I at once."""

    def __init__(self, plan: StreamPlan, cell: SimCell, X_WI_true: np.ndarray) -> None:
        self.plan, self.cell = plan, cell
        self.X_IW, self.X_DW0 = invert_pose(X_WI_true), invert_pose(cell.X_WD0)
        self.rows: dict[str, list] = {k: [] for k in ("t", "p_W", "tau", "F_W", "state", "row", "cf", "ct", "fm")}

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

    def run(self, name: str, misses: int, finished: bool, stock: HeightMap) -> VariantRun:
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
                          100.0 * unsettled / periods if periods else 0.0)


def variant_cell(plan: StreamPlan, truth: SimTruth, X_WI_true: np.ndarray, material: str,
                 tool_radius: float) -> tuple[SimCell, HeightMap]:
    """A fresh simulated cell cutting fresh bone, the arm at the plan's first setpoint."""
    cell = make_cell(truth, X_WI_true, plan.dt)
    stock = attach_true_force(cell, plan, X_WI_true, truth.force_scale, material, tool_radius)
    cell.reset(plan.q[0])
    return cell, stock


def run_variant(name: str, plan: StreamPlan, truth: SimTruth, X_WI_true: np.ndarray, config: CorrectorConfig,
                port: int, progress=None, material: str = "bone", tool_radius: float = 2.25e-3) -> VariantRun:
    """One variant in lockstep with the simulated clock (faster than real time)."""
    from ronaf.compensation.service.wire import Command, State

    cell, stock = variant_cell(plan, truth, X_WI_true, material, tool_radius)
    ls = Lockstep(plan, cell, config, port)
    trace = _Trace(plan, cell, X_WI_true)
    corr = ls.streamer.corrector
    max_cycles = int(plan.duration / plan.dt * 1.5) + 500
    finished = False
    try:
        for k in range(max_cycles):
            step, _ = ls.cycle(Command.START if k == 1 else None)
            trace.add(step, corr)
            if progress is not None and k % 100 == 0:
                progress(min(corr.state.tau / plan.duration, 1.0))
            if corr.state.mode in (State.FINISHED, State.STOPPED, State.PAUSED) and k > 2:
                finished = corr.state.mode == State.FINISHED
                break
    finally:
        ls.close()
    return trace.run(name, ls.misses, finished, stock)


def run_variant_realtime(name: str, plan: StreamPlan, truth: SimTruth, X_WI_true: np.ndarray, config: CorrectorConfig,
                         listen: str, cell_name: str, progress=None, material: str = "bone",
                         tool_radius: float = 2.25e-3) -> VariantRun:
    """One variant at wall-clock pace: the simulated cell and the streamer each tick on their own
    thread (as ``ronaf sim`` and ``ronaf serve`` do), the streamer's session listening on ``listen``,
    so another process can connect there and watch ``ronaf/<cell>/...``. Deadline misses are the
    streamer's and the cell's late ticks."""
    import threading

    import zenoh

    from ronaf.compensation.service.nodes import SimNode, Streamer, make_config
    from ronaf.compensation.service.wire import Command, State

    cell, stock = variant_cell(plan, truth, X_WI_true, material, tool_radius)
    a = zenoh.open(make_config(listen=[listen]))
    b = zenoh.open(make_config(connect=[listen]))
    node = SimNode(b, cell, cell=cell_name)
    streamer = Streamer(a, cell=cell_name, robot=cell.robot, config=config)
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
        t_end = time.monotonic() + 5.0
        while streamer.latest.ft is None and time.monotonic() < t_end:  # the sensors are flowing
            time.sleep(0.01)
        with streamer.lock:
            streamer._command = Command.START
        t_end = time.monotonic() + plan.duration * 1.5 + 10.0
        while time.monotonic() < t_end:
            time.sleep(0.1)
            if progress is not None:
                progress(min(corr.state.tau / plan.duration, 1.0))
            if corr.state.mode in (State.FINISHED, State.STOPPED, State.PAUSED):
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
    return trace.run(name, misses, corr.state.mode == State.FINISHED, stock)


def variant_job(name: str, plan: StreamPlan, truth: SimTruth, X_WI_true: np.ndarray, config: CorrectorConfig, port: int,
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
    plan_row, state (names), and the milled height map (h, x0, y0, res)."""
    from ronaf.models.io import atomic_write_bytes

    buf = io.BytesIO()
    np.savez_compressed(buf, t=run.t, actual_I=run.actual_I, planned_I=run.planned_I, F_true_I=run.F_true_I,
                        F_meas_I=run.F_meas_I, corr_force_I=run.corr_force_I, corr_tracker_I=run.corr_tracker_I,
                        plan_row=run.plan_rows, state=np.array([m.name.lower() for m in run.state]),
                        milled_h=run.milled.h, milled_origin=np.array([run.milled.x0, run.milled.y0]),
                        milled_res=np.array(run.milled.res))
    atomic_write_bytes(path, buf.getvalue())


# ----------------------------------------------------------------------------- scoring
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


# ----------------------------------------------------------------------------- the report
def error_grid(p: np.ndarray, e: np.ndarray, lo: np.ndarray, hi: np.ndarray, cell: float = 0.1e-3) -> tuple[np.ndarray, list]:
    """The largest of the errors ``e`` (any unit) of the points ``p`` (N, 3, m, frame I) in each
    ``cell`` x ``cell`` square of the top view from ``lo`` to ``hi`` (x, y, m): (G (nx, ny), NaN where
    no point fell; extent [x0, x1, y0, y1] in mm for imshow). Points outside are left out."""
    n = np.maximum(np.ceil((np.asarray(hi) - lo) / cell).astype(int), 1)
    ij = np.floor((p[:, :2] - lo) / cell).astype(int)
    inside = np.all((ij >= 0) & (ij < n), axis=1)
    G = np.full(n, np.nan)
    np.fmax.at(G, (ij[inside, 0], ij[inside, 1]), np.asarray(e, float)[inside])  # fmax: NaN (no point yet) loses
    x1, y1 = lo + n * cell
    return G, [lo[0] * 1e3, x1 * 1e3, lo[1] * 1e3, y1 * 1e3]


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=100)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return base64.b64encode(buf.getvalue()).decode()


def report_html(runs: dict, metrics: dict, plan: StreamPlan, planned: HeightMap, r: float, title: str) -> str:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = []
    full, none = runs["full"], runs["none"]
    # Fig. 6: per axis planned (expected) position, force, corrected (actual) position over time
    fig, ax = plt.subplots(3, 2, figsize=(12, 8), sharex=True)
    for i, a in enumerate("xyz"):
        ax[i, 0].plot(none.t, none.actual_I[:, i] * 1e3, lw=0.6, label="none (uncorrected)", color="tab:red")
        ax[i, 0].plot(full.t, full.actual_I[:, i] * 1e3, lw=0.6, label="full (corrected)", color="tab:green")
        ax[i, 0].plot(full.t, full.planned_I[:, i] * 1e3, lw=0.6, ls="--", label="planned (expected)", color="k")
        ax[i, 0].set_ylabel(f"{a} [mm]")
        ax[i, 1].plot(full.t, full.F_true_I[:, i], lw=0.6, color="tab:blue")
        ax[i, 1].set_ylabel(f"F{a} [N]")
    ax[0, 0].legend(fontsize=7, loc="upper right")  # "best" would search 400k points for a place
    ax[2, 0].set_xlabel("t [s]")
    ax[2, 1].set_xlabel("t [s]")
    fig.suptitle("Fig. 6: burr centre per axis (implant frame) and the force on the tool")
    fig.tight_layout()
    figs.append(("Position and force over time (paper's Fig. 6)", _png(fig)))
    # Fig. 7: side view X/Z, planned against effective
    fig, ax = plt.subplots(figsize=(12, 4))
    for name, c in (("none", "tab:red"), ("paper", "tab:orange"), ("precomp", "tab:purple"), ("full", "tab:green")):
        run = runs[name]
        sel = run.actual_I[:, 2] - r < 0.5e-3
        ax.plot(run.actual_I[sel, 0] * 1e3, run.actual_I[sel, 2] * 1e3, ".", ms=0.5, color=c, label=name)
    sel = plan.p_I[:, 2] - r < 0.5e-3
    ax.plot(plan.p_I[sel, 0] * 1e3, plan.p_I[sel, 2] * 1e3, ".", ms=0.5, color="k", label="planned")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("z of the burr centre [mm]")
    ax.legend(markerscale=10, fontsize=8, loc="upper right")
    fig.suptitle("Fig. 7: side view, planned against effective path")
    fig.tight_layout()
    figs.append(("Side view X/Z (paper's Fig. 7)", _png(fig)))
    # error map (top view coloured by error) for none and full: the worst distance in each 0.1 mm cell
    tree = cKDTree(plan.p_I)
    fig, ax = plt.subplots(1, 2, figsize=(12, 4.5))
    lo, hi = plan.p_I[:, :2].min(0) - r, plan.p_I[:, :2].max(0) + r
    for a, name in zip(ax, ("none", "full")):
        run = runs[name]
        p = run.actual_I[run.actual_I[:, 2] - r < 0]
        G, extent = error_grid(p, tree.query(p)[0] * 1e3, lo, hi)
        im = a.imshow(G.T, origin="lower", extent=extent, cmap="viridis", vmin=0, interpolation="nearest",
                      vmax=max(0.05, metrics["variants"]["none"]["p95_error_mm"]))
        a.set_title(f"{name}: worst distance to the planned path [mm]")
        a.set_xlabel("x [mm]")
        plt.colorbar(im, ax=a)
    fig.tight_layout()
    figs.append(("Error map on the bed (top view)", _png(fig)))
    # milled surface against the planned bed: a section through the middle
    fig, ax = plt.subplots(figsize=(12, 3.5))
    milled, milled_none = full.milled, none.milled
    x, y = planned.coords()
    j = int(np.argmin(np.abs(y - np.median(plan.p_I[:, 1]))))
    ax.plot(x * 1e3, planned.h[:, j] * 1e3, "k", lw=1, label="planned bed")
    ax.plot(x * 1e3, milled_none.h[:, j] * 1e3, color="tab:red", lw=0.8, label="milled, none")
    ax.plot(x * 1e3, milled.h[:, j] * 1e3, color="tab:green", lw=0.8, label="milled, full")
    ax.set_xlabel("x [mm]")
    ax.set_ylabel("bone surface z [mm]")
    ax.legend(fontsize=8)
    fig.suptitle(f"Milled surface against the planned bed (section at y = {y[j] * 1e3:.1f} mm)")
    fig.tight_layout()
    figs.append(("Milled surface against the planned bed", _png(fig)))
    cols = ["max_error_mm", "rms_error_mm", "p95_error_mm", "max_tracking_error_mm", "max_overcut_mm", "max_force_n", "milling_time_s", "deadline_misses", "sim_unsettled_pct", "final_state"]
    rows = "".join("<tr><td>" + n + "</td>" + "".join(f"<td>{metrics['variants'][n][c]:.3f}</td>" if isinstance(metrics['variants'][n][c], float)
                                                     else f"<td>{metrics['variants'][n][c]}</td>" for c in cols) + "</tr>" for n in VARIANTS)
    head = "".join(f"<th>{c}</th>" for c in cols)
    imgs = "".join(f"<h2>{t}</h2><img src='data:image/png;base64,{b}' style='max-width:100%'>" for t, b in figs)
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>ronaf dry run</title>
<style>body{{font-family:sans-serif;max-width:1250px;margin:auto}}table{{border-collapse:collapse}}td,th{{border:1px solid #999;padding:4px 8px;text-align:right}}</style>
</head><body><h1>ronaf dry run: {title}</h1>
<p>Errors are distances of the actual burr centre from the planned path while the burr is in the bone (a lag along the
path only shifts timing); overcut is how much deeper than the planned bed the burr cut (toward the dura). Variants:
<b>none</b> no compensation; <b>paper</b> diagonal stiffness, correction from the measured force only; <b>precomp</b>
ronaf's pre-compensation alone; <b>full</b> pre-compensation plus online correction from F/T and tracker.</p>
<table><tr><th>variant</th>{head}</tr>{rows}</table>
<p>wall time {metrics['wall_time_s']:.1f} s for {metrics['sim_time_s']:.1f} s of simulated milling (all variants).</p>
{imgs}</body></html>"""
