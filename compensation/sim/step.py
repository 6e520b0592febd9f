"""One period of the simulated cell, compiled: the servo moves the arm, the arm deflects under the
force at the burr, the burr cuts the stock (or a force is applied from outside), the F/T sensor and the
tracker sample what happened. ``sim.cell.SimCell`` calls it once per period; the dry run's lockstep
from its own compiled loop: one implementation for both.

Semi-implicit coupling: the burr sits at the undeflected pose plus the deflection under the last
force; the force of this period follows from there (``cell_pre``, then the force, then ``cell_post``).

The world's effects beyond a quasi-static arm (docs/SIMULATOR.md): a structural mode that takes
``mode_share`` of the arm's compliance and rings at its own frequency; the arm's random
positioning error (repeatability, a wandering 3-D offset) and its thermal growth; the burr shank's
bending and the holder's rotation between the spindle and the ball (unseen by a marker on the
spindle); the skull's motion in its clamp under the force on it (the patient's DRB moves with it)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from ronaf.compensation.sim.arm import arm_compliance, arm_kinematics
from ronaf.compensation.sim.contact import milling_force, milling_moved
from ronaf.compensation.sim.ftsensor import ft_sample, wrench_in_S
from ronaf.compensation.sim.noise import normal
from ronaf.compensation.sim.servo import encoders, servo_reset, servo_step
from ronaf.compensation.sim.tracker import due, noisy_pose, tracker_step
from ronaf.models.jit import njit

BODIES = ("tool", "patient", "base")  # the cell's tracked bodies, in their tracker slots
MAX_DELIVERED = 16  # tracker frames one period can deliver (bodies x frames)
MODE_SUBSTEPS = 8  # integration steps of the structural mode per period

# the cell itself: its period, where the tracker, the tool marker, the base reference and the patient
# reference (at the start) are, the F/T's samples per period, the patient's drift (along x of W by d
# over T s, then held), the clock and the last force and burr pose; and the period's scratch between
# cell_pre and cell_post. The effects: the structural mode (natural frequency mode_w rad/s, damping,
# share of the arm's compliance; its displacement and speed), the repeatability (per-axis SD, m,
# correlation time, s; the offset), the tool (the marker on the spindle, not the burr; the compliance
# across the tool axis between spindle and ball, m/N, ArmEffects.tool_lateral_compliance; the
# holder's rotation, rad/N, which also tilts the burr's frame),
# the arm's thermal growth (m, saturating with tau s, along a unit direction of W), the skull's
# compliance in its clamp (m/N; its displacement now), the generator of the effects' draws, and the
# period's offsets of the burr from the arm's pose (repeatability, thermal growth, mode)
CELL_DTYPE = np.dtype([
    ("dt", "f8"), ("X_WO", "f8", (4, 4)), ("X_OW", "f8", (4, 4)), ("X_TM", "f8", (4, 4)), ("X_WB", "f8", (4, 4)),
    ("X_WD0", "f8", (4, 4)), ("n_ft", "i8"), ("drift_on", "u1"), ("drift_d", "f8"), ("drift_T", "f8"),
    ("t", "f8"), ("F_W", "f8", (3,)), ("X_act", "f8", (4, 4)), ("started", "u1"),
    ("t1", "f8"), ("X_WS", "f8", (4, 4)), ("X_nom", "f8", (4, 4)), ("C_W", "f8", (3, 3)), ("p_guess", "f8", (3,)),
    ("mode_w", "f8"), ("mode_zeta", "f8"), ("mode_share", "f8"), ("mode_x", "f8", (3,)), ("mode_v", "f8", (3,)),
    ("C_arm", "f8", (3, 3)), ("rep_sd", "f8"), ("rep_tau", "f8"), ("rep_x", "f8", (3,)),
    ("marker_spindle", "u1"), ("lat_c", "f8"), ("rot_c", "f8"),
    ("th_amp", "f8"), ("th_tau", "f8"), ("th_dir", "f8", (3,)), ("head_c", "f8"), ("head_d", "f8", (3,)),
    ("rng", "u8", (1,)), ("offset", "f8", (3,)),
], align=True)


def out_dtype(nq: int, n_ft: int) -> np.dtype:
    """What one period produced: the time, the encoders (rad), the burr's true pose and the true
    force and the burr's displacement under it (the simulator's truth, for scoring only), the F/T
    samples and the tracker frames delivered."""
    K = MAX_DELIVERED
    return np.dtype([
        ("t", "f8"), ("q_meas", "f8", (nq,)), ("X_act", "f8", (4, 4)), ("F_W", "f8", (3,)), ("deflection", "f8", (3,)),
        ("ft_counter", "i8", (n_ft,)), ("ft_t", "f8", (n_ft,)), ("ft_w", "f8", (n_ft, 6)), ("ft_over", "u1", (n_ft,)),
        ("n_tr", "i8"), ("tr_frame", "i8", (K,)), ("tr_t", "f8", (K,)), ("tr_body", "i8", (K,)), ("tr_visible", "u1", (K,)),
        ("tr_X", "f8", (K, 4, 4)),
    ], align=True)


class CellRecords(NamedTuple):
    """The cell's parts as one-element record arrays: the cell (CELL_DTYPE), the servo, the arm's
    truth, the F/T sensor, the tracker, the contact with the stock (sim.contact.MILL_DTYPE)."""

    cell: np.ndarray
    servo: np.ndarray
    arm: np.ndarray
    ft: np.ndarray
    tracker: np.ndarray
    mill: np.ndarray


class Stock(NamedTuple):
    """The bone the burr meets (sim.contact): its height map h (m, I), density rho and inner surface
    zin on the same grid, whose first cell is at (x0, y0) (m) with cells of res (m): ``grid``; tm
    the height map's tile grid (``models.milling.tile_max``), which the cut keeps."""

    h: np.ndarray
    tm: np.ndarray
    rho: np.ndarray
    zin: np.ndarray
    grid: np.ndarray


