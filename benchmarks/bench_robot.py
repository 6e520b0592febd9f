"""FK and Jacobian timing of the RX90 model: the compiled chain kernel (models/jit.py, what
every caller uses) next to the same pass through Pinocchio's bindings. Per-call figures in us."""

import time

import numpy as np

from ronaf.models.robot import Robot
from ronaf.models.stiffness import JointStiffness


def per_call_us(fn, n: int = 20000) -> tuple[float, float]:
    ts = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter_ns()
        fn()
        ts[i] = time.perf_counter_ns() - t0
    return float(np.percentile(ts, 50) / 1e3), float(np.percentile(ts, 99) / 1e3)


def main() -> None:
    r = Robot()
    q = r.nominal_q
    C = JointStiffness()
    for name, fn in (
        ("fk (X_WF, X_WT)", lambda: r.fk(q)),
        ("fk + 6x6 Jacobian at T", lambda: r.fk_jacobian(q)),
        ("X_WS, X_WT, J: kernel", lambda: r.fk_sensor_jacobian(q)),
        ("X_WS, X_WT, J: Pinocchio", lambda: r.fk_sensor_jacobian_pinocchio(q)),
        ("joint compliance C_W(q)", lambda: C.compliance_W(r, q)),
    ):
        p50, p99 = per_call_us(fn)
        print(f"{name:28s} p50 {p50:6.1f} us  p99 {p99:6.1f} us")


if __name__ == "__main__":
    main()
