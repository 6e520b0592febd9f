"""Pre-compensation: move every setpoint against the expected deflection, then IK to joints.

For each setpoint with planned burr position p_des (W) and predicted force F (W):
    p_cmd = p_des - C(q) F,   q = IK(p_cmd),   iterated because C depends on q
(two passes reach well under a micrometre: C changes little over a millimetre of motion).
Along a path one QP step per setpoint suffices (see ``precompensate``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from ronaf.compensation.precomp.ik import (
    DifferentialIK,
    IKParams,
    axis_cross,
    box_qp_interior_kernel,
    errors_at,
    qp_pieces_at,
    qp_pieces_kernel,
)
from ronaf.models.chain import chain_fk_jacobian
from ronaf.models.jit import njit, warms_up
from ronaf.models.robot import Robot
from ronaf.models.stiffness import ComplianceModel, JointStiffness, joint_compliance


@dataclass(frozen=True)
class Compensated:
    """p_cmd_W (K, 3) commanded burr positions in W (m); q (K, n) joint setpoints (rad);
    deflection_W (K, 3) expected deflection C F (m)."""

    p_cmd_W: np.ndarray
    q: np.ndarray
    deflection_W: np.ndarray


def precompensate(robot: Robot, X_WI: np.ndarray, p_IT: np.ndarray, F_I: np.ndarray, model: ComplianceModel | None,
                  q0: np.ndarray | None = None, axis_I: np.ndarray = np.array([0.0, 0.0, 1.0]), passes: int = 2,
                  backend: str = "osqp", dt: float | None = None,
                  progress: Callable[[int, int], None] | None = None, ik_params: IKParams | None = None,
                  interior_first: bool = True, compiled: bool = True) -> Compensated:
    """Pre-compensated commands and joint setpoints for planned burr positions p_IT (K, 3, m, frame I)
    under predicted forces F_I (K, 3, N, frame I); ``model`` None means no compensation. ``dt``
    (s) limits each step to the joint speed limits; ``progress(k, K)`` is called now and then;
    ``interior_first`` as in DifferentialIK (False: the backend solves every step). On a compiled
    chain with a joint-stiffness model (or none) the sweep is compiled (``compiled`` False: the
    Python loop it is tested against; the same rows, to rounding).

    The first setpoint is solved to convergence with ``passes`` compensation passes. Along the path
    each setpoint then takes one QP step from the previous configuration, with C evaluated there
    (consecutive setpoints are micrometres apart, so C differs by parts in 1e5); the FK evaluated
    after the step checks the result, and a setpoint that misses the IK tolerance is solved fully.
    """
    R, t = X_WI[:3, :3], X_WI[:3, 3]
    p_des = p_IT @ R.T + t
    F_W = F_I @ R.T
    z_W = R @ (axis_I / np.linalg.norm(axis_I))
    ik = DifferentialIK(robot, ik_params or IKParams(dt=dt), backend=backend, interior_first=interior_first)
    q = robot.nominal_q.copy() if q0 is None else np.asarray(q0, float).copy()
    K = len(p_des)
    Q = np.empty((K, robot.nq))
    P = np.empty((K, 3))
    D = np.zeros((K, 3))
    # first setpoint: converge, iterating the compensation because C depends on q
    q = ik.solve(q, p_des[0], z_W).q
    for _ in range(passes if model is not None else 0):
        q = ik.solve(q, p_des[0] - model.compliance_W(robot, q) @ F_W[0], z_W).q
    compiled = compiled and robot.chain is not None and interior_first and (model is None or isinstance(model, JointStiffness))
    if compiled:
        _sweep_compiled(robot, ik, model, q, p_des, F_W, z_W, Q, P, D, progress)
        return Compensated(P, Q, D)
    for k in range(K):
        q = _one_row(robot, ik, model, q, k, p_des, F_W, z_W, Q, P, D)
        if progress is not None and (k % 1000 == 0 or k == K - 1):
            progress(k, K)
    return Compensated(P, Q, D)


def _sweep_compiled(robot: Robot, ik: DifferentialIK, model: JointStiffness | None, q: np.ndarray, p_des: np.ndarray,
                    F_W: np.ndarray, z_W: np.ndarray, Q: np.ndarray, P: np.ndarray, D: np.ndarray, progress) -> None:
    """The rows in compiled sweeps (the compiled precompensate_rows, in chunks for the progress);
    a row a sweep cannot finish (a bound binds, or one step misses the tolerance) is done by
    ``_one_row``, the same way as without the kernel."""
    prm, K = ik.params, len(p_des)
    lo, hi = robot.q_bounds
    inv_kq, C_tool = (model.inv_kq, model.C_tool) if model is not None else (np.ones(robot.nq), np.zeros((3, 3)))
    k0 = 0
    while k0 < K:
        k1 = min(K, k0 + 5000)
        k, q = precompensate_rows(k0, k1, q, *robot.chain, p_des, F_W, model is not None, inv_kq, C_tool, z_W, ik.q_ref,
                                  prm.w_position, prm.w_axis, prm.w_posture + prm.damping, prm.w_posture, lo, hi,
                                  prm.limit_margin, robot.v_max, -1.0 if prm.dt is None else prm.dt, prm.tol_position,
                                  prm.tol_axis, Q, P, D)
        if k < k1:
            q = _one_row(robot, ik, model, q, k, p_des, F_W, z_W, Q, P, D)
            k += 1
        k0 = k
        if progress is not None:
            progress(k0 - 1, K)


def _one_row(robot: Robot, ik: DifferentialIK, model, q: np.ndarray, k: int, p_des: np.ndarray, F_W: np.ndarray,
             z_W: np.ndarray, Q: np.ndarray, P: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Row k of the sweep from q, as the loop in ``precompensate`` does it; returns the new q."""
    prm = ik.params
    X, J = robot.fk_jacobian(q)
    if model is not None:
        D[k] = model.compliance_from_fk(X, J) @ F_W[k]
    p_cmd = p_des[k] - D[k]
    H, g, lb, ub, e_p, e_a = qp_pieces_at(robot, q, X, J, p_cmd, z_W, ik.q_ref, prm)
    if np.linalg.norm(e_p) >= prm.tol_position or np.linalg.norm(e_a) >= prm.tol_axis:
        q = ik.apply(q, p_cmd, H, g, lb, ub)
        X, J = robot.fk_jacobian(q)
        e_p, e_a, _, _ = errors_at(X, J, p_cmd, z_W)
        if np.linalg.norm(e_p) >= prm.tol_position or np.linalg.norm(e_a) >= prm.tol_axis:
            q = ik.solve(q, p_cmd, z_W).q
    Q[k], P[k] = q, p_cmd
    return q


