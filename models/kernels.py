"""Compiled kernels for the per-cycle hot path (numba; SI units, frames in the names).

The streaming corrector and the simulated cell evaluate the arm's kinematics several times per
4 ms cycle. Through Pinocchio's Python bindings one FK-plus-Jacobian costs 15-20 us, nearly all of
it binding and array-conversion overhead around ~3 us of C++. A serial chain of revolute joints
about their own z axes (the RX90, and any URDF built from a DH table) needs only 4x4 products per
joint, which compiled here costs about 1 us per call. Pinocchio stays the model of record: the
chain's constant placements are read from the Pinocchio model, and the tests hold both to 1e-12.

Kernels are compiled on first use and cached (``cache=True``), so a process after the first one
loads them in about a second instead of compiling for ~15 s. numba caches next to this file, or in
the user's cache directory, or in ``NUMBA_CACHE_DIR`` when it is set. Where none of them is
writable (a read-only install run by a service account without a home) numba refuses to decorate
at all; ronaf then caches in a directory of its own under the system's temporary directory, one
per user, created 0700 and used only if it is owned by the user and closed to others (a cache file
is code the process loads). If that fails too, the kernels are compiled in every process, with a
warning.
"""

from __future__ import annotations

import math
import os
import stat
import tempfile
import warnings

import numpy as np
from numba import config as _numba_config
from numba import njit as _numba_njit


def private_cache_dir(base: str | None = None) -> str | None:
    """This user's own kernel cache directory under ``base`` (default: the system's temporary
    directory), created 0700 if missing; None unless it is a real directory owned by this user that
    no one else may write to or read (a cache file is code the process loads), or on a system
    without user ids."""
    getuid = getattr(os, "getuid", None)
    if getuid is None:
        return None
    path = os.path.join(base or tempfile.gettempdir(), f"ronaf-numba-{getuid()}")
    try:
        os.makedirs(path, mode=0o700, exist_ok=True)
        st = os.lstat(path)
    except OSError:
        return None
    if not stat.S_ISDIR(st.st_mode) or st.st_uid != getuid() or st.st_mode & 0o077:
        return None
    return path


_fallback: dict = {}  # the private directory once chosen, or None when there is none


def njit(**options):
    """numba's ``njit(**options)``; with ``cache=True`` and no cache location numba can write to,
    cached in ``private_cache_dir()`` instead, else compiled without a cache (one warning)."""
    def decorate(fn):
        try:
            return _numba_njit(**options)(fn)
        except RuntimeError as e:  # "cannot cache function ...: no locator available"
            if not options.get("cache") or "cannot cache" not in str(e):
                raise
        if "dir" not in _fallback:
            _fallback["dir"] = private_cache_dir()
        if _fallback["dir"] is not None:
            old = _numba_config.CACHE_DIR  # the locator is chosen while decorating: only this function
            _numba_config.CACHE_DIR = _fallback["dir"]
            try:
                return _numba_njit(**options)(fn)
            except RuntimeError:
                pass
            finally:
                _numba_config.CACHE_DIR = old
        if not _fallback.get("warned"):
            _fallback["warned"] = True
            warnings.warn("models.kernels: no writable cache directory for the compiled kernels (set NUMBA_CACHE_DIR); "
                          "each process compiles them, about 15 s", RuntimeWarning, stacklevel=2)
        return _numba_njit(**{**options, "cache": False})(fn)
    return decorate