@njit(cache=True)
def X_WD_at(c, t: float) -> np.ndarray:
    """The patient reference's true pose at time t (W): the start's, shifted by the linear drift."""
    X = c.X_WD0.copy()
    if c.drift_on:
        X[0, 3] += c.drift_d * min(t / c.drift_T, 1.0)
    return X


@njit(cache=True)
def head_moved(c, X_WD: np.ndarray) -> np.ndarray:
    """The patient reference's pose X_WD (4x4, W) moved with the skull in its clamp (c.head_d; the
    same array where the skull is held rigidly)."""
    if c.head_c <= 0.0:
        return X_WD
    out = X_WD.copy()
    for i in range(3):
        out[i, 3] += c.head_d[i]
    return out


@njit(cache=True)
def _effects_pre(c) -> None:
    """The period's offsets of the burr from the arm's pose: the repeatability's wander (an
    Ornstein-Uhlenbeck offset), the thermal growth at t1 and the mode's displacement now; the skull
    moved by the last force on it."""
    if c.rep_sd > 0.0:
        a = math.exp(-c.dt / c.rep_tau)
        b = c.rep_sd * math.sqrt(1.0 - a * a)
        for i in range(3):
            c.rep_x[i] = a * c.rep_x[i] + b * normal(c.rng)
    g = c.th_amp * (1.0 - math.exp(-c.t1 / c.th_tau)) if c.th_amp > 0.0 else 0.0
    for i in range(3):
        c.offset[i] = c.rep_x[i] + g * c.th_dir[i] + c.mode_x[i]
        c.head_d[i] = -c.head_c * c.F_W[i]  # the bone bears -F


@njit(cache=True)
def _mode_step(c, F: np.ndarray) -> None:
    """The structural mode over the period under the force F (N, W): x'' = w^2 (share C_arm F - x)
    - 2 zeta w x' (MODE_SUBSTEPS semi-implicit Euler steps)."""
    if c.mode_share <= 0.0:
        return
    target = c.mode_share * (c.C_arm @ F)
    h = c.dt / MODE_SUBSTEPS
    w = c.mode_w
    for _ in range(MODE_SUBSTEPS):
        for i in range(3):
            c.mode_v[i] += h * (w * w * (target[i] - c.mode_x[i]) - 2.0 * c.mode_zeta * w * c.mode_v[i])
            c.mode_x[i] += h * c.mode_v[i]


@njit(cache=True)
def cell_reset(c, servo, arm, q0: np.ndarray) -> None:
    """The arm at rest at q0 (rad), unloaded; the clock and the sensors run on."""
    servo_reset(servo, q0)
    c.F_W[:] = 0.0
    c.mode_x[:] = 0.0
    c.mode_v[:] = 0.0
    X = arm_kinematics(arm, servo.q.copy())[1]
    for i in range(3):
        X[i, 3] += c.rep_x[i]
    c.X_act[:, :] = X
    c.started = True


@njit(cache=True)
def cell_pre(c, servo, arm, q_set: np.ndarray) -> None:
    """The first half of a period: the servo moves to the setpoint, the arm's kinematics and its
    compliance under the last force there, and where the burr is expected (c.p_guess)."""
    if not c.started:
        cell_reset(c, servo, arm, q_set)
    servo_step(servo, q_set)
    c.t1 = c.t + c.dt
    X_WS, X_nom, J = arm_kinematics(arm, servo.q.copy())
    C_arm = arm_compliance(arm, X_nom, J, c.F_W.copy())
    _effects_pre(c)
    for i in range(3):
        X_nom[i, 3] += c.offset[i]
        X_WS[i, 3] += c.offset[i]
    k, s = c.lat_c, 1.0 - c.mode_share
    for i in range(3):  # the contact sees the arm's static share and the tool across its axis a
        for j in range(3):
            c.C_W[i, j] = s * C_arm[i, j]
            if k > 0.0:
                c.C_W[i, j] += k * ((1.0 if i == j else 0.0) - X_nom[i, 2] * X_nom[j, 2])
    c.X_WS[:, :], c.X_nom[:, :], c.C_arm[:, :] = X_WS, X_nom, C_arm
    C = c.C_W
    for i in range(3):
        c.p_guess[i] = X_nom[i, 3] + C[i, 0] * c.F_W[0] + C[i, 1] * c.F_W[1] + C[i, 2] * c.F_W[2]


