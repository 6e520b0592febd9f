"""Calibration on the simulated cell as a user would do it: the stiffness from pushes, the tool by pivoting, robot-tracker registration from tool-tip points, the patient from landmarks touched with the burr. Nothing of the simulator's truth is used after it."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ronaf.compensation.calibration.experiments import (
    calibrate_tool,
    simulate_push_experiment,
    simulate_robot_tracker,
    simulate_tool_pivot,
)
from ronaf.compensation.calibration.identify import identify
from ronaf.compensation.calibration.registration import assess, paired_point
from ronaf.compensation.dryrun.world import MM, SimTruth, make_cell
from ronaf.models.errors import RonafValueError
from ronaf.models.poses import invert_pose, make_pose, nearest_rotation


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