@njit(cache=True, fastmath=False)
def chain_fk_jacobian(q: np.ndarray, M: np.ndarray, X_NS: np.ndarray, X_NT: np.ndarray):
    """(X_WS, X_WT, J_T) of a serial chain of revolute-z joints.

    q (n,) rad; M (n, 4, 4): joint j's placement in joint j-1's frame (joint 0's in W) before its
    rotation RotZ(q_j); X_NS, X_NT: the sensor frame S and the burr centre T in the last joint's
    frame. J_T (6, n) is world-aligned at T: rows v_WT (m/s) then w_WT (rad/s) per rad/s."""
    n = q.shape[0]
    X = np.eye(4)
    P = np.empty((n, 3))
    Z = np.empty((n, 3))
    Y = np.empty((4, 4))
    for j in range(n):
        # X <- X @ M[j]
        for r in range(3):
            for c in range(4):
                acc = 0.0
                for k in range(4):
                    acc += X[r, k] * M[j, k, c]
                Y[r, c] = acc
        c_, s_ = np.cos(q[j]), np.sin(q[j])
        # X <- Y @ RotZ(q_j): columns 0 and 1 rotate, 2 and 3 stay
        for r in range(3):
            x0, x1 = Y[r, 0], Y[r, 1]
            X[r, 0] = c_ * x0 + s_ * x1
            X[r, 1] = -s_ * x0 + c_ * x1
            X[r, 2] = Y[r, 2]
            X[r, 3] = Y[r, 3]
            P[j, r] = Y[r, 3]
            Z[j, r] = Y[r, 2]
    X_WS = np.zeros((4, 4))
    X_WT = np.zeros((4, 4))
    for r in range(3):
        for c in range(4):
            a = 0.0
            b = 0.0
            for k in range(4):
                a += X[r, k] * X_NS[k, c]
                b += X[r, k] * X_NT[k, c]
            X_WS[r, c] = a
            X_WT[r, c] = b
    X_WS[3, 3] = 1.0
    X_WT[3, 3] = 1.0
    J = np.empty((6, n))
    for j in range(n):
        dx = X_WT[0, 3] - P[j, 0]
        dy = X_WT[1, 3] - P[j, 1]
        dz = X_WT[2, 3] - P[j, 2]
        zx, zy, zz = Z[j, 0], Z[j, 1], Z[j, 2]
        J[0, j] = zy * dz - zz * dy
        J[1, j] = zz * dx - zx * dz
        J[2, j] = zx * dy - zy * dx
        J[3, j] = zx
        J[4, j] = zy
        J[5, j] = zz
    return X_WS, X_WT, J


@njit(cache=True)
def joint_compliance(X_WT: np.ndarray, J: np.ndarray, inv_kq: np.ndarray, C_tool: np.ndarray) -> np.ndarray:
    """C_W = Jv diag(inv_kq) Jv^T + R_WT C_tool R_WT^T (m/N), Jv the translational rows of J (m/rad),
    inv_kq (n,) rad/(N m), C_tool (3x3, m/N) in the tool frame T."""
    n = J.shape[1]
    C = np.zeros((3, 3))
    RC = np.zeros((3, 3))
    for r in range(3):
        for c in range(3):
            acc = 0.0
            for k in range(3):
                acc += X_WT[r, k] * C_tool[k, c]
            RC[r, c] = acc
    for r in range(3):
        for c in range(r, 3):
            acc = 0.0
            for j in range(n):
                acc += J[r, j] * inv_kq[j] * J[c, j]
            for k in range(3):
                acc += RC[r, k] * X_WT[c, k]
            C[r, c] = acc
            C[c, r] = acc
    return C


@njit(cache=True)
def _axis_cross(X_WT: np.ndarray, z_target: np.ndarray):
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
    wx, wy, wz = _axis_cross(X_WT, z_target)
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
            wx, wy, wz = _axis_cross(X_new, z_W)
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
def min_sq_distance(P: np.ndarray, p: np.ndarray, lo: int, hi: int) -> float:
    """Smallest squared distance (m^2) from p (3,) to the rows lo..hi-1 of P (n, 3); inf if none."""
    best = np.inf
    for i in range(max(lo, 0), min(hi, P.shape[0])):
        dx, dy, dz = P[i, 0] - p[0], P[i, 1] - p[1], P[i, 2] - p[2]
        best = min(best, dx * dx + dy * dy + dz * dz)
    return best


@njit(cache=True)
def _inv3(R: np.ndarray) -> np.ndarray:
    """Inverse of a 3x3 by the adjugate (for near-rotations: well conditioned)."""
    a, b, c = R[0, 0], R[0, 1], R[0, 2]
    d, e, f = R[1, 0], R[1, 1], R[1, 2]
    g, h, i = R[2, 0], R[2, 1], R[2, 2]
    A, B, C = e * i - f * h, -(d * i - f * g), d * h - e * g
    det = a * A + b * B + c * C
    out = np.empty((3, 3))
    out[0, 0], out[1, 0], out[2, 0] = A / det, B / det, C / det
    out[0, 1], out[1, 1], out[2, 1] = -(b * i - c * h) / det, (a * i - c * g) / det, -(a * h - b * g) / det
    out[0, 2], out[1, 2], out[2, 2] = (b * f - c * e) / det, -(a * f - c * d) / det, (a * e - b * d) / det
    return out


@njit(cache=True)
def nearest_rotation_kernel(M: np.ndarray) -> np.ndarray:
    """The rotation nearest a 3x3 close to one: Newton's polar iteration R <- (R + R^-T) / 2 to
    convergence (quadratic; what an SVD projection gives)."""
    R = M.copy()
    for _ in range(8):
        Ri = _inv3(R)
        change = 0.0
        for r in range(3):
            for c in range(3):
                v = 0.5 * (R[r, c] + Ri[c, r])
                change = max(change, abs(v - R[r, c]))
                R[r, c] = v
        if change < 1e-13:
            break
    return R