@njit(cache=True)
def cell_post(r: CellRecords, stock: Stock, milling: bool, F: np.ndarray, X_WD: np.ndarray, z_ft: np.ndarray,
              z_vib: np.ndarray, d_tr: np.ndarray, out) -> None:
    """The second half: the burr deflected by the period's force F (N, W), the stock cut where it
    really was (``milling``), the F/T samples of the period (drawing z_ft, z_vib) and the tracker's
    frames (drawing d_tr; the patient reference at X_WD, before the skull's own motion in its
    clamp), into ``out``."""
    c, servo, ft, tr, m = r.cell[0], r.servo[0], r.ft[0], r.tracker[0], r.mill[0]
    t1 = c.t1
    X_WD = head_moved(c, X_WD)
    x0 = c.mode_x.copy()
    _mode_step(c, F)
    k, s = c.lat_c, 1.0 - c.mode_share
    a0, a1, a2 = c.X_nom[0, 2], c.X_nom[1, 2], c.X_nom[2, 2]  # the tool axis
    along = F[0] * a0 + F[1] * a1 + F[2] * a2
    X_act = c.X_nom.copy()  # the arm's pose with its offsets and the mode as it was at the period's start
    d_arm = np.empty(3)  # the spindle's displacement: the ball's without the shank's and the holder's share
    for i in range(3):
        d_arm[i] = s * (c.C_arm[i, 0] * F[0] + c.C_arm[i, 1] * F[1] + c.C_arm[i, 2] * F[2]) + c.mode_x[i] - x0[i]
        X_act[i, 3] += d_arm[i] + k * (F[i] - along * X_act[i, 2])
    if c.rot_c > 0.0:  # the holder turns by rot_c (F x a): the burr's frame tilts with the shank
        th = np.empty(3)
        th[0], th[1], th[2] = F[1] * a2 - F[2] * a1, F[2] * a0 - F[0] * a2, F[0] * a1 - F[1] * a0
        X_act = noisy_pose(X_act, np.zeros(3), c.rot_c * th)
    if milling:
        X_WI = X_WD @ m.X_DI
        milling_moved(m, stock.h, stock.tm, stock.grid[0], stock.grid[1], stock.grid[2], X_WI, X_act[:3, 3].copy())
    X_WS = c.X_WS.copy()
    for i in range(3):  # (as the spindle's position, rounded as the ball's)
        X_WS[i, 3] += (c.X_nom[i, 3] + d_arm[i]) - c.X_nom[i, 3]
    w = wrench_in_S(F, X_WS, X_act[:3, 3].copy())
    for k in range(c.n_ft):
        t = c.t + (k + 1) * c.dt / c.n_ft
        wk, over = ft_sample(ft, t, w, z_ft[k], z_vib[k])
        out.ft_counter[k], out.ft_t[k], out.ft_over[k] = ft.counter, t, over
        out.ft_w[k, :] = wk
    poses = np.zeros((4, 4, 4))
    if due(tr, t1):  # the true poses only when a frame is captured
        if c.marker_spindle:
            X_sp = c.X_nom.copy()
            for i in range(3):
                X_sp[i, 3] += d_arm[i]
            poses[0] = c.X_OW @ X_sp @ c.X_TM
        else:
            poses[0] = c.X_OW @ X_act @ c.X_TM
        poses[1] = c.X_OW @ X_WD
        poses[2] = c.X_OW @ c.X_WB
    out.n_tr = tracker_step(tr, t1, poses, 3, d_tr, out.tr_frame, out.tr_t, out.tr_body, out.tr_visible, out.tr_X)
    c.t = t1
    c.F_W[:] = F
    c.X_act[:, :] = X_act
    out.t = t1
    out.q_meas[:] = encoders(servo)
    out.X_act[:, :] = X_act
    out.F_W[:] = F
    for i in range(3):  # under the force: the mode's and the static share, the shank and the holder
        out.deflection[i] = X_act[i, 3] - c.X_nom[i, 3] + x0[i]


@njit(cache=True)
def cell_step(r: CellRecords, stock: Stock, q_set: np.ndarray, X_WD: np.ndarray, z_ft: np.ndarray, z_vib: np.ndarray,
              d_tr: np.ndarray, out) -> None:
    """One period of a cell whose burr cuts the stock (sim.contact), the patient reference at X_WD."""
    c, m = r.cell[0], r.mill[0]
    cell_pre(c, r.servo[0], r.arm[0], q_set)
    X_WI = head_moved(c, X_WD) @ m.X_DI
    F = milling_force(m, stock.h, stock.tm, stock.rho, stock.zin, stock.grid[0], stock.grid[1], stock.grid[2],
                      X_WI, c.X_nom[:3, 3].copy(),
                      c.p_guess.copy(), c.C_W.copy(), True)
    cell_post(r, stock, True, F, X_WD, z_ft, z_vib, d_tr, out)
