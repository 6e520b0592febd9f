"""The real cell's file-based calibration steps (docs/CELL.md) over seeds: the errors of the tool
and pointer pivots, the robot-tracker and the patient registration against the simulated cell's
truth, with the example inputs' noise (examples/make_inputs.py) drawn on each seed.

    python benchmarks/calibration_seeds.py [--seeds 10]

Prints the median and the worst over the seeds.
"""

from __future__ import annotations

import argparse

import numpy as np

from ronaf.compensation.calibration.pivot import pivot_calibration
from ronaf.compensation.calibration.registration import paired_point
from ronaf.compensation.sim.cell import SimCell
from ronaf.compensation.sim.experiments import simulate_tool_pivot
from ronaf.models.poses import invert_pose, make_pose, rot_x, rot_y, rot_z
from ronaf.models.robot import Robot

LANDMARKS_I = np.array([[0.0, 0.0, 0.0], [15.0, 0.0, 0.0], [0.0, 12.0, 0.0], [-14.0, -3.0, 0.0], [5.0, -11.0, 1.0]]) * 1e-3
POSES = np.radians([[0, 0, 0, 0, 0, 0], [8, 0, 0, 0, 0, 0], [-8, 5, 0, 0, 0, 0], [0, -5, 6, 0, 0, 0], [5, 4, -6, 0, 10, 0],
                    [-5, -4, 5, 12, -10, 0], [10, -3, 3, 0, 0, 15], [-10, 3, -3, -12, 8, -15]])


def one_seed(seed: int, robot: Robot) -> dict[str, float]:
    """The four errors (m) on one seed."""
    cell, rng = SimCell(seed=seed), np.random.default_rng(seed)
    poses, *_ = simulate_tool_pivot(cell, n_poses=40, cone_deg=25.0, seed=seed)
    out = {"tool X_MT": np.linalg.norm(pivot_calibration(poses, "algebraic").tip_offset - invert_pose(cell.X_TM)[:3, 3])}
    tip, c = np.array([0.0, 0.0, 0.15]), np.array([0.05, 0.02, -1.0])  # a pointer pivoted in a divot, 0.1 mm noise
    P = []
    for _ in range(40):
        R = rot_z(rng.uniform(-0.6, 0.6)) @ rot_x(rng.uniform(-0.4, 0.4)) @ rot_y(rng.uniform(-0.4, 0.4))
        P.append(make_pose(R, c - R @ tip + rng.normal(0.0, 0.1e-3, 3)))
    out["pointer tip"] = np.linalg.norm(pivot_calibration(np.array(P), "algebraic").tip_offset - tip)
    X_OW = invert_pose(cell.X_WO)  # eight robot poses seen through the tool marker, 0.1 mm noise
    P_W = np.array([robot.X_WT(robot.nominal_q + d)[:3, 3] for d in POSES])
    P_O = P_W @ X_OW[:3, :3].T + X_OW[:3, 3] + rng.normal(0.0, 0.1e-3, P_W.shape)
    p = robot.X_WT(robot.nominal_q)[:3, 3]
    out["X_WO at the milling site"] = np.linalg.norm((paired_point(P_W, P_O).X_AB @ X_OW @ np.append(p, 1.0))[:3] - p)
    X_DI = make_pose(np.eye(3), np.array([-0.03, -0.02, 0.0]))  # ronaf sim's reference by the implant, FLE 0.3 mm
    P_D = LANDMARKS_I @ X_DI[:3, :3].T + X_DI[:3, 3] + rng.normal(0.0, 0.3e-3 / np.sqrt(3), LANDMARKS_I.shape)
    out["X_DI at the implant origin"] = np.linalg.norm(paired_point(P_D, LANDMARKS_I).X_AB[:3, 3] - X_DI[:3, 3])
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args()
    robot = Robot()
    runs = [one_seed(s, robot) for s in range(args.seeds)]
    print(f"calibration errors over seeds 0-{args.seeds - 1} (median / worst, mm)")
    for name in runs[0]:
        v = np.array([r[name] for r in runs]) * 1e3
        print(f"  {name:28s} {np.median(v):7.3f} / {v.max():7.3f}")


if __name__ == "__main__":
    main()