@njit(cache=True)
def relative_pose(X_OA: np.ndarray, X_OB: np.ndarray) -> np.ndarray:
    """X_AB = X_OA^-1 X_OB of two rigid 4x4 poses in a common frame O."""
    X = np.zeros((4, 4))
    for r in range(3):
        for c in range(4):
            acc = 0.0
            for k in range(3):
                acc += X_OA[k, r] * (X_OB[k, c] - (X_OA[k, 3] if c == 3 else 0.0))
            X[r, c] = acc
    X[3, 3] = 1.0
    return X


@njit(cache=True)
def blend_pose(X_avg: np.ndarray, X_new: np.ndarray, a: float) -> np.ndarray:
    """(1 - a) X_avg + a X_new with the rotation part projected back onto SO(3): one step of a
    running average of nearby rigid poses."""
    M = (1.0 - a) * X_avg + a * X_new
    M[:3, :3] = nearest_rotation_kernel(M[:3, :3].copy())
    return M


@njit(cache=True)
def point_in(X_AO: np.ndarray, X_OB: np.ndarray, X_BC: np.ndarray) -> np.ndarray:
    """The origin of C in A, p_AC (3,), through X_AO X_OB X_BC."""
    p_B = X_BC[:3, 3]
    p_O = np.empty(3)
    for r in range(3):
        p_O[r] = X_OB[r, 0] * p_B[0] + X_OB[r, 1] * p_B[1] + X_OB[r, 2] * p_B[2] + X_OB[r, 3]
    p_A = np.empty(3)
    for r in range(3):
        p_A[r] = X_AO[r, 0] * p_O[0] + X_AO[r, 1] * p_O[1] + X_AO[r, 2] * p_O[2] + X_AO[r, 3]
    return p_A


@njit(cache=True)
def nearest_index(t: np.ndarray, t0: float) -> int:
    """Index of the entry of t closest to t0 (entries at -inf never win against a finite one)."""
    best, k = np.inf, 0
    for i in range(t.shape[0]):
        d = abs(t[i] - t0)
        if d < best:
            best, k = d, i
    return k


@njit(cache=True)
def ball_cut(h: np.ndarray, x0: float, y0: float, res: float, cx: float, cy: float, cz: float, r: float,
             commit: bool) -> float:
    """Volume (m^3) a ball of radius r (m) centred at (cx, cy, cz) removes from the height map h
    (cell (i, j) at x0 + i res, y0 + j res; surface heights in m); lowers h there when ``commit``."""
    if cz - r >= 0.0:
        return 0.0
    nx, ny = h.shape
    i0 = max(0, int(np.floor((cx - r - x0) / res)))
    i1 = min(nx, int(np.ceil((cx + r - x0) / res)) + 1)
    j0 = max(0, int(np.floor((cy - r - y0) / res)))
    j1 = min(ny, int(np.ceil((cy + r - y0) / res)) + 1)
    r2 = r * r
    removed = 0.0
    for i in range(i0, i1):
        x = x0 + res * i - cx
        for j in range(j0, j1):
            y = y0 + res * j - cy
            d2 = x * x + y * y
            if d2 < r2:
                zb = cz - np.sqrt(r2 - d2)
                if zb < h[i, j]:
                    removed += h[i, j] - zb
                    if commit:
                        h[i, j] = zb
    return removed * res * res


@njit(cache=True)
def _mv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """A @ x for a 3x3 A (loops: numba's @ goes through BLAS, ~1 us for a 3-vector)."""
    out = np.zeros(3)
    for i in range(3):
        out[i] = A[i, 0] * x[0] + A[i, 1] * x[1] + A[i, 2] * x[2]
    return out


@njit(cache=True)
def _mtv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """A.T @ x for a 3x3 A."""
    out = np.zeros(3)
    for i in range(3):
        out[i] = A[0, i] * x[0] + A[1, i] * x[1] + A[2, i] * x[2]
    return out


@njit(cache=True)
def secular_direction(Cf: np.ndarray, b: np.ndarray, u_old: np.ndarray) -> np.ndarray:
    """The unit u with b = lambda u + Cf u for some lambda >= 0 (Cf symmetric positive semidefinite,
    m; b in m): the burr's own step solved together with the deflection along it (see
    models.cell.MillingForce._direction). u_old when the step is shorter than the deflection
    (no solution with lambda >= 0) or degenerate."""
    return _secular(Cf, b, u_old)[0]


