"""The serial chain's forward kinematics and Jacobian, compiled (numba): the per-cycle kinematics.

Through Pinocchio's Python bindings one FK-plus-Jacobian costs 15-20 us, nearly all of it binding
and array-conversion overhead around ~3 us of C++. A serial chain of revolute joints about their own
z axes (the RX90, and any URDF built from a DH table) needs only 4x4 products per joint, which
compiled here costs about 1 us per call. Pinocchio stays the model of record: the chain's constant
placements are read from the Pinocchio model (``Robot``), and the tests hold both to 1e-12.
"""

from __future__ import annotations

import numpy as np

from ronaf.models.jit import njit, warms_up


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



@warms_up
def _warm_up() -> None:
    n = 6
    q, M, X = np.zeros(n), np.tile(np.eye(4), (n, 1, 1)), np.eye(4)
    chain_fk_jacobian(q, M, X, X)
