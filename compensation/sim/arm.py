"""The simulated arm as the compiled cell steps it: its true kinematics (a serial chain of revolute-z
joints, ``sim.truearm.TrueArm`` or the nominal one) and its true compliance under the force at the
burr (joints with backlash in series with a full tool-frame compliance, ``sim.truearm.TrueCompliance``,
or any of ronaf's own models where a test asks for a world of ronaf's structure)."""

from __future__ import annotations

import math

import numpy as np

from ronaf.models.chain import chain_fk_jacobian
from ronaf.models.errors import RonafValueError
from ronaf.models.jit import njit
from ronaf.models.stiffness import compliance_fields, joint_compliance


def arm_dtype(nq: int) -> np.dtype:
    """The arm's truth: the chain (joint placements M, sensor X_NS and burr X_NT in the last joint's
    frame), the joints' compliance inv_kq (rad/(N m)) with backlash (rad, taken up over tau_b N m),
    the tool's compliance C_T (3x3, m/N, tool frame) and an overall scale."""
    return np.dtype([("M", "f8", (nq, 4, 4)), ("X_NS", "f8", (4, 4)), ("X_NT", "f8", (4, 4)), ("inv_kq", "f8", (nq,)),
                     ("backlash", "f8", (nq,)), ("tau_b", "f8"), ("has_backlash", "u1"), ("C_T", "f8", (3, 3)),
                     ("c_scale", "f8")], align=True)


def arm_record(robot, arm, compliance) -> np.ndarray:
    """The record of an arm: ``arm`` its true kinematics (``TrueArm``; None: the nominal robot's),
    ``compliance`` its true compliance (``TrueCompliance``, or a joint, paper or matrix model, or one
    of them scaled)."""
    if robot.chain is None:
        raise RonafValueError("the simulated cell needs a serial arm of revolute joints about their z axes")
    r = np.zeros(1, arm_dtype(robot.nq))
    M, X_NS, X_NT = (arm.M, arm.X_NS, arm.X_NT) if arm is not None else robot.chain
    r["M"], r["X_NS"], r["X_NT"] = M, X_NS, X_NT
    c = compliance
    if hasattr(c, "backlash"):  # sim.truearm.TrueCompliance
        r["inv_kq"], r["backlash"], r["tau_b"], r["C_T"], r["c_scale"] = c.inv_kq, c.backlash, c.tau_b, c.C_tool, 1.0
        r["has_backlash"] = bool(np.any(c.backlash))
    else:  # one of ronaf's own models (a world of ronaf's structure)
        inv_kq, r["C_T"], r["c_scale"] = compliance_fields(c)
        r["inv_kq"], r["tau_b"] = 0.0 if inv_kq is None else inv_kq, 1.0
    return r


@njit(cache=True)
def arm_kinematics(a, q: np.ndarray):
    """(X_WS, X_WT, J at T) of the arm as it truly is at the joints q (rad)."""
    return chain_fk_jacobian(q, a.M, a.X_NS, a.X_NT)


@njit(cache=True)
def arm_compliance(a, X_WT: np.ndarray, J: np.ndarray, F_W: np.ndarray) -> np.ndarray:
    """The secant compliance C_W (3x3, m/N) at the burr pose X_WT with Jacobian J under the force F_W
    (N, W): joint j turns tau_j inv_kq_j + b_j tanh(tau_j / tau_b) under the torque tau = Jv^T F,
    in series with the tool's compliance; the secant reproduces that deflection for that force."""
    n = J.shape[1]
    inv_k = a.inv_kq.copy()
    if a.has_backlash:
        for j in range(n):
            x = (J[0, j] * F_W[0] + J[1, j] * F_W[1] + J[2, j] * F_W[2]) / a.tau_b
            g = math.tanh(x) / x if abs(x) > 1e-6 else 1.0
            inv_k[j] += a.backlash[j] * g / a.tau_b
    C = joint_compliance(X_WT, J, inv_k, a.C_T.copy())
    if a.c_scale != 1.0:
        C *= a.c_scale
    return C