@njit(cache=True)
def _secular(Cf: np.ndarray, b: np.ndarray, u_old: np.ndarray):
    """(u, s2): secular_direction's u, and s2 = |Cf^-1 b|^2, which is at most 1 where there is no
    solution with lambda >= 0 (Cf = f C: at the force f sqrt(s2) the solution is lambda = 0, the burr
    at rest against the stock)."""
    w, Q = np.linalg.eigh(Cf)
    w = np.maximum(w, 1e-12)  # m: a direction without compliance
    bq = _mtv(Q, b)
    s2 = np.sum((bq / w) ** 2)
    if s2 <= 1.0:
        return u_old, s2
    # |r(l)| = 1 with r = (l + w)^-1 bq: Newton on psi(l) = 1/|r(l)| - 1, which is increasing, concave
    # and nearly linear in l (the secular-equation form of trust-region solvers), from l = 0 where
    # psi < 0: monotone, no overshoot, a few steps even when an eigenvalue is tiny (Newton on
    # |r|^2 - 1 instead grows l by only ~1.5x per step there)
    lam = 0.0
    for _ in range(60):
        rr = bq / (lam + w)
        nr = np.sqrt(np.sum(rr * rr))
        if nr - 1.0 < 1e-12:
            break
        lam += (nr - 1.0) * nr * nr / np.sum(rr * rr / (lam + w))
    u = _mv(Q, bq / (lam + w))
    nu = np.sqrt(np.sum(u * u))
    return (u / nu if nu > 1e-12 else u_old), s2


@njit(cache=True)
def _cut_speed(f: float, A: float, mat: np.ndarray) -> float:
    """The feed (m/s) at which a cut of cross-section A (m^2) needs the feed force f (N): the cutting
    model inverted, plus the rubbing creep. mat = (k_c, v_ref, exponent, k_axial, k_edge, scale,
    tool_radius, v_creep)."""
    k_c, v_ref, e, k_edge, s, r, v_creep = mat[0], mat[1], mat[2], mat[4], mat[5], mat[6], mat[7]
    edge = k_edge * A / r
    cut = max(f / s - edge, 0.0) / (k_c * A)
    return v_ref * cut ** (1.0 / e) + v_creep * f / (s * (edge + k_c * A) + 1e-12)


@njit(cache=True)
def _axial_part(u: np.ndarray, k_axial: float) -> float:
    return k_axial * max(1.0 - u[2] * u[2], 0.0)


@njit(cache=True)
def _feed_force_end(u: np.ndarray, drive: np.ndarray, C: np.ndarray, has_C: bool, A: float, f_prev: float,
                    dt: float, mat: np.ndarray) -> float:
    """The feed-opposing force (N) at the end of the period for feed direction u, engagement A and
    the arm's drive (m), from f_prev: df/dt = (v_drive - v(f, A)) / c along u, clipped at the
    equilibrium; backing off unloads the spring."""
    if A <= 1e-12:
        return 0.0
    k_c, v_ref, e, k_axial, k_edge, s, r = mat[0], mat[1], mat[2], mat[3], mat[4], mat[5], mat[6]
    v_drive = (drive[0] * u[0] + drive[1] * u[1] + drive[2] * u[2]) / dt
    a = _axial_part(u, k_axial)
    f_eq = s * (k_c * A * (max(v_drive, 0.0) / v_ref) ** e + k_edge * A / r)
    c = 0.0
    if has_C:
        d = np.array([-u[0], -u[1], -u[2] + a])
        Cd = _mv(C, d)
        c = -(u[0] * Cd[0] + u[1] * Cd[1] + u[2] * Cd[2])
    if c <= 1e-9:
        return f_eq
    f_new = f_prev + dt * (v_drive - _cut_speed(f_prev, A, mat)) / c
    if v_drive < 0.0:
        return max(f_new, 0.0)
    if f_prev <= f_eq:
        return max(min(f_new, f_eq), 0.0)
    return max(max(f_new, f_eq), 0.0)


