"""Calibration on the simulated cell as a user would do it: the tool by pivoting, robot-tracker registration from tool-tip
points, the stiffness from pushes measured through those two, the patient from landmarks touched with the burr. Only what the
sensors report is used; the simulated operator who guides the burr onto a landmark is part of the simulated world."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ronaf.compensation.calibration.identify import PushData, identify, lateral_compliance_fit
from ronaf.compensation.calibration.registration import assess, paired_point
from ronaf.compensation.sim.experiments import (
    PUSH_DIRECTIONS,
    calibrate_tool,
    hold_still,
    push_poses,
    simulate_push_experiment,
    simulate_robot_tracker,
    simulate_tool_bench,
    simulate_tool_pivot,
)
from ronaf.compensation.sim.world import WorldParams, make_cell, still
from ronaf.models.errors import RonafValueError
from ronaf.models.poses import invert_pose, nearest_rotation
from ronaf.models.units import MM

TRE95_OVER_RMS = float(np.sqrt(7.8147 / 3.0))  # chi^2 with 3 degrees of freedom at 95 %, over its mean


@dataclass
class Calibration:
    """What the user's calibration produced (stiffness as stiffness.json holds it, the tool X_MT,
    the tracker X_WO, the implant placement X_WI and its DRB relation X_DI) and its figures."""

    stiffness: dict
    X_MT: np.ndarray
    X_WO: np.ndarray
    X_WI: np.ndarray
    X_DI: np.ndarray
    k_paper: np.ndarray  # N/m: the paper's diagonal tool-frame stiffness, from the pushes at the milling pose
    figures: dict = field(default_factory=dict)

    @property
    def model(self) -> str:
        """The compliance model the plan is compensated with (chosen by the residual)."""
        return self.stiffness["model"]


def landmarks_I(p_I: np.ndarray) -> np.ndarray:
    """Five landmarks in I around the bed on the bone surface (z = 0) and one at the bed's centre."""
    lo, hi = p_I[:, :2].min(0) - 3e-3, p_I[:, :2].max(0) + 3e-3
    c = 0.5 * (lo + hi)
    return np.array([[lo[0], lo[1], 0], [hi[0], lo[1], 0], [hi[0], hi[1], 0], [lo[0], hi[1], 0], [c[0], c[1], 0.002]])


def _touch_landmarks(cell, X_WI_true: np.ndarray, L_I: np.ndarray, fle: float, X_WO: np.ndarray, X_MT: np.ndarray,
                     rng: np.random.Generator):
    """The operator guides the burr onto each landmark (missing it by the fiducial localisation
    error, 3-D RMS ``fle``, m); the tracker sees the burr through X_MT and the patient's DRB. Returns
    the burr centres in W as measured, and every DRB pose seen."""
    robot = cell.robot
    q = q0 = robot.nominal_q
    R = robot.X_WT(q0)[:3, :3]
    measured_W, X_OD = [], []
    for p in L_I:
        miss = rng.normal(0.0, fle / np.sqrt(3), 3)
        q = cell.guide_burr_to((X_WI_true @ np.append(p + miss, 1.0))[:3], R, q)
        _, tool_poses = hold_still(cell, q, 0.3, "tool")
        _, drb = hold_still(cell, q, 0.3, "patient")
        measured_W.append(np.mean([(X_WO @ X @ X_MT)[:3, 3] for X in tool_poses], axis=0))
        X_OD.extend(drb)
    return np.array(measured_W), X_OD


