"""Pre-compensate a path and see the deflection removed: the test bed's plan (as in 01) on the RX90
at its nominal milling pose, each setpoint moved against the deflection the default joint
stiffness model predicts under the planned force (the IK QP, ``precompensate``).

    python examples/02_precompensate.py

Prints, by that model, how far the burr would bend away from the plan under the milling force with
the setpoints as planned, and how far with the pre-compensated ones (what is left is the IK's
tolerance and the change of the compliance between two setpoints)."""

from pathlib import Path

import numpy as np

from ronaf.compensation.precomp.precompensate import nominal_X_WI, precompensate
from ronaf.models.robot import Robot
from ronaf.models.stiffness import JointStiffness
from ronaf.planner import PlanParams, make_plan
from ronaf.planner.cavity import load_shape
from ronaf.planner.timing import TimingParams

HERE = Path(__file__).parent


def bent(robot: Robot, model: JointStiffness, q: np.ndarray, F_W: np.ndarray) -> np.ndarray:
    """Where the burr centre (m, W) ends at each joint setpoint q (K, 6) under the forces F_W (K, 3,
    N): the kinematics plus the model's compliance C_W(q) F_W."""
    return np.array([robot.X_WT(qk)[:3, 3] + model.compliance_W(robot, qk) @ f for qk, f in zip(q, F_W)])


def main() -> None:
    robot = Robot()
    plan = make_plan(load_shape(HERE / "small_bed.stl", "mm"), PlanParams(timing=TimingParams(dt=0.02)))  # every 20 ms
    tr = plan.trajectory
    X_WI = nominal_X_WI(robot)
    p_W = tr.position @ X_WI[:3, :3].T + X_WI[:3, 3]  # the planned burr centres in the robot's base frame
    F_W = tr.force @ X_WI[:3, :3].T
    model = JointStiffness()  # the RX90's joint stiffnesses and the burr's own compliance (defaults)
    plain = precompensate(robot, X_WI, tr.position, tr.force, None)  # the IK alone: the setpoints as planned
    comp = precompensate(robot, X_WI, tr.position, tr.force, model)
    off_plain = np.linalg.norm(bent(robot, model, plain.q, F_W) - p_W, axis=1)
    off_comp = np.linalg.norm(bent(robot, model, comp.q, F_W) - p_W, axis=1)
    print(f"{len(tr.t)} setpoints, predicted |F| up to {np.linalg.norm(tr.force, axis=1).max():.1f} N")
    print(f"as planned:       the burr bends up to {off_plain.max() * 1e3:.3f} mm from the plan "
          f"(rms {np.sqrt(np.mean(off_plain**2)) * 1e3:.3f} mm)")
    print(f"pre-compensated:  up to {off_comp.max() * 1e6:.2f} um (rms {np.sqrt(np.mean(off_comp**2)) * 1e6:.2f} um); "
          f"the commands moved up to {np.linalg.norm(comp.p_cmd_W - p_W, axis=1).max() * 1e3:.3f} mm against the force")


if __name__ == "__main__":
    main()