@njit(cache=True)
def _feed_direction(n: np.ndarray, p_act: np.ndarray, has_p_act: bool, C: np.ndarray, has_C: bool, f: float,
                    u_keep: np.ndarray, f_axial: float):
    """The burr's feed direction for the feed force f and the axial force f_axial (N, along +z) it
    ends the period with (see models.cell.MillingForce), and the largest feed force (N) the spring
    holds without the burr stepping back against its cut: inf where the step equation has a
    solution, f |(f C)^-1 b| below f where it has none (u is then kept)."""
    if not has_p_act:
        return u_keep, np.inf
    if not has_C or f <= 0.0:
        b = n - p_act
        nb = np.sqrt(b[0] * b[0] + b[1] * b[1] + b[2] * b[2])
        return (b / nb if nb > 1e-10 else u_keep), np.inf
    b = n + f_axial * C[:, 2] - p_act
    u, s2 = _secular(f * 0.5 * (C + C.T), b, u_keep)
    return u, (f * np.sqrt(s2) if s2 < 1.0 else np.inf)


@njit(cache=True)
def _engagement(h: np.ndarray, x0: float, y0: float, res: float, p: np.ndarray, u: np.ndarray, probe: float,
                r: float) -> float:
    ahead = ball_cut(h, x0, y0, res, p[0] + probe * u[0], p[1] + probe * u[1], p[2] + probe * u[2], r, False)
    here = ball_cut(h, x0, y0, res, p[0], p[1], p[2], r, False)
    return max(ahead - here, 0.0) / probe


@njit(cache=True)
def milling_period(h: np.ndarray, x0: float, y0: float, res: float, n: np.ndarray, p: np.ndarray, p_act: np.ndarray,
                   has_p_act: bool, C: np.ndarray, has_C: bool, u_prev: np.ndarray, f_prev: float, drive: np.ndarray,
                   mat: np.ndarray, dt: float, probe: float, f_turn: float, iterations: int):
    """One period of models.cell.MillingForce (frame I, SI): the feed direction u and the feed force f
    at its end as a fixed point (u solved with the feed and the axial force the period ends at, f
    integrated along u), the engagement A probed again when u turns by more than ~2 degrees from
    where it was last probed. The first pass starts from the forces of the period before; the later
    ones average the last two feed forces (the undamped iteration can alternate between a burr the
    axial force lifts off the stock and one that cuts). Returns (u, f, A, settled); unsettled, the
    first pass. n, p: the undeflected burr centre and where the burr is estimated to be; p_act:
    where it was last period; mat as in _cut_speed."""
    k_axial = mat[3]
    f, f_ax, u = f_prev, f_prev * _axial_part(u_prev, k_axial), u_prev
    u1, u_A = u_prev, u_prev
    f1, A1, A = 0.0, 0.0, 0.0
    for it in range(iterations):
        u, f_hold = _feed_direction(n, p_act, has_p_act, C, has_C, f, u, f_ax)
        if f_prev > f_turn and u[0] * u_prev[0] + u[1] * u_prev[1] + u[2] * u_prev[2] < 0.5:
            u = u_prev  # a loaded burr sits against the stock: the arm backing off unloads it, not turns it
        if it == 0 or u[0] * u_A[0] + u[1] * u_A[1] + u[2] * u_A[2] < 0.9994:
            A, u_A = _engagement(h, x0, y0, res, p, u, probe, mat[6]), u
        # a burr whose step would go back against its cut at this force is not pressing into the
        # stock: the force is at most what the spring holds with the burr at rest (lambda = 0)
        f_new = min(_feed_force_end(u, drive, C, has_C, A, f_prev, dt, mat), f_hold)
        a = _axial_part(u, k_axial)
        f_ax_new = f_new * a
        if it == 0:
            u1, f1, A1 = u, f_new, A
        if abs(f_new - f) <= 1e-3 * max(f_new, 1e-3) and abs(f_ax_new - f_ax) <= 1e-3 * max(f_ax_new, 1e-3):
            return u, f_new, A, True
        f = f_new if it == 0 else 0.5 * (f + f_new)
        f_ax = f * a
    return u1, f1, A1, False


