"""Differential IK as a QP on the burr pose (5-DOF task: position + tool axis).

Shaped like pink: a task contributes (H, g) to the objective, a limit contributes bounds on dq, the
solver only stacks them. Variables: dq (rad) for one step. Objective:

    w_p |Jp dq - e_p|^2 + w_a |Ja dq - e_a|^2 + w_post |dq - (q_ref - q)|^2 + damping |dq|^2

with Jp the translational Jacobian at T, Ja the two rows of the angular Jacobian perpendicular to
the tool axis (rotation about the axis is free), e the pose errors. Limits: q_min <= q + dq <= q_max
(with a margin), |dq| <= v_max dt. The redundancy objective pulls toward a reference posture (the
nominal milling posture) with a small weight; it keeps the free rotation about the tool axis
from wandering.

Backends: CasADi's conic interface to OSQP ("casadi"), OSQP directly ("osqp"), and damped least
squares without limits ("dls", the baseline).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import scipy.sparse as sp

from ronaf.models.chain import chain_fk_jacobian
from ronaf.models.errors import RonafValueError, UnreachableError
from ronaf.models.jit import njit, warms_up
from ronaf.models.robot import Robot


@dataclass(frozen=True)
class IKParams:
    w_position: float = 1.0
    w_axis: float = 0.05  # (m/rad)^2: 1 rad of axis error weighs like ~0.22 m
    w_posture: float = 1e-6  # biases the task by ~1e-7 m; keeps H well conditioned for OSQP
    damping: float = 1e-9
    limit_margin: float = np.deg2rad(2.0)
    dt: float | None = None  # per-step velocity limit; None: position limits only
    tol_position: float = 5e-7
    tol_axis: float = 5e-6
    max_iter: int = 30


@dataclass(frozen=True)
class IKResult:
    q: np.ndarray
    position_error: float
    axis_error: float
    iterations: int
    solve_us: float


def errors_at(X_WT: np.ndarray, J: np.ndarray, p_target: np.ndarray, z_target: np.ndarray):
    """(e_p (3,), e_a (2,), Jp (3x6), Ja (2x6)) at a burr pose X_WT with Jacobian J, for burr
    position p_target (m, W) and tool axis z_target: Ja holds the angular rows about x_T and y_T."""
    z = X_WT[:3, 2]
    e_p = p_target - X_WT[:3, 3]
    w = np.array([z[1] * z_target[2] - z[2] * z_target[1], z[2] * z_target[0] - z[0] * z_target[2],
                  z[0] * z_target[1] - z[1] * z_target[0]])  # cross product (np.cross costs 15 us here)
    xy = X_WT[:3, :2].T  # rows x_T, y_T
    e_a = xy @ w
    Ja = xy @ J[3:]
    return e_p, e_a, J[:3], Ja


def pose_errors(robot: Robot, q: np.ndarray, p_target: np.ndarray, z_target: np.ndarray):
    """errors_at for configuration q."""
    return errors_at(*robot.fk_jacobian(q), p_target, z_target)


def qp_pieces_at(robot: Robot, q: np.ndarray, X_WT: np.ndarray, J: np.ndarray, p_target: np.ndarray,
                 z_target: np.ndarray, q_ref: np.ndarray, prm: IKParams):
    """(H, g, lb, ub, e_p, e_a) of one step from q (with FK X_WT, J already evaluated there):
    min 1/2 dq'H dq + g'dq subject to lb <= dq <= ub."""
    # compiled (compiled): this runs every cycle; errors_at is the same error in numpy
    lo, hi = robot.q_bounds
    return qp_pieces_kernel(q, X_WT, J, p_target, z_target, q_ref, prm.w_position, prm.w_axis, prm.w_posture + prm.damping,
                            prm.w_posture, lo, hi, prm.limit_margin, robot.v_max, -1.0 if prm.dt is None else prm.dt)


def qp_pieces(robot: Robot, q: np.ndarray, p_target: np.ndarray, z_target: np.ndarray, q_ref: np.ndarray, prm: IKParams):
    """qp_pieces_at with FK and Jacobian evaluated at q."""
    return qp_pieces_at(robot, q, *robot.fk_jacobian(q), p_target, z_target, q_ref, prm)


class _Osqp:
    """OSQP on the box QP of n joints. The upper triangle of the dense n x n H in CSC order (column by
    column): OSQP's P pattern stays fixed, so updates never change the sparsity even when an entry
    happens to be zero."""

    def __init__(self, n: int) -> None:
        import osqp

        self.osqp, self.n = osqp, n
        tril_r, tril_c = np.tril_indices(n)
        self.rows, self.cols = tril_c, tril_r
        self.solver = None

    def solve(self, H, g, lb, ub):
        Px = H[self.rows, self.cols]
        if self.solver is None:
            P = sp.csc_matrix((Px, (self.rows, self.cols)), shape=(self.n, self.n))
            P.sort_indices()
            self.solver = self.osqp.OSQP()
            self.solver.setup(P=P, q=g, A=sp.identity(self.n, format="csc"), l=lb, u=ub, verbose=False,
                              eps_abs=1e-9, eps_rel=1e-9, polishing=False, warm_starting=True, max_iter=4000)
        else:
            self.solver.update(Px=Px, q=g, l=lb, u=ub)
        r = self.solver.solve(raise_error=False)
        return np.asarray(r.x)


class _Casadi:
    """CasADi's conic interface to OSQP on the box QP of n joints."""

    def __init__(self, n: int) -> None:
        import casadi

        self.ca, self.n = casadi, n
        Hs = casadi.Sparsity.dense(n, n)
        As = casadi.Sparsity.dense(1, n)
        self.solver = casadi.conic("ik", "osqp", {"h": Hs, "a": As}, {
            "osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": False, "max_iter": 4000},
            "error_on_fail": False,
        })
        self.x0 = np.zeros(n)

    def solve(self, H, g, lb, ub):
        r = self.solver(h=H, g=g, a=np.zeros((1, self.n)), lba=-1.0, uba=1.0, lbx=lb, ubx=ub, x0=self.x0)
        x = np.asarray(r["x"]).ravel()
        self.x0 = x
        return x