def calibrate(world: WorldParams, X_WI_true: np.ndarray, bed_I: np.ndarray, log=print) -> Calibration:
    """The user's calibration workflow on the simulated cell. The patient holds still while it is
    registered; its drift belongs to the milling runs."""
    cell = make_cell(still(world), X_WI_true)
    robot = cell.robot
    q0 = robot.nominal_q
    piv_poses, p0, px, py, R_OM = simulate_tool_pivot(cell)
    X_MT, piv = calibrate_tool(piv_poses, p0, px, py, R_OM)
    log(f"tool pivot      {piv.n_poses} poses, spread {piv.angular_spread_deg:.0f} deg, RMS {piv.rms_error * 1e3:.3f} mm")
    reg_rt, _, _ = simulate_robot_tracker(cell, X_MT, n_points=15, half_size=0.05)
    X_WO = reg_rt.X_AB
    log(f"robot-tracker   FRE {reg_rt.fre * 1e3:.3f} mm over {reg_rt.n} points")
    pushes = simulate_push_experiment(cell, push_poses(q0), 25.0 * PUSH_DIRECTIONS, X_MT, X_WO)
    ident = identify(pushes, robot)
    stiffness = ident.to_json()
    # the paper's experiment: the pushes at the milling pose alone, its diagonal tool-frame stiffness
    at_milling_pose = np.all(np.isclose(pushes.q, q0), axis=1)
    k_paper = identify(PushData(pushes.F[at_milling_pose], pushes.d[at_milling_pose])).k
    log(f"stiffness       {stiffness['model']} model, R^2 {stiffness['r2_model']:.4f}, largest residual "
        f"{stiffness['max_residual_model_m'] * 1e3:.3f} mm ({stiffness['model_reason']})")
    unseen = 0.0
    if world.marker_mount == "spindle":  # the user knows where the marker sits; the bench measures what it misses
        loads, readings = simulate_tool_bench(cell, np.random.default_rng(np.random.SeedSequence([world.seed, 11])))
        unseen, res = lateral_compliance_fit(loads, readings)
        log(f"tool bench      {unseen * 1e6:.2f} um/N across the shank, unseen by the spindle's marker (residual "
            f"{res * 1e6:.2f} um over {len(loads)} loads); [corrector] unseen_tool_um_per_n puts it into the tracker loop")
    L_I = landmarks_I(bed_I)
    rng = np.random.default_rng(np.random.SeedSequence([world.seed, 7]))
    measured_W, X_OD = _touch_landmarks(cell, X_WI_true, L_I, world.fle_mm * MM, X_WO, X_MT, rng)
    reg = paired_point(measured_W, L_I)
    # the FLE a user infers from the FRE: E[FRE^2] = (1 - 2/N) FLE^2
    fle_est = reg.fre / np.sqrt(max(1.0 - 2.0 / len(L_I), 1e-3))
    target = np.array([*(0.5 * (bed_I[:, :2].min(0) + bed_I[:, :2].max(0))), bed_I[:, 2].min()])
    verdict = assess(reg, L_I, target, fle=fle_est)
    log(f"patient         FRE {reg.fre * 1e3:.3f} mm, expected TRE {verdict.tre * 1e3:.3f} mm at the bed: "
        f"{'GO' if verdict.go else 'NO-GO'}")
    if not verdict.go:
        raise RonafValueError(f"patient registration is a no-go: {verdict.reason}")
    # the patient's DRB while it held still, averaged over every frame taken (one frame alone is off
    # by the tracker's noise, ~0.05 mm, and the tracker loop would carry that offset all run)
    X_OD_mean = np.mean(X_OD, axis=0)
    X_OD_mean[:3, :3] = nearest_rotation(X_OD_mean[:3, :3])
    X_DI = invert_pose(X_OD_mean) @ invert_pose(X_WO) @ reg.X_AB
    figures = {"tool_pivot_rms_mm": piv.rms_error / MM, "robot_tracker_fre_mm": reg_rt.fre / MM,
               "patient_fre_mm": reg.fre / MM, "patient_expected_tre_mm": verdict.tre / MM,
               # the 95th percentile of |TRE| where the error is an isotropic 3-D normal of that rms (chi^2_3)
               "patient_tre95_mm": TRE95_OVER_RMS * verdict.tre / MM,
               "stiffness_model": stiffness["model"], "stiffness_r2": stiffness["r2_model"],
               "stiffness_max_residual_mm": stiffness["max_residual_model_m"] / MM,
               "stiffness_reason": stiffness["model_reason"], "paper_k_n_per_mm": (k_paper / 1e3).tolist(),
               "tre_target_I_mm": (target / MM).tolist(), "tool_bench_um_per_n": unseen * 1e6}
    return Calibration(stiffness, X_MT, X_WO, reg.X_AB, X_DI, k_paper, figures)