@njit(cache=True)
def milling_period_W(h: np.ndarray, x0: float, y0: float, res: float, X_WI: np.ndarray, n_W: np.ndarray,
                     p_W: np.ndarray, p_act: np.ndarray, has_p_act: bool, C_W: np.ndarray, has_C: bool,
                     u_prev: np.ndarray, f_prev: float, n_last: np.ndarray, mat: np.ndarray, dt: float, probe: float,
                     f_turn: float, iterations: int):
    """``milling_period`` with the burr in W: n_W the undeflected burr centre, p_W where it is
    estimated to be, C_W the compliance in W; n_last, p_act (I) from the period before. Returns
    (F_W (N, the force on the burr in W), n_I, u, f, A, settled)."""
    n, p, C = np.empty(3), np.empty(3), np.zeros((3, 3))
    for i in range(3):  # R^T (x - o), R^T C R with R = X_WI[:3, :3], o = X_WI[:3, 3] (3x3: loops beat BLAS)
        n[i] = p[i] = 0.0
        for k in range(3):
            n[i] += X_WI[k, i] * (n_W[k] - X_WI[k, 3])
            p[i] += X_WI[k, i] * (p_W[k] - X_WI[k, 3])
    if has_C:
        for i in range(3):
            for j in range(3):
                acc = 0.0
                for k in range(3):
                    for m in range(3):
                        acc += X_WI[k, i] * C_W[k, m] * X_WI[m, j]
                C[i, j] = acc
    u, f, A, settled = milling_period(h, x0, y0, res, n, p, p_act, has_p_act, C, has_C, u_prev, f_prev, n - n_last,
                                      mat, dt, probe, f_turn, iterations)
    F = np.zeros(3)
    if A > 1e-12:
        d0, d1, d2 = -u[0] * f, -u[1] * f, (-u[2] + _axial_part(u, mat[3])) * f
        for i in range(3):
            F[i] = X_WI[i, 0] * d0 + X_WI[i, 1] * d1 + X_WI[i, 2] * d2
    return F, n, u, f, A, settled


@njit(cache=True)
def wrench_in_S(F_W: np.ndarray, X_WS: np.ndarray, p_WT: np.ndarray) -> np.ndarray:
    """Wrench (6,) in the sensor frame S (N, N m; torque about S's origin) of a pure force F_W (N, in
    W) applied at the point p_WT (m)."""
    f, r = np.zeros(3), np.zeros(3)
    for i in range(3):  # R^T F, R^T (p - o) with R = X_WS[:3, :3], o = X_WS[:3, 3]
        for k in range(3):
            f[i] += X_WS[k, i] * F_W[k]
            r[i] += X_WS[k, i] * (p_WT[k] - X_WS[k, 3])
    w = np.empty(6)
    w[0], w[1], w[2] = f[0], f[1], f[2]
    w[3] = r[1] * f[2] - r[2] * f[1]
    w[4] = r[2] * f[0] - r[0] * f[2]
    w[5] = r[0] * f[1] - r[1] * f[0]
    return w


@njit(cache=True)
def ft_reading(w: np.ndarray, bias: np.ndarray, z: np.ndarray, walk: float, noise_sd: np.ndarray, rng: np.ndarray,
               res: np.ndarray):
    """One F/T reading of the true wrench w (6,): plus the bias (its force part walked in place by
    ``walk`` times z[:3], N) and the noise noise_sd times z[3:9], clipped to +-rng and quantised to
    res. Returns (reading (6,), over range)."""
    for i in range(3):
        bias[i] += walk * z[i]
    out = np.empty(6)
    over = False
    for i in range(6):
        m = w[i] + bias[i] + noise_sd[i] * z[3 + i]
        if abs(m) > rng[i]:
            over = True
            m = rng[i] if m > 0 else -rng[i]
        out[i] = np.round(m / res[i]) * res[i]
    return out, over


@njit(cache=True)
def ft_reading_of_force(F_W: np.ndarray, X_WS: np.ndarray, p_WT: np.ndarray, bias: np.ndarray, z: np.ndarray,
                        walk: float, noise_sd: np.ndarray, rng: np.ndarray, res: np.ndarray):
    """``ft_reading`` of the wrench a pure force F_W at p_WT exerts on the sensor (one call)."""
    return ft_reading(wrench_in_S(F_W, X_WS, p_WT), bias, z, walk, noise_sd, rng, res)


@njit(cache=True)
def noisy_pose(X: np.ndarray, dp: np.ndarray, dw: np.ndarray) -> np.ndarray:
    """X (4x4) with its position moved by dp (m) and its rotation turned by the rotation vector dw
    (rad, applied on the left: R = Rot(dw) R_X)."""
    th = np.sqrt(dw[0] * dw[0] + dw[1] * dw[1] + dw[2] * dw[2])
    D = np.eye(3)
    if th >= 1e-15:
        k = dw / th
        K = np.zeros((3, 3))
        K[0, 1], K[0, 2], K[1, 0], K[1, 2], K[2, 0], K[2, 1] = -k[2], k[1], k[2], -k[0], -k[1], k[0]
        D = D + np.sin(th) * K + (1.0 - np.cos(th)) * (K @ K)
    out = np.eye(4)
    for i in range(3):
        for j in range(3):
            out[i, j] = D[i, 0] * X[0, j] + D[i, 1] * X[1, j] + D[i, 2] * X[2, j]
        out[i, 3] = X[i, 3] + dp[i]
    return out