def box_qp_interior(H: np.ndarray, g: np.ndarray, lb: np.ndarray, ub: np.ndarray) -> np.ndarray | None:
    """The solution of min 1/2 x'H x + g'x s.t. lb <= x <= ub when no bound is active, else None.

    For a convex QP the unconstrained minimiser -H^-1 g, when it satisfies the bounds, is the
    constrained one too (no bound active, KKT with zero multipliers). A streaming step is almost
    always of this kind (the step limit binds only in fast moves); the solver is needed only when a
    bound would be active."""
    x, ok = box_qp_interior_kernel(H, g, lb, ub)  # Cholesky; not ok also when H is not positive definite
    return x if ok else None


class _Dls:
    """Damped least squares: the unconstrained step (the bounds are ignored)."""

    def __init__(self, n: int) -> None:
        self.n = n

    def solve(self, H, g, lb, ub):
        return np.linalg.solve(H, -g)


@dataclass
class DifferentialIK:
    """Warm-started iterative IK to a burr position and tool axis in W."""

    robot: Robot
    params: IKParams = field(default_factory=IKParams)
    backend: str = "osqp"
    q_ref: np.ndarray | None = None
    # take the exact no-active-bound solution when it is feasible and call the backend only when a
    # bound would bind (the same answer, see box_qp_interior); False: the backend solves every step
    interior_first: bool = True

    def __post_init__(self) -> None:
        backends = {"osqp": _Osqp, "casadi": _Casadi, "dls": _Dls}
        if self.backend not in backends:
            raise RonafValueError(f"IK backend must be one of {sorted(backends)}, got {self.backend!r}")
        self._solver = backends[self.backend](self.robot.nq)
        if self.q_ref is None:
            self.q_ref = self.robot.nominal_q.copy()

    def step(self, q: np.ndarray, p_target: np.ndarray, z_target: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One QP step from q; returns (q_new, e_p, e_a) with the errors before the step."""
        H, g, lb, ub, e_p, e_a = qp_pieces(self.robot, q, p_target, z_target, self.q_ref, self.params)
        return self.apply(q, p_target, H, g, lb, ub), e_p, e_a

    def stream_step(self, q: np.ndarray, p_target: np.ndarray, z_target: np.ndarray) -> np.ndarray:
        """``step``'s q_new alone (the streaming loop's one step per cycle): on a compiled chain with
        ``interior_first``, FK, QP and its interior solution are one call, and the backend is asked
        only when a bound binds; the same answer as ``step``."""
        robot, prm = self.robot, self.params
        if robot.chain is None or not self.interior_first:
            return self.step(q, p_target, z_target)[0]
        q = robot._q(q)
        lo, hi = robot.q_bounds
        dq, ok, H, g, lb, ub = ik_stream_step(q, *robot.chain, p_target, z_target, self.q_ref, prm.w_position, prm.w_axis,
                                              prm.w_posture + prm.damping, prm.w_posture, lo, hi, prm.limit_margin,
                                              robot.v_max, -1.0 if prm.dt is None else prm.dt)
        if not ok:
            dq = self._solver.solve(H, g, lb, ub)
        if not math.isfinite(float(dq @ dq)):
            raise UnreachableError("IK QP returned no finite step", {"q": q.tolist(), "p_target": p_target.tolist()})
        return q + dq

    def apply(self, q, p_target, H, g, lb, ub) -> np.ndarray:
        """q + the QP's step (see ``interior_first``)."""
        dq = box_qp_interior(H, g, lb, ub) if self.interior_first else None
        if dq is None:
            dq = self._solver.solve(H, g, lb, ub)
        if not np.all(np.isfinite(dq)):
            raise UnreachableError("IK QP returned no finite step", {"q": q.tolist(), "p_target": p_target.tolist()})
        return q + dq

    def solve(self, q0: np.ndarray, p_target: np.ndarray, z_target=np.array([0.0, 0.0, 1.0])) -> IKResult:
        """Iterate to convergence (position < tol_position m, axis < tol_axis rad) or raise
        UnreachableError carrying the problem. FK and the Jacobian are evaluated once per step: the
        same evaluation gives the convergence test and the QP."""
        prm = self.params
        q = np.asarray(q0, float).copy()
        z_target = np.asarray(z_target, float) / np.linalg.norm(z_target)
        t0 = time.perf_counter()
        for it in range(prm.max_iter + 1):
            H, g, lb, ub, e_p, e_a = qp_pieces(self.robot, q, p_target, z_target, self.q_ref, prm)
            if np.linalg.norm(e_p) < prm.tol_position and np.linalg.norm(e_a) < prm.tol_axis:
                return IKResult(q, float(np.linalg.norm(e_p)), float(np.linalg.norm(e_a)), it, (time.perf_counter() - t0) * 1e6)
            if it == prm.max_iter:
                break
            q = self.apply(q, p_target, H, g, lb, ub)
        e_p, e_a, _, _ = pose_errors(self.robot, q, p_target, z_target)
        raise UnreachableError(
            f"burr target {np.round(p_target * 1e3, 3).tolist()} mm not reached: position error "
            f"{np.linalg.norm(e_p) * 1e3:.3f} mm, axis error {np.degrees(np.linalg.norm(e_a)):.3f} deg "
            f"after {prm.max_iter} steps",
            {"q0": np.asarray(q0).tolist(), "p_target": p_target.tolist(), "z_target": z_target.tolist(), "q_last": q.tolist()},
        )


