"""Rigid-transform helpers (pure numpy): 4x4 poses X_AB, elementary rotations, validation."""

from __future__ import annotations

import math

import numpy as np

from ronaf.models.errors import RonafValueError
from ronaf.models.jit import njit, warms_up


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=float)


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=float)


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=float)


def make_pose(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a rotation matrix and a translation (m)."""
    X = np.eye(4)
    X[:3, :3] = R
    X[:3, 3] = p
    return X


def check_pose(X: np.ndarray, name: str = "pose", tol: float = 1e-6) -> np.ndarray:
    """Validate a 4x4 rigid transform; return it as a float array or raise RonafValueError."""
    X = np.asarray(X, dtype=float)
    if X.shape != (4, 4):
        raise RonafValueError(f"{name}: expected a 4x4 transform, got shape {X.shape}")
    if not np.all(np.isfinite(X)):
        raise RonafValueError(f"{name}: contains NaN or inf")
    R = X[:3, :3]
    if np.abs(R.T @ R - np.eye(3)).max() > tol or abs(np.linalg.det(R) - 1.0) > tol:
        raise RonafValueError(f"{name}: rotation part is not orthonormal with det +1")
    if np.abs(X[3] - [0, 0, 0, 1]).max() > tol:
        raise RonafValueError(f"{name}: last row must be [0 0 0 1], got {X[3]}")
    return X


def invert_pose(X: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (X_AB -> X_BA)."""
    R, p = X[:3, :3], X[:3, 3]
    return make_pose(R.T, -R.T @ p)


def check_poses(X: np.ndarray, name: str = "poses", tol: float = 1e-3, error: type[Exception] = RonafValueError) -> np.ndarray:
    """Validate a stack of 4x4 rigid transforms (N, 4, 4): finite, rotations orthonormal within
    ``tol`` (a tracker's poses carry rounding); return it as a float array or raise ``error``."""
    X = np.asarray(X, dtype=float)
    if X.ndim != 3 or X.shape[1:] != (4, 4):
        raise error(f"{name} must be (N, 4, 4), got {X.shape}")
    if not np.all(np.isfinite(X)):
        raise error(f"{name} contain NaN or inf")
    R = X[:, :3, :3]
    err = np.abs(np.transpose(R, (0, 2, 1)) @ R - np.eye(3)).max(axis=(1, 2))
    if np.any(err > tol):
        raise error(f"{int(np.sum(err > tol))} {name} have a rotation that is not orthonormal")
    return X


def rotvec_to_R(w: np.ndarray) -> np.ndarray:
    """The rotation (3, 3) of a rotation vector w (3,; rad about its direction), Rodrigues."""
    th = float(np.linalg.norm(w))
    if th < 1e-15:
        return np.eye(3)
    k = w / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K


def log_so3(R: np.ndarray) -> np.ndarray:
    """Rotation vectors (N, 3) of rotation matrices (N, 3, 3), for angles below pi."""
    cos = np.clip((np.trace(R, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
    ang = np.arccos(cos)
    v = np.stack([R[:, 2, 1] - R[:, 1, 2], R[:, 0, 2] - R[:, 2, 0], R[:, 1, 0] - R[:, 0, 1]], axis=1)
    s = np.sin(ang)
    k = np.where(s > 1e-9, ang / np.maximum(2.0 * s, 1e-300), 0.5)  # small angles: v / 2
    return v * k[:, None]


def rotation_angle(R: np.ndarray) -> float:
    """The angle (rad, 0..pi) of a rotation matrix R (3, 3)."""
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def quat_from_R(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix (its 3x3 part is read; ``quat_of``)."""
    return quat_of(np.ascontiguousarray(np.asarray(R, float)[:3, :3]))


def nearest_rotation(M: np.ndarray) -> np.ndarray:
    """The rotation nearest a 3x3 matrix close to one (a blend of nearby rotations), by the
    Newton iteration of the polar decomposition R <- (R + R^-T) / 2, to convergence: quadratic, so
    the blend of a DRB average with a new frame (1e-7 off) takes two steps; it is what an SVD
    would give, at a fraction of the cost."""
    return nearest_rotation_kernel(np.asarray(M, dtype=float))  # compiled: it runs on every tracker frame


# ---------------------------------------------------------------- compiled (per-cycle) pose helpers
@njit(cache=True)
def inv3(R: np.ndarray) -> np.ndarray:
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
        Ri = inv3(R)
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
def quat_of(M: np.ndarray) -> np.ndarray:
    """Unit quaternion (w, x, y, z) of a rotation matrix M (3x3), from its largest component."""
    t = M[0, 0] + M[1, 1] + M[2, 2]
    q = np.zeros(4)
    if t > 0:
        s = 2.0 * math.sqrt(t + 1.0)
        q[0], q[1], q[2], q[3] = 0.25 * s, (M[2, 1] - M[1, 2]) / s, (M[0, 2] - M[2, 0]) / s, (M[1, 0] - M[0, 1]) / s
    else:
        i = 0 if M[0, 0] >= M[1, 1] and M[0, 0] >= M[2, 2] else (1 if M[1, 1] >= M[2, 2] else 2)  # the first largest
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * math.sqrt(max(1.0 + M[i, i] - M[j, j] - M[k, k], 1e-300))
        q[0] = (M[k, j] - M[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (M[j, i] + M[i, j]) / s
        q[1 + k] = (M[k, i] + M[i, k]) / s
    return q / math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])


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
def mv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """A @ x for a 3x3 A (loops: numba's @ goes through BLAS, ~1 us for a 3-vector)."""
    out = np.zeros(3)
    for i in range(3):
        out[i] = A[i, 0] * x[0] + A[i, 1] * x[1] + A[i, 2] * x[2]
    return out


@njit(cache=True)
def mtv(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """A.T @ x for a 3x3 A."""
    out = np.zeros(3)
    for i in range(3):
        out[i] = A[0, i] * x[0] + A[1, i] * x[1] + A[2, i] * x[2]
    return out



@warms_up
def _warm_up() -> None:
    X = np.eye(4)
    ro = X.copy()
    ro.setflags(write=False)  # tracker poses arrive read-only (wire.TrackerPose.X)
    for A in (X, ro):
        relative_pose(A, A)
        point_in(X, A, X)
    blend_pose(X, X, 0.5)
    quat_of(np.eye(3))
    nearest_rotation_kernel(np.eye(3))
    e3 = np.array([0.0, 0.0, 1.0])
    mv(np.eye(3), e3)
    mtv(np.eye(3), e3)