@njit(cache=True)
def force_correction(p_I: np.ndarray, p_cmd_rows: np.ndarray, F_rows: np.ndarray, u_rows: np.ndarray, k: int, w: float,
                     R_WI: np.ndarray, t_WI: np.ndarray, C: np.ndarray, F_meas: np.ndarray, F_pred_f: np.ndarray,
                     corr_force: np.ndarray, corr_tracker: np.ndarray, a: float, slow: float, fresh_running: bool,
                     min_sq: float, b_fast: float, b_slow: float, scale_num: float, scale_den: float, slow_num: float,
                     slow_den: float, force_scale: float, force_scale_slow: float, mode: int, along_min: bool,
                     max_step: float, release_factor: float):
    """One cycle of the online force correction of compensation.online.Corrector.step (see there),
    compiled: the plan at (k, w) between rows k and k + 1 (rows: planned centres p_I in I, commands
    p_cmd_rows and forces F_rows in W, feed directions u_rows in W), the predicted force through the
    measurement's filter (gain a), the learnt measured-over-predicted ratios (least squares with
    forgetting, gains b_fast / b_slow, learnt only when ``fresh_running`` and the predicted force
    exceeds sqrt(min_sq)), and the correction of ``mode``: 0 none, 1 "scale" (the plan's force times
    the learnt ratio through the compliance C at the measured joints; along the feed the smaller
    ratio when ``along_min``), 2 "measured" (the deflection under the measured force across the feed,
    rate-limited to max_step per cycle, release_factor times faster while shrinking; only when
    ``fresh_running``). ``slow`` is the feed rate to the force exponent. Returns (F_pred_f, p_cmd,
    F_pred, corr_force, unload, corr, scale_num, scale_den, slow_num, slow_den, force_scale,
    force_scale_slow), vectors in W (m, N)."""
    c0 = 1.0 - w
    p_plan = np.empty(3)
    p_cmd = np.empty(3)
    F_pred = np.empty(3)
    Ff = np.empty(3)
    for i in range(3):
        p_plan[i] = c0 * p_I[k, i] + w * p_I[k + 1, i]
        p_cmd[i] = c0 * p_cmd_rows[k, i] + w * p_cmd_rows[k + 1, i]
        F_pred[i] = c0 * F_rows[k, i] + w * F_rows[k + 1, i]
        Ff[i] = F_pred_f[i] + a * (F_pred[i] - F_pred_f[i])  # delayed like the measurement
    p_plan_W = _mv(R_WI, p_plan)
    for i in range(3):
        p_plan_W[i] += t_WI[i]
    n2 = (Ff[0] * Ff[0] + Ff[1] * Ff[1] + Ff[2] * Ff[2]) * slow * slow
    if fresh_running and n2 > min_sq:
        m = (F_meas[0] * Ff[0] + F_meas[1] * Ff[1] + F_meas[2] * Ff[2]) * slow
        scale_num += b_fast * (m - scale_num)
        scale_den += b_fast * (n2 - scale_den)
        force_scale = min(max(scale_num / scale_den, 0.5), 2.0)
        slow_num += b_slow * (m - slow_num)
        slow_den += b_slow * (n2 - slow_den)
        force_scale_slow = min(max(slow_num / slow_den, 0.5), 2.0)
    comp = p_plan_W - p_cmd  # what the plan already compensated (C F_pred, or nothing), at full feed
    cf = corr_force.copy()
    if mode == 1:
        CF = _mv(C, F_pred)
        g = -(slow * force_scale)
        lead = np.empty(3)
        for i in range(3):
            lead[i] = g * CF[i]
        along = min(force_scale, force_scale_slow) if along_min else force_scale
        if along < force_scale:
            lu = (1.0 - along / force_scale) * (lead[0] * u_rows[k, 0] + lead[1] * u_rows[k, 1] + lead[2] * u_rows[k, 2])
            for i in range(3):
                lead[i] -= lu * u_rows[k, i]
        for i in range(3):
            cf[i] = slow * comp[i] + lead[i]
    elif mode == 2 and fresh_running:
        CF = _mv(C, F_meas)
        desired = np.empty(3)
        for i in range(3):
            desired[i] = comp[i] - CF[i]
        du = desired[0] * u_rows[k, 0] + desired[1] * u_rows[k, 1] + desired[2] * u_rows[k, 2]
        for i in range(3):
            desired[i] -= du * u_rows[k, i]
        d = desired - corr_force
        n = math.sqrt(d[0] * d[0] + d[1] * d[1] + d[2] * d[2])
        step = max_step
        if desired[0] ** 2 + desired[1] ** 2 + desired[2] ** 2 < corr_force[0] ** 2 + corr_force[1] ** 2 + corr_force[2] ** 2:
            step *= release_factor
        for i in range(3):
            cf[i] = desired[i] if n <= step else corr_force[i] + d[i] * (step / n)
    unload = np.zeros(3)
    if mode != 2:  # the plan's own compensation at the current feed (a measured force falls with the feed by itself)
        for i in range(3):
            unload[i] = (1.0 - slow) * comp[i]
    corr = cf + corr_tracker
    return (Ff, p_cmd, F_pred, cf, unload, corr, scale_num, scale_den, slow_num, slow_den, force_scale,
            force_scale_slow)