# ---------------------------------------------------------------- compiled (the per-cycle QP step)
@njit(cache=True)
def axis_cross(X_WT: np.ndarray, z_target: np.ndarray):
    """z_T x z_target (the tool axis of the pose X_WT against the wanted one): the axis error is its
    projection on x_T and y_T."""
    zx, zy, zz = X_WT[0, 2], X_WT[1, 2], X_WT[2, 2]
    return zy * z_target[2] - zz * z_target[1], zz * z_target[0] - zx * z_target[2], zx * z_target[1] - zy * z_target[0]


@njit(cache=True)
def qp_pieces_kernel(q, X_WT, J, p_target, z_target, q_ref, w_position, w_axis, w_reg, w_posture,
                     q_min, q_max, margin, v_max, dt):
    """The differential-IK QP of compensation.ik (see qp_pieces_at there): H (n x n), g, lb, ub on dq
    (rad), and the errors e_p (3, m) and e_a (2, rad) before the step. ``w_reg`` = w_posture + damping;
    joint limits q_min/q_max shrunk by ``margin`` (rad); per-step limit v_max * dt (rad; dt <= 0: none)."""
    n = q.shape[0]
    A = np.empty((5, n))
    e = np.empty(5)
    e_p = np.empty(3)
    e_a = np.empty(2)
    sp_, sa = np.sqrt(w_position), np.sqrt(w_axis)
    wx, wy, wz = axis_cross(X_WT, z_target)
    for r in range(3):
        e_p[r] = p_target[r] - X_WT[r, 3]
        e[r] = e_p[r] * sp_
        for j in range(n):
            A[r, j] = J[r, j] * sp_
    for a in range(2):  # rows x_T, y_T of the angular part
        e_a[a] = X_WT[0, a] * wx + X_WT[1, a] * wy + X_WT[2, a] * wz
        e[3 + a] = e_a[a] * sa
        for j in range(n):
            A[3 + a, j] = (X_WT[0, a] * J[3, j] + X_WT[1, a] * J[4, j] + X_WT[2, a] * J[5, j]) * sa
    H = np.empty((n, n))
    g = np.empty(n)
    lb = np.empty(n)
    ub = np.empty(n)
    for i in range(n):
        for j in range(i, n):
            acc = 0.0
            for r in range(5):
                acc += A[r, i] * A[r, j]
            H[i, j] = 2.0 * acc
            H[j, i] = 2.0 * acc
        H[i, i] += 2.0 * w_reg
        acc = 0.0
        for r in range(5):
            acc += A[r, i] * e[r]
        g[i] = -2.0 * (acc + w_posture * (q_ref[i] - q[i]))
        lb[i] = q_min[i] + margin - q[i]
        ub[i] = q_max[i] - margin - q[i]
        if dt > 0.0:
            lb[i] = max(lb[i], -v_max[i] * dt)
            ub[i] = min(ub[i], v_max[i] * dt)
        lb[i] = min(lb[i], ub[i])
    return H, g, lb, ub, e_p, e_a


