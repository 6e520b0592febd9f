"""The burr's deflection as estimators see it from the measured force, against the simulator's truth.

The paper corrects the *position estimate*: p_corr = p_meas + C F, with C its diagonal tool-frame
stiffness identified at the milling pose; its "< 0.25 mm on every axis" is the residual of that
estimate. Here the same measured force (the raw F/T samples a variant recorded, tared at the start,
turned into W by the nominal kinematics and low-passed) goes through the paper's diagonal model and
through ronaf's identified model (joint or 3x3, as the calibration chose), and each estimate of the
deflection is compared with the burr's true deflection while it cuts.
"""

from __future__ import annotations

import numpy as np

from ronaf.models.robot import Robot
from ronaf.models.stiffness import ComplianceModel

TARE_CYCLES = 25  # the arm at rest above the bone when a stream starts: the sensor is tared on these


def measured_force_W(q: np.ndarray, ft_S: np.ndarray, robot: Robot, dt: float, filter_s: float) -> np.ndarray:
    """(n, 3) force on the burr in W (N): the raw sensor force tared on the first cycles, rotated by
    the nominal kinematics and low-passed (first order, ``filter_s``). A cycle without a sample holds
    the last value."""
    f = np.array(ft_S, float)
    ok = np.isfinite(f).all(axis=1)
    for i in range(1, len(f)):  # hold over cycles without a sample
        if not ok[i]:
            f[i] = f[i - 1]
    tare = np.mean(f[:TARE_CYCLES][ok[:TARE_CYCLES]], axis=0) if ok[:TARE_CYCLES].any() else np.zeros(3)
    out = np.empty_like(f)
    a = dt / (filter_s + dt) if filter_s > 0 else 1.0
    y = np.zeros(3)
    for i, (qi, fi) in enumerate(zip(q, f - tare)):
        X_WS = robot.fk_sensor_jacobian(qi)[0]
        y = y + a * (X_WS[:3, :3] @ fi - y)
        out[i] = y
    return out


def estimate_residuals(q: np.ndarray, F_W: np.ndarray, deflection_W: np.ndarray, mask: np.ndarray, robot: Robot,
                       models: dict[str, ComplianceModel]) -> dict[str, np.ndarray]:
    """|C(q) F - true deflection| (m) per cycle where ``mask`` holds, for each model by name; and
    'uncorrected' = |true deflection| (what an estimate without any model misses)."""
    idx = np.flatnonzero(mask)
    res = {name: np.empty(len(idx)) for name in models}
    for j, i in enumerate(idx):
        X_WT, J = robot.fk_jacobian(q[i])
        for name, m in models.items():
            res[name][j] = np.linalg.norm(m.compliance_from_fk(X_WT, J) @ F_W[i] - deflection_W[i])
    res["uncorrected"] = np.linalg.norm(deflection_W[idx], axis=1)
    return res


def summary_mm(res: dict[str, np.ndarray]) -> dict:
    """RMS, 95th percentile and max (mm) of each residual."""
    out = {}
    for name, r in res.items():
        r = r if len(r) else np.zeros(1)
        out[name] = {"rms_mm": float(np.sqrt(np.mean(r**2)) * 1e3), "p95_mm": float(np.percentile(r, 95) * 1e3),
                     "max_mm": float(r.max() * 1e3)}
    return out