def nominal_X_WI(robot: Robot) -> np.ndarray:
    """Default placement of the implant frame: axes parallel to W (z of I up, like the tool axis at
    the nominal pose), origin at the nominal burr centre, so the bed lies around the nominal
    milling pose."""
    X = np.eye(4)
    X[:3, 3] = robot.X_WT(robot.nominal_q)[:3, 3]
    return X


# ---------------------------------------------------------------- compiled (the sweep over the rows)
@njit(cache=True)
def precompensate_rows(k0, k1, q, M, X_NS, X_NT, p_des, F_W, has_model, inv_kq, C_tool, z_W, q_ref, w_position,
                       w_axis, w_reg, w_posture, q_min, q_max, margin, v_max, dt, tol_p, tol_a, Q, P, D):
    """compensation.precompensate's sweep over rows k0..k1-1 on a compiled chain with a joint-stiffness
    model (``has_model``; inv_kq, C_tool as in joint_compliance) or none: per row the deflection
    D = C(q) F_W at the current q, the command P = p_des - D, and one QP step from the previous q
    (taken only when the errors exceed tol_p (m) / tol_a (rad), its interior solution). Fills Q, P, D
    in place. Returns (k, q): k = k1 when all rows are done, else the first row the caller must
    solve itself (a bound binds, or one step did not reach the tolerance), q where it stands."""
    X_WS, X, J = chain_fk_jacobian(q, M, X_NS, X_NT)
    p_cmd = np.empty(3)
    for k in range(k0, k1):
        if has_model:
            C = joint_compliance(X, J, inv_kq, C_tool)
            for i in range(3):
                D[k, i] = C[i, 0] * F_W[k, 0] + C[i, 1] * F_W[k, 1] + C[i, 2] * F_W[k, 2]
        for i in range(3):
            p_cmd[i] = p_des[k, i] - D[k, i]
        H, g, lb, ub, e_p, e_a = qp_pieces_kernel(q, X, J, p_cmd, z_W, q_ref, w_position, w_axis, w_reg, w_posture,
                                                  q_min, q_max, margin, v_max, dt)
        if np.sqrt(np.sum(e_p * e_p)) >= tol_p or np.sqrt(np.sum(e_a * e_a)) >= tol_a:
            dq, ok = box_qp_interior_kernel(H, g, lb, ub)
            if not ok:
                return k, q
            q_new = q + dq
            X_WS, X_new, J_new = chain_fk_jacobian(q_new, M, X_NS, X_NT)
            wx, wy, wz = axis_cross(X_new, z_W)
            ep2, ea2 = 0.0, 0.0
            for i in range(3):
                ep2 += (p_cmd[i] - X_new[i, 3]) ** 2
            for a in range(2):
                ea2 += (X_new[0, a] * wx + X_new[1, a] * wy + X_new[2, a] * wz) ** 2
            if np.sqrt(ep2) >= tol_p or np.sqrt(ea2) >= tol_a:
                return k, q
            q, X, J = q_new, X_new, J_new
        for i in range(q.shape[0]):
            Q[k, i] = q[i]
        for i in range(3):
            P[k, i] = p_cmd[i]
    return k1, q



