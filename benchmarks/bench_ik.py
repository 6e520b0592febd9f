"""IK QP per setpoint along a path (warm-started): CasADi+OSQP, direct OSQP and damped least
squares with the backend solving every step, and the default (the exact no-active-bound solution,
OSQP only when a bound binds), in one run. Prints p50/p99 in microseconds (includes the FK/Jacobian
evaluations)."""

import time

import numpy as np

from ronaf.compensation.precomp.ik import DifferentialIK
from ronaf.models.robot import Robot


def main(n: int = 2000) -> None:
    r = Robot()
    q0 = r.nominal_q
    p0 = r.X_WT(q0)[:3, 3]
    s = np.linspace(0, 2 * np.pi, n)
    targets = p0 + np.column_stack([0.008 * np.cos(s) - 0.008, 0.005 * np.sin(s), np.zeros(n)])
    for backend, interior_first in (("casadi", False), ("osqp", False), ("dls", False), ("osqp", True)):
        ik = DifferentialIK(r, backend=backend, interior_first=interior_first)
        q = q0.copy()
        ts, its = [], []
        for p in targets:
            t0 = time.perf_counter()
            res = ik.solve(q, p)
            ts.append(time.perf_counter() - t0)
            its.append(res.iterations)
            q = res.q
        ts = np.array(ts) * 1e6
        name = "default (interior, else osqp)" if interior_first else backend
        print(f"{name:30s} p50 {np.percentile(ts, 50):6.0f} us  p99 {np.percentile(ts, 99):6.0f} us  "
              f"mean QP steps {np.mean(its):.2f}")


if __name__ == "__main__":
    main()
