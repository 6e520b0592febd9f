"""Pre-compensating the whole dummy plan (seconds), per backend; and what the redundancy objective
(pull toward the nominal posture) does to the free rotation about the tool axis over the plan."""

import time

import numpy as np

from ronaf.compensation.precomp.ik import IKParams
from ronaf.compensation.precomp.precompensate import nominal_X_WI, precompensate
from ronaf.models.robot import Robot
from ronaf.models.stiffness import JointStiffness
from ronaf.planner.cavity import soundbridge_dummy
from ronaf.planner.plan import PathParams, plan_path
from ronaf.planner.trajectory import time_path


def heading_deg(robot, q):
    """Angle of x_T about the tool axis (deg) for each configuration."""
    out = []
    for qk in q:
        X = robot.X_WT(qk)
        out.append(np.degrees(np.arctan2(X[1, 0], X[0, 0])))
    return np.array(out)


def main() -> None:
    robot = Robot()
    path, _ = plan_path(soundbridge_dummy(), PathParams())
    tr = time_path(path, 2.25e-3)
    X_WI = nominal_X_WI(robot)
    model = JointStiffness()
    print(f"dummy plan: {len(tr.t)} setpoints ({tr.duration:.0f} s of milling)")
    runs = (("default: compiled sweep (interior, else osqp)", "osqp", True, True),
            ("the same in the Python loop", "osqp", True, False),
            ("osqp, every step", "osqp", False, False), ("casadi, every step", "casadi", False, False),
            ("dls, every step", "dls", False, False))
    for name, backend, interior_first, compiled in runs:
        t0 = time.perf_counter()
        c = precompensate(robot, X_WI, tr.position, tr.force, model, backend=backend, dt=0.004, interior_first=interior_first,
                          compiled=compiled)
        dt = time.perf_counter() - t0
        print(f"  {name:46s} {dt:6.2f} s  ({dt / len(tr.t) * 1e6:.1f} us per setpoint)")
    print("redundancy objective (osqp), over the whole plan:")
    for w in (1e-5, 1e-6, 1e-7, 0.0):
        prm = IKParams(dt=0.004, w_posture=w, damping=1e-9)
        try:
            c = precompensate(robot, X_WI, tr.position, tr.force, model, ik_params=prm, backend="dls" if w == 0 else "osqp")
        except Exception as e:  # a posture pull too strong biases the task beyond the IK tolerance
            print(f"  w_posture {w:7.0e}: fails: {type(e).__name__}: {str(e)[:90]}")
            continue
        h = heading_deg(robot, c.q[::50])
        dq = np.abs(c.q - robot.nominal_q).max(axis=0)
        print(f"  w_posture {w:7.0e}{' (dls)' if w == 0 else '      '}: heading about the tool axis {h.min():+.3f} "
              f".. {h.max():+.3f} deg, "
              f"max |q - q_nom| {np.degrees(dq.max()):.2f} deg (joint {int(np.argmax(dq)) + 1})")


if __name__ == "__main__":
    main()