def warm_up() -> None:
    """Compile (or load from the cache) every kernel for the argument types the hot paths use, so
    that no cycle of a running stream pays for it: a first compile takes seconds, a cache load
    ~10 ms, either far beyond a 4 ms cycle. Call it before a stream starts."""
    n = 6
    q, M, X = np.zeros(n), np.tile(np.eye(4), (n, 1, 1)), np.eye(4)
    X_WS, X_WT, J = chain_fk_jacobian(q, M, X, X)
    joint_compliance(X_WT, J, np.ones(n), np.eye(3))
    e3 = np.array([0.0, 0.0, 1.0])
    H, g, lb, ub, _, _ = qp_pieces_kernel(q, X_WT, J, e3, e3, q, 1.0, 0.05, 1e-6, 1e-6, q - 1.0, q + 1.0, 0.0, np.ones(n), 0.004)
    box_qp_interior_kernel(H, g, lb, ub)
    ik_stream_step(q, M, X, X, e3, e3, q, 1.0, 0.05, 1e-6, 1e-6, q - 1.0, q + 1.0, 0.0, np.ones(n), 0.004)
    Z = np.zeros((2, 3))
    precompensate_rows(0, 2, q, M, X, X, Z, Z, True, np.ones(n), np.eye(3), e3, q, 1.0, 0.05, 1e-6, 1e-6, q - 1.0,
                       q + 1.0, 0.0, np.ones(n), 0.004, 1e-9, 1e-9, np.zeros((2, n)), np.zeros((2, 3)), np.zeros((2, 3)))
    min_sq_distance(np.zeros((2, 3)), e3, 0, 2)
    nearest_index(np.zeros(4), 0.0)
    ro = X.copy()
    ro.setflags(write=False)  # tracker poses arrive read-only (wire.TrackerPose.X)
    for A in (X, ro):
        relative_pose(A, A)
        point_in(X, A, X)
    blend_pose(X, X, 0.5)
    nearest_rotation_kernel(np.eye(3))
    ball_cut(np.zeros((4, 4)), 0.0, 0.0, 1e-4, 1e-4, 1e-4, 0.0, 2e-4, False)
    secular_direction(1e-5 * np.eye(3), np.array([1e-3, 0.0, 0.0]), -e3)
    mat = np.array([5e6, 3e-3, 0.6, 1.4, 1e3, 1.0, 2.25e-3, 5e-5])
    milling_period(np.zeros((4, 4)), 0.0, 0.0, 1e-4, e3, e3, e3, True, 1e-5 * np.eye(3), True, -e3, 1.0, e3, mat,
                   0.004, 1e-4, 1.0, 4)
    # the cell passes the burr's position as a column of its 4x4 pose (a strided view)
    milling_period_W(np.zeros((4, 4)), 0.0, 0.0, 1e-4, X, X[:3, 3], e3, e3, True, 1e-5 * np.eye(3), True, -e3, 1.0, e3,
                     mat, 0.004, 1e-4, 1.0, 4)
    ft_reading(np.zeros(6), np.zeros(6), np.zeros(9), 0.0, np.ones(6), np.ones(6), np.ones(6))
    ft_reading_of_force(e3, X, X[:3, 3], np.zeros(6), np.zeros(9), 0.0, np.ones(6), np.ones(6), np.ones(6))
    for p in (e3, X[:3, 3]):  # models.sensors.wrench_at_sensor: contiguous or a pose's column
        wrench_in_S(e3, X, p)
    noisy_pose(X, e3, e3)
    R3 = np.zeros((2, 3))
    for mode in (0, 1, 2):
        force_correction(R3, R3, R3, R3[:1], 0, 0.5, np.eye(3), e3, np.eye(3), e3, e3, e3, e3, 0.1, 1.0, True, 1.0, 0.1,
                         0.01, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, mode, True, 1e-5, 1.0)
