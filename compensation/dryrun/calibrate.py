"""Calibration on the simulated cell as a user would do it: the tool by pivoting, robot-tracker registration from tool-tip
points, the stiffness from pushes measured through those two, the patient from landmarks touched with the burr, then the bone
touched by the robot around the bed (the spindle off, stopped by the F/T) for its depth and tilt. Only what the sensors report
is used; the simulated operator who guides the burr onto a landmark is part of the simulated world."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ronaf.compensation.calibration.files import compliance_model
from ronaf.compensation.calibration.identify import PushData, identify, lateral_compliance_fit
from ronaf.compensation.calibration.registration import assess, fuse_registration, paired_point
from ronaf.compensation.sim.experiments import (
    PUSH_DIRECTIONS,
    BoneContact,
    calibrate_tool,
    hold_still,
    push_poses,
    simulate_push_experiment,
    simulate_robot_tracker,
    simulate_tool_bench,
    simulate_tool_pivot,
    touch_bone,
)
from ronaf.compensation.sim.world import WorldParams, make_cell, still, true_radius
from ronaf.models.errors import RonafValueError
from ronaf.models.poses import invert_pose, make_pose, nearest_rotation
from ronaf.models.robot import Robot
from ronaf.models.units import MM

TRE95_OVER_RMS = float(np.sqrt(7.8147 / 3.0))  # chi^2 with 3 degrees of freedom at 95 %, over its mean
# A touched point's error along the bone's normal (standard deviation, m), as a user states it from
# the datasheets: through the robot, its repeatability (RX90: +-0.02 mm, 3 sigma) and the contact's
# deflection taken off with the identified compliance (a tenth of it: the identification's spread);
# through the tracker, its jitter averaged over the hold and the change of its volumetric error
# over the few centimetres between a touch and the bed.
TOUCH_SD_ROBOT = 0.01e-3
TOUCH_SD_TRACKER = 0.03e-3
TOUCH_CLEARANCE = 2e-3  # m: the touches' distance beyond the cut's outline, so that they meet intact bone


@dataclass(frozen=True)
class TouchOptions:
    """The touch-probe registration (``[registration]`` of a dry run's config): ``touch_points``
    around the bed (0: the landmarks alone), the contact force that stops the approach
    (``touch_force_n``, N) and the approach speed (``touch_speed_mm_s``)."""

    touch_points: int = 8
    touch_force_n: float = 2.0
    touch_speed_mm_s: float = 0.5

    @classmethod
    def from_table(cls, table: dict | None) -> "TouchOptions":
        """From a config's ``[registration]`` table; RonafValueError naming a wrong key or value."""
        table = dict(table or {})
        known = {f: getattr(cls, f) for f in ("touch_points", "touch_force_n", "touch_speed_mm_s")}
        unknown = sorted(set(table) - set(known))
        if unknown:
            raise RonafValueError(f"[registration]: unknown keys {unknown} (known: {', '.join(known)})")
        n = table.get("touch_points", cls.touch_points)
        if isinstance(n, bool) or not isinstance(n, int) or not (n == 0 or 3 <= n <= 32):
            raise RonafValueError(f"[registration] touch_points = {n!r}: 0 (landmarks only) or 3 to 32 expected")
        limits = {"touch_force_n": (0.5, 10.0), "touch_speed_mm_s": (0.05, 2.0)}
        vals = {}
        for k, (lo, hi) in limits.items():
            v = table.get(k, known[k])
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not (lo <= float(v) <= hi):
                raise RonafValueError(f"[registration] {k} = {v!r}: a number from {lo:g} to {hi:g} expected")
            vals[k] = float(v)
        return cls(int(n), **vals)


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


def touch_points_I(p_I: np.ndarray, r: float, n: int) -> np.ndarray:
    """n points on the bone surface (z = 0 of I) clear of the bed, on the outline of the planned
    centres' extent grown by the burr radius r and ``TOUCH_CLEARANCE`` (m): up to four, its corners;
    more, spread evenly along it, the first half a spacing from a corner."""
    lo, hi = p_I[:, :2].min(0) - r - TOUCH_CLEARANCE, p_I[:, :2].max(0) + r + TOUCH_CLEARANCE
    corners = np.array([[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]])
    edges = np.diff(np.vstack([corners, corners[:1]]), axis=0)
    length = np.linalg.norm(edges, axis=1)
    s = (np.arange(n) + 0.5 * (n > 4)) * length.sum() / n if n > 4 else np.cumsum(np.r_[0.0, length[:n - 1]])
    pts = []
    for d in s:
        e = int(np.searchsorted(np.cumsum(length), d, side="right"))
        e = min(e, 3)
        a = d - np.r_[0.0, np.cumsum(length)][e]
        pts.append(corners[e] + edges[e] * (a / length[e]))
    return np.column_stack([np.array(pts), np.zeros(n)])


def _touch_bone(cell, X_WI_reg: np.ndarray, T_I: np.ndarray, r: float, opts: TouchOptions, X_WO: np.ndarray,
                X_MT: np.ndarray, compliance) -> tuple[np.ndarray, np.ndarray, np.ndarray, list]:
    """The robot touches the bone at T_I (points of I, on the surface as registered by the landmarks):
    from 1.5 mm above down to at most 1 mm below, the spindle off, stopped by the F/T. Returns the
    burr centres at contact in W by the robot (the encoders' FK plus the identified compliance times
    the contact force) and by the tracker (through X_WO and X_MT), each touch's overshoot (m), and
    the DRB poses seen meanwhile."""
    robot = cell.robot
    R = robot.X_WT(robot.nominal_q)[:3, :3]
    q = robot.nominal_q
    by_robot, by_tracker, over, X_OD = [], [], [], []
    for p in T_I:
        def at(h: float, seed: np.ndarray) -> np.ndarray:
            return robot.ik_pose(make_pose(R, (X_WI_reg @ np.append(p + [0.0, 0.0, r + h], 1.0))[:3]), seed)

        q_high = at(5e-3, q)
        hold_still(cell, q_high, 0.05)
        q_above, q_below = at(1.5e-3, q_high), at(-1.0e-3, q_high)
        t = touch_bone(cell, q_above, q_below, opts.touch_force_n, opts.touch_speed_mm_s * MM)
        hold_still(cell, q_high, 0.05)
        q = q_high
        by_robot.append(robot.X_WT(t.q)[:3, 3] + compliance.compliance_W(robot, t.q) @ t.F_W)
        by_tracker.append(np.mean([(X_WO @ X @ X_MT)[:3, 3] for X in t.tool_poses], axis=0))
        over.append(t.overshoot)
        X_OD.extend(t.drb_poses)
    return np.array(by_robot), np.array(by_tracker), np.array(over), X_OD


def calibrate(world: WorldParams, X_WI_true: np.ndarray, bed_I: np.ndarray, log=print,
              touch: TouchOptions = TouchOptions(), tool_radius: float = 2.25e-3) -> Calibration:
    """The user's calibration workflow on the simulated cell. The patient holds still while it is
    registered; its drift belongs to the milling runs. ``touch``: the robot's touches of the bone
    after the landmarks (``TouchOptions``; none with touch_points = 0)."""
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
    sd_landmark = max(fle_est, 1e-6) / np.sqrt(3.0)
    touch_fig: dict = {"touch_points": touch.touch_points}
    if touch.touch_points:
        T_I = touch_points_I(bed_I, tool_radius, touch.touch_points)
        model = compliance_model(stiffness["model"], Robot(), stiffness)
        cell.force = BoneContact(cell, invert_pose(cell.X_WD0) @ X_WI_true, true_radius(world, tool_radius))
        by_robot, by_tracker, over, X_OD_touch = _touch_bone(cell, reg.X_AB, T_I, tool_radius, touch, X_WO, X_MT, model)
        X_OD += X_OD_touch
        # the placement the plan is commanded in: the robot's own touches; the frame the tracker
        # loop steers to: the tracker's view of the same touches (its errors common to the milling)
        fused_robot = fuse_registration(measured_W, L_I, sd_landmark, by_robot, TOUCH_SD_ROBOT, level_B=tool_radius)
        fused_tracker = fuse_registration(measured_W, L_I, sd_landmark, by_tracker, TOUCH_SD_TRACKER, level_B=tool_radius)
        X_WI, X_WI_loop = fused_robot.X_AB, fused_tracker.X_AB
        loop_fit = fused_tracker
        shift = _depth_shift(reg.X_AB, X_WI, target)
        log(f"bone touched    {len(T_I)} points at {touch.touch_force_n:.1f} N: off the registered surface by "
            f"{np.sqrt(np.mean(fused_robot.surface_residuals**2)) * 1e3:.3f} mm rms (robot), "
            f"{np.sqrt(np.mean(fused_tracker.surface_residuals**2)) * 1e3:.3f} mm rms (tracker); the landmarks' "
            f"depth at the bed moved {shift * 1e3:+.3f} mm; overshoot at most "
            f"{over.max() * 1e3:.4f} mm")
        touch_fig |= {"touch_force_n": touch.touch_force_n, "touch_points_I_mm": (T_I / MM).tolist(),
                      "touch_residuals_robot_mm": (fused_robot.surface_residuals / MM).tolist(),
                      "touch_residuals_tracker_mm": (fused_tracker.surface_residuals / MM).tolist(),
                      "touch_overshoot_max_mm": float(over.max() / MM),
                      "touch_depth_shift_mm": shift / MM}
    else:
        X_WI = X_WI_loop = reg.X_AB
        loop_fit = fuse_registration(measured_W, L_I, sd_landmark)
    tre95 = loop_fit.tre95(target)
    # the patient's DRB while it held still, averaged over every frame taken (one frame alone is off
    # by the tracker's noise, ~0.05 mm, and the tracker loop would carry that offset all run)
    X_OD_mean = np.mean(X_OD, axis=0)
    X_OD_mean[:3, :3] = nearest_rotation(X_OD_mean[:3, :3])
    X_DI = invert_pose(X_OD_mean) @ invert_pose(X_WO) @ X_WI_loop
    figures = touch_fig | {"tre_predicted_95_mm": tre95 / MM, "tre_predicted_rms_mm": loop_fit.tre_rms(target) / MM,
                           "tre_predicted_depth_sd_mm": loop_fit.depth_sd(target) / MM,
                           "tool_pivot_rms_mm": piv.rms_error / MM, "robot_tracker_fre_mm": reg_rt.fre / MM,
               "patient_fre_mm": reg.fre / MM, "patient_expected_tre_mm": verdict.tre / MM,
               # the 95th percentile of |TRE| where the error is an isotropic 3-D normal of that rms (chi^2_3)
               "patient_tre95_mm": TRE95_OVER_RMS * verdict.tre / MM,
               "stiffness_model": stiffness["model"], "stiffness_r2": stiffness["r2_model"],
               "stiffness_max_residual_mm": stiffness["max_residual_model_m"] / MM,
               "stiffness_reason": stiffness["model_reason"], "paper_k_n_per_mm": (k_paper / 1e3).tolist(),
               "tre_target_I_mm": (target / MM).tolist(), "tool_bench_um_per_n": unseen * 1e6}
    return Calibration(stiffness, X_MT, X_WO, X_WI, X_DI, k_paper, figures)


def _depth_shift(X_before: np.ndarray, X_after: np.ndarray, target_I: np.ndarray) -> float:
    """How far (m) the bed's target moved along the implant's normal between two placements X_WI."""
    d = (X_after @ np.append(target_I, 1.0))[:3] - (X_before @ np.append(target_I, 1.0))[:3]
    return float(d @ X_before[:3, 2])
