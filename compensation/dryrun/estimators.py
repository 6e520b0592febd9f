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

from ronaf.models.chain import chain_fk_jacobian
from ronaf.models.jit import njit, warms_up
from ronaf.models.robot import Robot
from ronaf.models.stiffness import ComplianceModel, compliance_fields, joint_compliance

TARE_CYCLES = 25  # the arm at rest above the bone when a stream starts: the sensor is tared on these


def measured_force_W(q: np.ndarray, ft_S: np.ndarray, robot: Robot, dt: float, filter_s: float) -> np.ndarray:
    """(n, 3) force on the burr in W (N): the raw sensor force tared on the first cycles, rotated by
    the nominal kinematics and low-passed (first order, ``filter_s``). A cycle without a sample holds
    the last value."""
    f = np.array(ft_S, float)
    ok = np.isfinite(f).all(axis=1)
    for i in np.flatnonzero(~ok):  # hold over cycles without a sample
        if i > 0:
            f[i] = f[i - 1]
    tare = np.mean(f[:TARE_CYCLES][ok[:TARE_CYCLES]], axis=0) if ok[:TARE_CYCLES].any() else np.zeros(3)
    a = dt / (filter_s + dt) if filter_s > 0 else 1.0
    M, X_NS, X_NT = robot.chain
    return _filtered_force(np.ascontiguousarray(q, float), f - tare, a, M, X_NS, X_NT)


@njit(cache=True)
def _filtered_force(q: np.ndarray, f_S: np.ndarray, a: float, M: np.ndarray, X_NS: np.ndarray, X_NT: np.ndarray) -> np.ndarray:
    out = np.empty_like(f_S)
    y = np.zeros(3)
    for i in range(q.shape[0]):
        X_WS = chain_fk_jacobian(q[i], M, X_NS, X_NT)[0]
        for r in range(3):
            y[r] += a * (X_WS[r, 0] * f_S[i, 0] + X_WS[r, 1] * f_S[i, 1] + X_WS[r, 2] * f_S[i, 2] - y[r])
        out[i] = y
    return out


def estimate_residuals(q: np.ndarray, F_W: np.ndarray, deflection_W: np.ndarray, mask: np.ndarray, robot: Robot,
                       models: dict[str, ComplianceModel]) -> dict[str, np.ndarray]:
    """|C(q) F - true deflection| (m) per cycle where ``mask`` holds, for each model by name; and
    'uncorrected' = |true deflection| (what an estimate without any model misses)."""
    idx = np.flatnonzero(mask)
    M, X_NS, X_NT = robot.chain
    res = {}
    for name, m in models.items():
        inv_kq, C_T, scale = compliance_fields(m)
        inv_kq = np.zeros(robot.nq) if inv_kq is None else np.asarray(inv_kq, float)
        res[name] = _residuals(np.ascontiguousarray(q[idx], float), np.ascontiguousarray(F_W[idx], float),
                               np.ascontiguousarray(deflection_W[idx], float), M, X_NS, X_NT, inv_kq, np.asarray(C_T, float),
                               scale)
    res["uncorrected"] = np.linalg.norm(deflection_W[idx], axis=1)
    return res


@njit(cache=True)
def _residuals(q, F, d, M, X_NS, X_NT, inv_kq, C_T, scale) -> np.ndarray:
    out = np.empty(q.shape[0])
    for i in range(q.shape[0]):
        _, X_WT, J = chain_fk_jacobian(q[i], M, X_NS, X_NT)
        C = joint_compliance(X_WT, J, inv_kq, C_T) * scale
        e = 0.0
        for r in range(3):
            v = C[r, 0] * F[i, 0] + C[r, 1] * F[i, 1] + C[r, 2] * F[i, 2] - d[i, r]
            e += v * v
        out[i] = np.sqrt(e)
    return out


def summary_mm(res: dict[str, np.ndarray]) -> dict:
    """RMS, 95th percentile and max (mm) of each residual."""
    out = {}
    for name, r in res.items():
        r = r if len(r) else np.zeros(1)
        out[name] = {"rms_mm": float(np.sqrt(np.mean(r**2)) * 1e3), "p95_mm": float(np.percentile(r, 95) * 1e3),
                     "max_mm": float(r.max() * 1e3)}
    return out


@warms_up
def _warm_up() -> None:
    robot = Robot()
    q = np.tile(robot.nominal_q, (2, 1))
    F = np.zeros((2, 3))
    measured_force_W(q, F, robot, 0.004, 0.03)
    M, X_NS, X_NT = robot.chain
    _residuals(q, F, F, M, X_NS, X_NT, np.zeros(6), np.eye(3), 1.0)