@njit(cache=True)
def _least_ahead(s: np.ndarray, a: np.ndarray, reach: np.ndarray) -> np.ndarray:
    """For each row k the least of a_j + a_k (s_j - s_k) / reach_k over the rows j >= k whose arc
    length lies within reach_k of s_k: a_k where nothing ahead is smaller, falling linearly to a
    smaller value ahead over that distance."""
    K = s.shape[0]
    out = np.empty(K)
    for k in range(K):
        m = a[k]
        if reach[k] > 0.0:
            end, slope, j = s[k] + reach[k], a[k] / reach[k], k + 1
            while j < K and s[j] <= end:
                m = min(m, a[j] + slope * (s[j] - s[k]))
                j += 1
        out[k] = m
    return out


def lead_force(s: np.ndarray, F_I: np.ndarray, C_I: np.ndarray, smooth_rows: float = 0.0) -> np.ndarray:
    """The force (N, I, (K, 3)) the pre-compensation's lead is made for: each row's predicted force
    F_I, scaled down where a smaller force is predicted ahead within the reach of the row's own
    expected deflection (|C_I F|, C_I a compliance in I, m/N; s the arc length, m), linearly over
    that distance (``_least_ahead``) and smoothed over ``smooth_rows`` rows (a Gaussian's sigma, as
    the force is). Where the engagement ends (the burr breaks out into a cavity milled before, a ring
    ends) or the feed stops for a corner, the lead fades out over the distance the deflection takes
    to relax, before the force is gone, so the burr has no lead left to spring past the bed when it
    leaves the stock or lunge into the corner's wall when it stops."""
    from ronaf.planner.trajectory import smooth_force

    F = np.asarray(F_I, float)
    if not len(F):
        return F.copy()
    fmag = np.sqrt(np.einsum("ij,ij->i", F, F))
    reach = np.linalg.norm(F @ np.asarray(C_I, float).T, axis=1)
    least = _least_ahead(np.ascontiguousarray(s, float), fmag, reach)
    k = np.zeros(len(F))  # no force: no lead to keep (the smoothing does not carry one over from the air)
    np.divide(least, fmag, out=k, where=fmag > 0)
    k = np.clip(smooth_force(np.minimum(k, 1.0)[:, None], smooth_rows)[:, 0], 0.0, 1.0)
    return F * k[:, None]


@warms_up
def _warm_up() -> None:
    _least_ahead(np.zeros(2), np.zeros(2), np.zeros(2))
    n = 6
    q, M, X, e3, Z = np.zeros(n), np.tile(np.eye(4), (n, 1, 1)), np.eye(4), np.array([0.0, 0.0, 1.0]), np.zeros((2, 3))
    precompensate_rows(0, 2, q, M, X, X, Z, Z, True, np.ones(n), np.eye(3), e3, q, 1.0, 0.05, 1e-6, 1e-6, q - 1.0,
                       q + 1.0, 0.0, np.ones(n), 0.004, 1e-9, 1e-9, np.zeros((2, n)), np.zeros((2, 3)), np.zeros((2, 3)))
