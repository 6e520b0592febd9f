"""Rigid-transform helpers (pure numpy): 4x4 poses X_AB, elementary rotations, validation."""

from __future__ import annotations

import numpy as np

from ronaf.models.errors import RonafValueError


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
