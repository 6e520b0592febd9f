"""The calibration experiments of the paper, run on the simulated cell (known truth).

- push: the tool pushed against a rigid obstacle, force and displacement recorded (stiffness);
- tool pivot: the robot pivots the burr about its centre while the tracker watches the tool marker,
  then two small motions along tool x and y (the tool frame in the marker frame, X_MT);
- robot-tracker: the burr visits points in the workspace, seen by FK and by the tracker (X_WO);
- tool bench: the spindle clamped, loads hung on the ball across the shank, a dial indicator on
  the ball (the tool's compliance a spindle-mounted marker never sees);
- bone touch: the spindle off, the arm lowers the burr onto the bone until the F/T feels it (the
  bone surface where the robot is, for the patient registration).

Each returns what a real cell would record; the calibration itself is the same code as for real
data (identify, pivot, registration).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ronaf.compensation.calibration.identify import PushData
from ronaf.compensation.calibration.pivot import PivotResult, pivot_calibration, tool_orientation
from ronaf.compensation.calibration.registration import Registration, robot_tracker
from ronaf.compensation.sim.cell import ConstantForce, SimCell
from ronaf.models.errors import CalibrationError
from ronaf.models.poses import make_pose, rot_x, rot_z, rotvec_to_R

# The stiffness experiment's plan: five poses about the milling pose that move joints 4-6 enough for
# the joint model to be identifiable (offsets in degrees), and nine push directions in the tool frame.
PUSH_OFFSETS_DEG = ((0, 0, 0, 0, 0, 0), (20, -10, 10, 30, 10, -30), (-20, 10, -15, -30, -10, 30),
                    (10, 15, -20, 60, 20, 45), (-10, -15, 20, -45, -15, -60))
PUSH_DIRECTIONS = np.vstack([np.eye(3), -np.eye(3), np.array([[1, 1, 0], [0, 1, 1], [1, 0, 1]]) / np.sqrt(2)])


def pivot_motion(tip_M: np.ndarray, pivot_O: np.ndarray, n: int, cone_deg: float, rng: np.random.Generator,
                 axis_O: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """True marker poses X_OM (n, 4, 4) of a tool pivoting about its tip: orientations drawn within
    a cone of half-angle ``cone_deg`` about ``axis_O`` (the marker's z), with a random twist, and the
    marker placed so that X_OM @ tip_M = pivot_O (m)."""
    axis_O = np.asarray(axis_O, float) / np.linalg.norm(axis_O)
    a = rng.uniform(0, 1, n) ** 0.5 * np.radians(cone_deg)
    b = rng.uniform(0, 2 * np.pi, n)
    tw = rng.uniform(-0.5, 0.5, n)
    # base rotation taking z to axis_O
    z = np.array([0.0, 0.0, 1.0])
    v = np.cross(z, axis_O)
    if np.linalg.norm(v) > 1e-12:
        R0 = rotvec_to_R(v / max(np.linalg.norm(v), 1e-15) * np.arccos(np.clip(z @ axis_O, -1, 1)))
    else:
        R0 = np.eye(3)
    X = np.empty((n, 4, 4))
    for i in range(n):
        tilt = rotvec_to_R(a[i] * np.array([np.cos(b[i]), np.sin(b[i]), 0.0]))
        R = R0 @ tilt @ rotvec_to_R(np.array([0.0, 0.0, tw[i]]))
        X[i] = make_pose(R, pivot_O - R @ tip_M)
    return X


def push_poses(q0: np.ndarray) -> list[np.ndarray]:
    """The experiment's poses (rad) about q0."""
    return [np.asarray(q0, float) + np.deg2rad(d) for d in PUSH_OFFSETS_DEG]


def hold_still(cell: SimCell, q: np.ndarray, seconds: float, body: str = "tool", min_frames: int = 3,
          wait_s: float = 5.0) -> tuple[np.ndarray, list[np.ndarray]]:
    """Move to q and wait until the encoders are there (at most 2 s), then hold for ``seconds``; mean
    F/T force (sensor frame) and the tracker poses of ``body`` taken over the second half of the hold
    (judged by when the samples were taken, not when they arrived). While the body was seen in fewer
    than ``min_frames`` frames (occluded) the hold goes on, up to ``wait_s`` more, as a user would wait
    for the marker; CalibrationError when it never shows."""
    for _ in range(int(2.0 / cell.dt)):
        if np.abs(cell.step(q).q_meas - q).max() < 1e-5:
            break
    n = max(2, int(round(seconds / cell.dt)))
    t_settled = cell.t + (n // 2) * cell.dt
    fs, poses = [], []
    k = 0
    while k < n or (len(poses) < min_frames and k < n + int(wait_s / cell.dt)):
        s = cell.step(q)
        fs += [x.wrench_S[:3] for x in s.ft if x.t > t_settled]
        poses += [f.X_OB for f in s.tracker if f.body == body and f.X_OB is not None and f.t_capture > t_settled]
        k += 1
    if not poses:
        raise CalibrationError(f"the {body} marker was not seen for {k * cell.dt:.1f} s: clear the line of sight")
    return np.mean(fs, axis=0), poses


def simulate_push_experiment(cell, poses: list[np.ndarray], forces_T: np.ndarray, X_MT: np.ndarray, X_WO: np.ndarray,
                             hold_s: float = 0.5) -> PushData:
    """The paper's experiment on the simulated cell: at each pose push the burr with each force
    (tool frame, N) against a rigid obstacle, hold, and record the averaged F/T force and the
    tracker-measured burr displacement from the unloaded position (tool frame).

    The displacement is what the tracker sees of the burr through the calibrated ``X_MT`` (marker ->
    burr centre), turned into W by the registered tracker pose ``X_WO`` and into the tool frame by
    the nominal kinematics: what a user has, not the simulator's truth."""
    F_out, d_out, q_out = [], [], []

    def hold(q):
        f, poses = hold_still(cell, q, hold_s)
        return f, np.mean([(X_WO @ X @ X_MT)[:3, 3] for X in poses], axis=0)

    for q in poses:
        q = np.asarray(q, float)
        cell.force = ConstantForce((0.0, 0.0, 0.0))
        cell.reset(q)
        f0, p0 = hold(q)
        X = cell.robot.X_WT(q)
        X_WS = cell.robot.X_WS(q)
        R_TS = X[:3, :3].T @ X_WS[:3, :3]
        for F_T in np.asarray(forces_T, float):
            cell.force = ConstantForce(tuple(X[:3, :3] @ F_T))
            f, p = hold(q)
            F_out.append(R_TS @ (f - f0))  # tare the sensor at the unloaded pose
            d_out.append(X[:3, :3].T @ (p - p0))
            q_out.append(q)
    cell.force = ConstantForce((0.0, 0.0, 0.0))
    return PushData(np.array(F_out), np.array(d_out), np.array(q_out))


def _unloaded_at_nominal(cell: SimCell, seed: int):
    """Start an experiment: the arm unloaded at the nominal pose; (rng, robot, q0, X_WT at q0)."""
    robot = cell.robot
    q0 = robot.nominal_q
    cell.force = ConstantForce((0.0, 0.0, 0.0))
    cell.reset(q0)
    return np.random.default_rng(seed), robot, q0, robot.X_WT(q0)


def simulate_tool_pivot(cell: SimCell, n_poses: int = 60, cone_deg: float = 20.0, hold_s: float = 0.1,
                        step: float = 20e-3, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The robot pivots the burr in a divot (tool axis within ``cone_deg`` of vertical, any rotation
    about it: the divot holds the burr's centre where it is, whatever the arm's kinematic errors),
    then moves ``step`` (m) along tool x and back, and along tool y. Returns (X_OM poses of the pivot
    (N, 4, 4), marker origin before, after +x, after +y (m, O), and the marker orientation R_OM for
    the two motions)."""
    rng, robot, q0, X0 = _unloaded_at_nominal(cell, seed)
    q = q0
    poses = []
    c_W = X0[:3, 3]  # the divot
    for _ in range(n_poses):
        a, b, c = np.radians(cone_deg) * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi), rng.uniform(-0.6, 0.6)
        R = rot_z(b) @ rot_x(a) @ rot_z(-b + c)
        q = cell.guide_burr_to(c_W, X0[:3, :3] @ R, q, axis_only=False)
        _, seen = hold_still(cell, q, hold_s)
        poses += seen
    X_start = robot.X_WT(q0)
    _, seen0 = hold_still(cell, q0, 0.3)
    moved = []
    for axis in (0, 1):
        Xt = X_start.copy()
        Xt[:3, 3] += step * X_start[:3, axis]
        qa = robot.ik_pose(Xt, q0, axis_only=False)
        _, seen = hold_still(cell, qa, 0.3)
        moved.append(np.mean([X[:3, 3] for X in seen], axis=0))
    p0 = np.mean([X[:3, 3] for X in seen0], axis=0)
    R_OM = seen0[-1][:3, :3]
    return np.array(poses), p0, moved[0], moved[1], R_OM


def calibrate_tool(poses: np.ndarray, p0: np.ndarray, px: np.ndarray, py: np.ndarray, R_OM: np.ndarray,
                   method: str = "algebraic") -> tuple[np.ndarray, PivotResult]:
    """X_MT (burr centre and tool axes in the tool-marker frame) from a tool pivot and the two motions."""
    piv = pivot_calibration(poses, method)
    return make_pose(tool_orientation(p0, px, py, R_OM), piv.tip_offset), piv


def simulate_robot_tracker(cell: SimCell, X_MT: np.ndarray, n_points: int = 12, half_size: float = 0.04,
                           hold_s: float = 0.2, seed: int = 1) -> tuple[Registration, np.ndarray, np.ndarray]:
    """The burr visits ``n_points`` points in a cube of +/- half_size (m) about the nominal pose;
    each is seen by FK (p_W) and by the tracker through X_MT (p_O). Returns (registration X_WO,
    p_W, p_O)."""
    rng, robot, q0, X0 = _unloaded_at_nominal(cell, seed)
    p_W, p_O = [], []
    q = q0
    for _ in range(n_points):
        Xt = X0.copy()
        Xt[:3, 3] += rng.uniform(-half_size, half_size, 3)
        q = robot.ik_pose(Xt, q)
        _, seen = hold_still(cell, q, hold_s)
        p_W.append(robot.X_WT(q)[:3, 3])
        p_O.append(np.mean([(X @ X_MT)[:3, 3] for X in seen], axis=0))
    p_W, p_O = np.array(p_W), np.array(p_O)
    return robot_tracker(p_W, p_O), p_W, p_O


def simulate_hand_eye(cell: SimCell, n_poses: int = 15, hold_s: float = 0.2, seed: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Robot poses about the nominal one (tool axis within 25 deg of vertical, +/- 40 mm), each seen
    by FK (flange X_WF) and by the tracker (tool marker X_OM, averaged). For ``hand_eye``."""
    rng, robot, q0, X0 = _unloaded_at_nominal(cell, seed)
    A, B = [], []
    q = q0
    for _ in range(n_poses):
        a, b, c = np.radians(25) * np.sqrt(rng.uniform()), rng.uniform(0, 2 * np.pi), rng.uniform(-0.8, 0.8)
        Xt = make_pose(X0[:3, :3] @ rot_z(b) @ rot_x(a) @ rot_z(-b + c), X0[:3, 3] + rng.uniform(-0.04, 0.04, 3))
        q = robot.ik_pose(Xt, q, axis_only=False)
        _, seen = hold_still(cell, q, hold_s)
        A.append(robot.fk(q)[0])
        p = np.mean([X[:3, 3] for X in seen], axis=0)
        U, _, Wt = np.linalg.svd(np.mean([X[:3, :3] for X in seen], axis=0))
        B.append(make_pose(U @ Wt, p))
    return np.array(A), np.array(B)


def simulate_tool_bench(cell: SimCell, rng: np.random.Generator, loads_n=(2.0, 5.0, 10.0, 15.0, 20.0),
                        resolution: float = 1e-6, noise: float = 0.5e-6) -> tuple[np.ndarray, np.ndarray]:
    """The tool on a bench: the spindle clamped, each load (N) hung on the ball across the shank and
    the ball's displacement read off a dial indicator (``resolution`` m, read with ``noise`` m RMS).
    Returns (loads (n,), readings (n,) m): what the cell's true shank and holder give."""
    k = cell.effects.tool_lateral_compliance  # the world's truth: a bench measures it
    F = np.asarray(loads_n, float)
    d = np.round((k * F + rng.normal(0.0, noise, len(F))) / resolution) * resolution
    return F, d


class BoneContact:
    """The bone under a burr that does not turn (the simulated world's truth): the plane z = 0 of the
    true implant frame, which moves with the patient's DRB (X_DI_true), pressed by the ball of true
    radius ``radius`` (m) with the contact's stiffness ``k`` (N/m: the ball on cortical bone and the
    skull in its clamp). The force along the plane's normal, solved with the arm's true compliance
    (quasi-static: the burr rests where arm and contact balance)."""

    def __init__(self, cell: SimCell, X_DI_true: np.ndarray, radius: float, k: float = 5e6) -> None:
        self.cell, self.X_DI, self.radius, self.k = cell, np.asarray(X_DI_true, float), float(radius), float(k)

    def force_W(self, t: float, p_WT: np.ndarray, X_WT: np.ndarray, C_W: np.ndarray | None = None) -> np.ndarray:
        X_WI = self.cell.X_WD(t) @ self.X_DI
        n = X_WI[:3, 2]
        pen = self.radius - n @ (np.asarray(X_WT, float)[:3, 3] - X_WI[:3, 3])  # of the undeflected ball
        if pen <= 0.0:
            return np.zeros(3)
        c = 0.0 if C_W is None else float(n @ np.asarray(C_W, float) @ n)
        return n * (self.k * pen / (1.0 + self.k * c))


@dataclass(frozen=True)
class Touch:
    """One touch of the bone as the cell's sensors report it: the joints at rest in contact (rad,
    the encoders' mean), the contact force (N, W: the force on the burr, the F/T's change from its
    reading in the air turned into W by the nominal kinematics), the tool marker's and the patient
    DRB's tracker poses while in contact, and how far the burr went past the first reading over the
    threshold (m, by the encoders)."""

    q: np.ndarray
    F_W: np.ndarray
    tool_poses: list
    drb_poses: list
    overshoot: float


def touch_bone(cell: SimCell, q_above: np.ndarray, q_below: np.ndarray, threshold: float = 2.0, speed: float = 0.5e-3,
               hold_s: float = 0.3) -> Touch:
    """The spindle off, the arm moves from q_above (in the air: the F/T tared there) toward q_below
    (rad; straight down in joint space, at ``speed`` m/s of the burr as the nominal kinematics put
    it) until the F/T's force changes by more than ``threshold`` (N), stops there and holds. Only the
    cell's sensors decide; CalibrationError when nothing is met before q_below."""
    robot = cell.robot
    f0, _ = hold_still(cell, q_above, 0.2)
    R_WS = robot.X_WS(q_above)[:3, :3]
    span = float(np.linalg.norm(robot.X_WT(q_below)[:3, 3] - robot.X_WT(q_above)[:3, 3]))
    steps = max(1, int(np.ceil(span / (speed * cell.dt))))
    q_stop = None
    for k in range(1, steps + 1):
        q = q_above + (q_below - q_above) * (k / steps)
        s = cell.step(q)
        if any(np.linalg.norm(x.wrench_S[:3] - f0) > threshold for x in s.ft):
            q_stop, q_first = q, s.q_meas
            break
    if q_stop is None:
        raise CalibrationError(f"no contact within {span * 1e3:.1f} mm of the approach: the bone is not where it was "
                               "registered")
    f, tools = hold_still(cell, q_stop, hold_s, "tool")
    _, drbs = hold_still(cell, q_stop, hold_s, "patient")
    qs = [cell.step(q_stop).q_meas for _ in range(5)]
    q_rest = np.mean(qs, axis=0)
    over = float(np.linalg.norm(robot.X_WT(q_rest)[:3, 3] - robot.X_WT(q_first)[:3, 3]))
    for _ in range(int(0.2 / cell.dt)):  # back up into the air
        cell.step(q_above)
    return Touch(q_rest, R_WS @ (f - f0), tools, drbs, over)