@njit(cache=True)
def box_qp_interior_kernel(H, g, lb, ub):
    """(x, ok): x = -H^-1 g by Cholesky, ok when H is positive definite, x is finite and within
    [lb, ub] (then x solves the box QP; see compensation.ik.box_qp_interior)."""
    n = g.shape[0]
    L = np.zeros((n, n))
    x = np.zeros(n)
    for j in range(n):
        d = H[j, j]
        for k in range(j):
            d -= L[j, k] * L[j, k]
        if not d > 0.0:
            return x, False
        L[j, j] = np.sqrt(d)
        for i in range(j + 1, n):
            s = H[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    y = np.empty(n)
    for i in range(n):  # L y = -g
        s = -g[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):  # L^T x = y
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    for i in range(n):
        if not (np.isfinite(x[i]) and lb[i] <= x[i] <= ub[i]):
            return x, False
    return x, True


@njit(cache=True)
def _solve_free(H, g, x, free):
    """x with its free entries replaced by the minimiser of the QP over them, the others held:
    H_FF x_F = -(g_F + H_FB x_B) by Cholesky; ok False when H_FF is not positive definite."""
    n = g.shape[0]
    idx = np.empty(n, np.int64)
    m = 0
    for i in range(n):
        if free[i]:
            idx[m] = i
            m += 1
    Hf = np.empty((m, m))
    rhs = np.empty(m)
    for a in range(m):
        i = idx[a]
        s = -g[i]
        for j in range(n):
            if not free[j]:
                s -= H[i, j] * x[j]
        rhs[a] = s
        for b in range(m):
            Hf[a, b] = H[i, idx[b]]
    y, ok = box_qp_interior_kernel(Hf, -rhs, np.full(m, -np.inf), np.full(m, np.inf))
    out = x.copy()
    for a in range(m):
        out[idx[a]] = y[a]
    return out, ok


@njit(cache=True)
def box_qp_active_set(H, g, lb, ub):
    """min 1/2 x'H x + g'x subject to lb <= x <= ub, H positive definite (a few variables): the
    primal active-set method from the feasible point nearest 0. Each pass solves the free
    variables with the others at their bounds; a solution beyond a bound is cut back to it (that
    bound joins the set), and at a solution within them the bound whose multiplier has the wrong
    sign leaves. Returns (x, ok); ok False when H is not positive definite or it does not settle
    (it settles in at most a few passes per variable)."""
    n = g.shape[0]
    x = np.minimum(np.maximum(np.zeros(n), lb), ub)
    free = np.ones(n, np.bool_)
    for i in range(n):
        if lb[i] >= ub[i] or lb[i] > 0.0 or ub[i] < 0.0:
            free[i] = False
    for _ in range(10 * n + 10):
        y, ok = _solve_free(H, g, x, free)
        if not ok:
            return x, False
        # the longest step from x toward y that stays within the bounds
        alpha, hit = 1.0, -1
        for i in range(n):
            if free[i]:
                d = y[i] - x[i]
                if d > 0.0 and y[i] > ub[i]:
                    a = (ub[i] - x[i]) / d
                elif d < 0.0 and y[i] < lb[i]:
                    a = (lb[i] - x[i]) / d
                else:
                    continue
                if a < alpha:
                    alpha, hit = a, i
        if hit >= 0:
            for i in range(n):
                if free[i]:
                    x[i] += alpha * (y[i] - x[i])
            x[hit] = ub[hit] if y[hit] > ub[hit] else lb[hit]
            free[hit] = False
            continue
        x = y
        # multipliers of the bounds held: the gradient there must push against its bound
        worst, leave = 0.0, -1
        for i in range(n):
            if free[i] or lb[i] >= ub[i]:
                continue
            grad = g[i]
            for j in range(n):
                grad += H[i, j] * x[j]
            wrong = -grad if x[i] <= lb[i] else grad  # at lb the gradient must be >= 0, at ub <= 0
            if wrong > worst:
                worst, leave = wrong, i
        if leave < 0:
            return x, True
        free[leave] = True
    return x, False


@njit(cache=True)
def ik_stream_step(q, M, X_NS, X_NT, p_target, z_target, q_ref, w_position, w_axis, w_reg, w_posture, q_min, q_max,
                   margin, v_max, dt):
    """One streaming IK step in one call: the chain's FK and Jacobian at q (chain_fk_jacobian), the
    QP (qp_pieces_kernel, same arguments) and its no-active-bound solution (box_qp_interior_kernel).
    Returns (dq, ok, H, g, lb, ub): with ok False a bound binds, and the caller solves the QP."""
    X_WS, X_WT, J = chain_fk_jacobian(q, M, X_NS, X_NT)
    H, g, lb, ub, e_p, e_a = qp_pieces_kernel(q, X_WT, J, p_target, z_target, q_ref, w_position, w_axis, w_reg,
                                              w_posture, q_min, q_max, margin, v_max, dt)
    dq, ok = box_qp_interior_kernel(H, g, lb, ub)
    return dq, ok, H, g, lb, ub


@njit(cache=True)
def ik_stream_step_solved(q, M, X_NS, X_NT, p_target, z_target, q_ref, w_position, w_axis, w_reg, w_posture, q_min,
                          q_max, margin, v_max, dt):
    """``ik_stream_step`` solved to the end in one call: where a bound binds, the box QP by the
    active-set method (``box_qp_active_set``). Returns (dq, ok): ok False only where no finite
    step was found (H not positive definite)."""
    dq, ok, H, g, lb, ub = ik_stream_step(q, M, X_NS, X_NT, p_target, z_target, q_ref, w_position, w_axis, w_reg, w_posture,
                                          q_min, q_max, margin, v_max, dt)
    if not ok:
        dq, ok = box_qp_active_set(H, g, lb, ub)
    for i in range(dq.shape[0]):
        if not np.isfinite(dq[i]):
            ok = False
    return dq, ok



@warms_up
def _warm_up() -> None:
    n = 6
    q, M, X = np.zeros(n), np.tile(np.eye(4), (n, 1, 1)), np.eye(4)
    _, X_WT, J = chain_fk_jacobian(q, M, X, X)
    e3 = np.array([0.0, 0.0, 1.0])
    H, g, lb, ub, _, _ = qp_pieces_kernel(q, X_WT, J, e3, e3, q, 1.0, 0.05, 1e-6, 1e-6, q - 1.0, q + 1.0, 0.0, np.ones(n), 0.004)
    box_qp_interior_kernel(H, g, lb, ub)
    ik_stream_step(q, M, X, X, e3, e3, q, 1.0, 0.05, 1e-6, 1e-6, q - 1.0, q + 1.0, 0.0, np.ones(n), 0.004)
    box_qp_active_set(H, g, lb, ub)
