"""Rigid registration: paired points (Arun/Horn/Kabsch), FRE and expected TRE, robot-tracker and
patient registration, and the DRB monitor.

Error measures (Fitzpatrick, West & Maurer 1998): FRE is the RMS distance of the registered
fiducials; with isotropic fiducial localisation error FLE (RMS), E[FRE^2] = (1 - 2/N) FLE^2 and the
expected TRE at a target r is
    E[TRE^2(r)] = FLE^2 / N * (1 + 1/3 * sum_k d_k^2 / f_k^2),
d_k the distance of r from the k-th principal axis of the fiducial set, f_k the RMS distance of the
fiducials from that axis.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ronaf.models.errors import CalibrationError
from ronaf.models.poses import make_pose, rotvec_to_R


@dataclass(frozen=True)
class Registration:
    """X_AB (4x4) maps points in B to A; fre (m, RMS); n fiducials; residuals (N,) m."""

    X_AB: np.ndarray
    fre: float
    n: int
    residuals: np.ndarray

    def expected_tre(self, target_B: np.ndarray, fle: float, fiducials_B: np.ndarray) -> float:
        return expected_tre(fiducials_B, target_B, fle)


def _check_pairs(P_A: np.ndarray, P_B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    A, B = np.asarray(P_A, float), np.asarray(P_B, float)
    if A.shape != B.shape or A.ndim != 2 or A.shape[1] != 3:
        raise CalibrationError(f"paired points must be two (N, 3) arrays of the same size, got {A.shape} and {B.shape}")
    if len(A) < 3:
        raise CalibrationError(f"a rigid registration needs at least 3 point pairs, got {len(A)}")
    if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
        raise CalibrationError("points contain NaN or inf")
    for name, P in (("first", A), ("second", B)):
        sv = np.linalg.svd(P - P.mean(0), compute_uv=False)
        if sv[1] < 1e-6 * max(sv[0], 1e-12) or sv[1] < 1e-5:
            raise CalibrationError(f"the {name} point set is (nearly) collinear: the rotation about that line is not determined")
    return A, B


def paired_point(P_A: np.ndarray, P_B: np.ndarray) -> Registration:
    """Least-squares rigid X_AB with P_A ~ X_AB P_B (Kabsch/Arun with the reflection fix)."""
    A, B = _check_pairs(P_A, P_B)
    ca, cb = A.mean(0), B.mean(0)
    H = (B - cb).T @ (A - ca)
    U, _, Vt = np.linalg.svd(H)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    t = ca - R @ cb
    res = np.linalg.norm(B @ R.T + t - A, axis=1)
    return Registration(make_pose(R, t), float(np.sqrt(np.mean(res**2))), len(A), res)


def expected_fre(fle: float, n: int) -> float:
    """Expected FRE (RMS, m) for n fiducials with FLE (RMS, m)."""
    return float(fle * np.sqrt(max(1.0 - 2.0 / n, 0.0)))


def expected_tre(fiducials: np.ndarray, target: np.ndarray, fle: float) -> float:
    """Expected TRE (RMS, m) at ``target`` for the fiducial set (same frame) with FLE (RMS, m)."""
    F = np.asarray(fiducials, float)
    n = len(F)
    c = F.mean(0)
    Fc = F - c
    _, _, Vt = np.linalg.svd(Fc, full_matrices=False)
    r = np.asarray(target, float) - c
    s = 0.0
    for k in range(3):
        ax = Vt[k]
        d2 = r @ r - (r @ ax) ** 2  # squared distance of the target from axis k
        f2 = np.mean(np.einsum("ij,ij->i", Fc, Fc) - (Fc @ ax) ** 2)
        s += d2 / max(f2, 1e-30)
    return float(fle * np.sqrt((1.0 + s / 3.0) / n))


@dataclass(frozen=True)
class GoNoGo:
    go: bool
    fre: float
    tre: float
    reason: str


def assess(reg: Registration, fiducials_B: np.ndarray, target_B: np.ndarray, fle: float,
           max_fre: float = 1.0e-3, max_tre: float = 0.5e-3) -> GoNoGo:
    """Go when the FRE and the expected TRE at the target are within their thresholds (m)."""
    tre = expected_tre(fiducials_B, target_B, fle)
    if reg.fre > max_fre:
        return GoNoGo(False, reg.fre, tre, f"FRE {reg.fre * 1e3:.2f} mm exceeds {max_fre * 1e3:.2f} mm: re-collect the points")
    if tre > max_tre:
        return GoNoGo(False, reg.fre, tre, f"expected TRE {tre * 1e3:.2f} mm at the target exceeds {max_tre * 1e3:.2f} mm: "
                                           "spread the fiducials around the target")
    return GoNoGo(True, reg.fre, tre, "ok")


def robot_tracker(p_W: np.ndarray, p_O: np.ndarray) -> Registration:
    """X_WO from burr-centre positions by robot FK (p_W) and by the tracker (p_O = X_OM tip_M)."""
    return paired_point(p_W, p_O)


def frame_from_points(origin: np.ndarray, on_x: np.ndarray, in_xy: np.ndarray) -> np.ndarray:
    """A frame from three pointed points (any common frame A): origin at ``origin``, +x toward
    ``on_x``, y in the plane of the three points on the side of ``in_xy``, z = x cross y. For the
    implant frame I (z out of the bone) point at the bed's origin on the bone surface, then at a
    point along the implant's +x axis, then at one on its +y side: seen from outside the skull the
    three run counterclockwise. Returns X_AI."""
    o, a, b = (np.asarray(v, float) for v in (origin, on_x, in_xy))
    x = a - o
    if np.linalg.norm(x) < 1e-3:
        raise CalibrationError("the x point must be at least 1 mm from the origin point")
    x /= np.linalg.norm(x)
    y = (b - o) - ((b - o) @ x) * x
    if np.linalg.norm(y) < 1e-3:
        raise CalibrationError("the three points are (nearly) collinear: the frame's plane is not determined")
    y /= np.linalg.norm(y)
    return make_pose(np.column_stack([x, y, np.cross(x, y)]), o)


def hand_eye(X_WF: np.ndarray, X_OM: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """Hand-eye calibration AX = YB from N robot poses: flange poses X_WF (N, 4, 4) by FK and the
    tracker's marker poses X_OM (N, 4, 4) with X_WF X_FM = X_WO X_OM. Returns (X_FM, X_WO, RMS
    position residual in m). Rotations from the null space of the Kronecker system, projected onto
    SO(3); translations by linear least squares. Needs rotations about at least two axes."""
    A, B = np.asarray(X_WF, float), np.asarray(X_OM, float)
    if A.shape != B.shape or A.ndim != 3 or A.shape[1:] != (4, 4) or len(A) < 3:
        raise CalibrationError(f"hand-eye needs >= 3 pairs of 4x4 poses, got {A.shape} and {B.shape}")
    I3 = np.eye(3)
    M = np.vstack([np.hstack([np.kron(I3, a[:3, :3]), -np.kron(b[:3, :3].T, I3)]) for a, b in zip(A, B)])
    _, sv, Vt = np.linalg.svd(M)
    if sv[-2] < 1e-6 * sv[0]:
        raise CalibrationError("the robot poses rotate about one axis only: hand-eye is not determined")

    def so3(v: np.ndarray) -> np.ndarray:
        R = v.reshape(3, 3, order="F")
        R = R * np.sign(np.linalg.det(R)) / abs(np.linalg.det(R)) ** (1 / 3)
        U, _, Wt = np.linalg.svd(R)
        return U @ np.diag([1, 1, np.linalg.det(U @ Wt)]) @ Wt

    R_X, R_Y = so3(Vt[-1, :9]), so3(Vt[-1, 9:])
    L = np.vstack([np.hstack([a[:3, :3], -I3]) for a in A])
    rhs = np.concatenate([R_Y @ b[:3, 3] - a[:3, 3] for a, b in zip(A, B)])
    x, *_ = np.linalg.lstsq(L, rhs, rcond=None)
    res = (L @ x - rhs).reshape(-1, 3)
    return make_pose(R_X, x[:3]), make_pose(R_Y, x[3:]), float(np.sqrt(np.mean(np.sum(res**2, 1))))


# ---------------------------------------------------------------- landmarks and touched surface, fused
P95_SAMPLES = 20000  # normal draws behind a 95 % bound (a fixed seed: the same bound every time)


@dataclass(frozen=True)
class FusedRegistration:
    """X_AB fitted to paired landmarks and to points touched on a plane of B, each weighted by its
    uncertainty. ``cov`` (6x6) is the covariance of the fit's small error (rotation vector in A, rad;
    translation in A, m), (J^T J)^-1 of the whitened residuals; ``landmark_residuals`` (N,) m, the
    distance of each registered landmark from its measurement; ``surface_residuals`` (M,) m, signed,
    how far each touched point lies off the plane once registered (+: above it)."""

    X_AB: np.ndarray
    cov: np.ndarray
    landmark_residuals: np.ndarray
    surface_residuals: np.ndarray

    def point_cov(self, p_B: np.ndarray) -> np.ndarray:
        """Covariance (3x3, m^2, frame B) of where the registration puts the point p_B (m, B)."""
        R = self.X_AB[:3, :3]
        q = R @ np.asarray(p_B, float)
        G = np.hstack([-_skew(q), np.eye(3)])  # d(R p + t) = w x (R p) + v
        return R.T @ G @ self.cov @ G.T @ R

    def tre_rms(self, p_B: np.ndarray) -> float:
        """The predicted target registration error (RMS, m) at p_B."""
        return float(np.sqrt(max(np.trace(self.point_cov(p_B)), 0.0)))

    def tre95(self, p_B: np.ndarray) -> float:
        """The distance (m) the registration's error at p_B stays within with 95 % probability (a
        3-D normal of ``point_cov``; its 95th percentile from a fixed set of draws)."""
        w, V = np.linalg.eigh(self.point_cov(p_B))
        z = np.random.default_rng(0).standard_normal((P95_SAMPLES, 3))
        return float(np.quantile(np.linalg.norm(z * np.sqrt(np.maximum(w, 0.0)), axis=1), 0.95))

    def depth_sd(self, p_B: np.ndarray, normal_B: np.ndarray = np.array([0.0, 0.0, 1.0])) -> float:
        """The predicted standard deviation (m) of the error at p_B along ``normal_B`` (the depth)."""
        n = np.asarray(normal_B, float) / np.linalg.norm(normal_B)
        return float(np.sqrt(max(n @ self.point_cov(p_B) @ n, 0.0)))


def _skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def fuse_registration(landmarks_A: np.ndarray, landmarks_B: np.ndarray, sigma_landmark: float,
                      touched_A: np.ndarray | None = None, sigma_touch: float = 0.0,
                      normal_B: np.ndarray = np.array([0.0, 0.0, 1.0]), level_B: float = 0.0,
                      iterations: int = 8) -> FusedRegistration:
    """X_AB from paired landmarks (landmarks_A ~ X_AB landmarks_B, each measured with an isotropic
    error of standard deviation ``sigma_landmark`` per axis, m) and points touched on the plane of B
    {x: normal_B . x = level_B} (touched_A (M, 3), m, in A; ``sigma_touch`` m their error along the
    normal). A touched point constrains only the distance from the plane: depth and tilt come from
    the touches, the position in the plane and the rotation about its normal from the landmarks.
    Gauss-Newton from the landmarks' paired-point fit. With no touches: the paired-point fit and
    its covariance."""
    L_A, L_B = _check_pairs(landmarks_A, landmarks_B)
    if not (np.isfinite(sigma_landmark) and sigma_landmark > 0.0):
        raise CalibrationError(f"the landmarks' error must be a positive length, got {sigma_landmark!r}")
    T_A = np.zeros((0, 3)) if touched_A is None else np.asarray(touched_A, float).reshape(-1, 3)
    if len(T_A) and not (np.isfinite(sigma_touch) and sigma_touch > 0.0):
        raise CalibrationError(f"the touched points' error must be a positive length, got {sigma_touch!r}")
    if not np.all(np.isfinite(T_A)):
        raise CalibrationError("touched points contain NaN or inf")
    n = np.asarray(normal_B, float)
    if not (n.shape == (3,) and np.linalg.norm(n) > 0.0):
        raise CalibrationError(f"the surface normal must be a non-zero 3-vector, got {normal_B!r}")
    n = n / np.linalg.norm(n)
    X = paired_point(L_A, L_B).X_AB.copy()

    def residuals(X_AB: np.ndarray) -> np.ndarray:
        R, t = X_AB[:3, :3], X_AB[:3, 3]
        r_l = ((L_B @ R.T + t) - L_A).ravel() / sigma_landmark
        r_t = ((T_A - t) @ R @ n - level_B) / sigma_touch if len(T_A) else np.zeros(0)
        return np.concatenate([r_l, r_t])

    def moved(X_AB: np.ndarray, xi: np.ndarray) -> np.ndarray:
        return make_pose(rotvec_to_R(xi[:3]) @ X_AB[:3, :3], X_AB[:3, 3] + xi[3:])

    def jacobian(X_AB: np.ndarray) -> np.ndarray:
        h = np.array([1e-6] * 3 + [1e-7] * 3)
        cols = [(residuals(moved(X_AB, h[i] * e)) - residuals(moved(X_AB, -h[i] * e))) / (2 * h[i])
                for i, e in enumerate(np.eye(6))]
        return np.column_stack(cols)

    for _ in range(iterations):
        J, r = jacobian(X), residuals(X)
        step = np.linalg.lstsq(J, -r, rcond=None)[0]
        X = moved(X, step)
        if np.abs(step).max() < 1e-12:
            break
    J = jacobian(X)
    cov = np.linalg.inv(J.T @ J)
    R, t = X[:3, :3], X[:3, 3]
    res_l = np.linalg.norm(L_B @ R.T + t - L_A, axis=1)
    res_t = (T_A - t) @ R @ n - level_B if len(T_A) else np.zeros(0)
    return FusedRegistration(X, cov, res_l, res_t)
