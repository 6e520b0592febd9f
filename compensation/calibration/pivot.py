"""Pivot calibration: sphere fit by Modified Least Squares, the algebraic method, streaming detection.

Frames: O tracker, M marker (pointer P or tool marker), Z the tip (pointer tip, or the burr centre
T for the tool). A pivot rotates the marker about the fixed tip, so the marker origins lie on a
sphere about the pivot point c (in O) whose radius is the tip distance.

Modified Least Squares (Umbach & Jones 2000): the centre minimises the summed squared distances to
the bisector planes of all sample pairs, (p_i - p_j) . c = (|p_i|^2 - |p_j|^2) / 2. Summed over all
pairs this is N times the sum over samples of ((p_i - mean p) . c - (s_i - mean s) / 2)^2 with
s_i = |p_i|^2, a 3x3 linear system built in O(N). The radius is the mean distance to the centre.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from ronaf.models.errors import CalibrationError
from ronaf.models.poses import check_poses, log_so3

MIN_SPREAD_DEG = 15.0
STATIC_DEG = 1.0


@dataclass(frozen=True)
class SphereFit:
    """centre (3,) and radius (m); ``rms_residual`` = RMS of |p - c| - r (m, RMS, not mean);
    ``centre_std_error`` (3,) the standard error of the centre (m), from the geometric Jacobian."""

    centre: np.ndarray
    radius: float
    rms_residual: float
    centre_std_error: np.ndarray
    n: int


def _check_points(p: np.ndarray, need: int = 4) -> np.ndarray:
    p = np.asarray(p, dtype=float)
    if p.ndim != 2 or p.shape[1] != 3:
        raise CalibrationError(f"points must be (N, 3), got {p.shape}")
    if len(p) < need:
        raise CalibrationError(f"a sphere needs at least {need} points, got {len(p)}")
    if not np.all(np.isfinite(p)):
        raise CalibrationError("points contain NaN or inf")
    return p


def _stats(p: np.ndarray, c: np.ndarray, r: float) -> SphereFit:
    d = p - c
    dist = np.linalg.norm(d, axis=1)
    res = dist - r
    n = len(p)
    J = np.hstack([-d / np.maximum(dist, 1e-15)[:, None], -np.ones((n, 1))])
    dof = max(n - 4, 1)
    sigma2 = float(res @ res) / dof
    try:
        cov = sigma2 * np.linalg.inv(J.T @ J)
        se = np.sqrt(np.maximum(np.diag(cov)[:3], 0.0))
    except np.linalg.LinAlgError:
        se = np.full(3, np.inf)
    return SphereFit(c, r, float(np.sqrt(np.mean(res**2))), se, n)


def sphere_fit_mls(points: np.ndarray) -> SphereFit:
    """Modified Least Squares sphere fit (closed form, O(N))."""
    p = _check_points(points)
    pc = p - p.mean(axis=0)
    s = np.einsum("ij,ij->i", p, p)
    A = pc.T @ pc
    b = 0.5 * pc.T @ (s - s.mean())
    ev = np.linalg.eigvalsh(A)
    if ev[0] <= 1e-12 * max(ev[-1], 1e-300) or ev[-1] <= 0:
        raise CalibrationError("the points are coplanar or collinear: a sphere is not determined (did the marker rotate?)")
    c = np.linalg.solve(A, b)
    r = float(np.mean(np.linalg.norm(p - c, axis=1)))
    return _stats(p, c, r)


def sphere_fit_refined(points: np.ndarray, start: SphereFit | None = None) -> SphereFit:
    """Geometric (orthogonal-distance) sphere fit started from the MLS solution."""
    p = _check_points(points)
    s0 = start or sphere_fit_mls(p)
    x0 = np.append(s0.centre, s0.radius)
    sol = least_squares(lambda x: np.linalg.norm(p - x[:3], axis=1) - x[3], x0, method="lm", xtol=1e-15, ftol=1e-15)
    return _stats(p, sol.x[:3], float(sol.x[3]))


# ----------------------------------------------------------------------------- pivot calibration
@dataclass(frozen=True)
class PivotResult:
    """tip_offset (3,) = ^M p_Z in the marker frame (m); pivot_point (3,) in O (m); rms_error (m,
    RMS over poses of |R_i tip + t_i - pivot|); n_poses used; n_outliers rejected;
    angular_spread_deg the rotation range about the second axis (see angular_spread_deg);
    quality 'good'|'fair'|'poor'."""

    tip_offset: np.ndarray
    pivot_point: np.ndarray
    rms_error: float
    method: str
    n_poses: int
    n_outliers: int
    angular_spread_deg: float
    radius: float
    centre_std_error: np.ndarray
    quality: str

    def to_json(self) -> dict:
        return {"tip_offset": self.tip_offset.tolist(), "pivot_point": self.pivot_point.tolist(),
                "rms_error": self.rms_error, "rms_error_note": "RMS (not mean) of the tip-position spread, m",
                "method": self.method, "n_poses": self.n_poses, "n_outliers": self.n_outliers,
                "angular_spread_deg": self.angular_spread_deg, "radius": self.radius,
                "centre_std_error": self.centre_std_error.tolist(), "quality": self.quality,
                "frames": {"tip_offset": "marker M", "pivot_point": "tracker O"}, "units": "m"}


def angular_spread_deg(R: np.ndarray) -> float:
    """How far the rotations R (N, 3, 3) spread about two axes (deg): the peak-to-peak range of the
    rotation vectors (relative to the mean rotation) along their second principal direction.
    Rotation about one axis only (e.g. twisting the tool about its shaft) leaves the tip offset
    along that axis undetermined, so a pivot needs spread about a second axis; that is what this
    measures (0 for static input or a single-axis twist)."""
    U, _, Vt = np.linalg.svd(R.mean(axis=0))  # chordal mean rotation
    M = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    w = log_so3(M.T @ R)
    wc = w - w.mean(axis=0)
    _, V = np.linalg.eigh(wc.T @ wc)  # ascending: V[:, 1] is the second principal direction
    proj = wc @ V[:, 1]
    return float(np.degrees(proj.max() - proj.min()))


def _require_spread(spread: float, min_spread: float) -> None:
    if spread < STATIC_DEG:
        raise CalibrationError(f"the marker barely rotated ({spread:.2f} deg): static input cannot give a tip offset; "
                               "pivot the tool about its tip")
    if spread < min_spread:
        raise CalibrationError(f"angular spread {spread:.1f} deg is too small: pivot about {min_spread - spread:.0f} deg "
                               f"more (at least {min_spread:g} deg in all)")


def _algebraic(R: np.ndarray, t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Least squares of R_i tip - c = -t_i through its 6x6 normal equations, which reduce to sums:
    A'A = [[N I, -sum R_i'], [-sum R_i, N I]], A'b = [-sum R_i' t_i, sum t_i]. Returns tip, c and
    the standard error of c (m)."""
    n = len(R)
    SR = R.sum(axis=0)
    N = np.zeros((6, 6))
    N[:3, :3] = N[3:, 3:] = n * np.eye(3)
    N[:3, 3:] = -SR.T
    N[3:, :3] = -SR
    rhs = np.concatenate([-(R * t[:, :, None]).sum(axis=(0, 1)), t.sum(axis=0)])
    try:
        Ninv = np.linalg.inv(N)
    except np.linalg.LinAlgError as e:
        raise CalibrationError("the poses do not determine the tip (rotations about a single axis only?)") from e
    x = Ninv @ rhs
    tip, c = x[:3], x[3:]
    res = R @ tip + t - c
    sigma2 = float(np.sum(res**2)) / max(3 * n - 6, 1)
    return tip, c, np.sqrt(np.maximum(np.diag(Ninv)[3:] * sigma2, 0.0))


def _mls(R: np.ndarray, t: np.ndarray, refined: bool) -> tuple[np.ndarray, np.ndarray, SphereFit]:
    fit = sphere_fit_mls(t)
    if refined:
        fit = sphere_fit_refined(t, fit)
    c = fit.centre
    # the paper maps the centre into one marker pose; averaging over every pose uses all the data
    tip = np.mean((np.transpose(R, (0, 2, 1)) @ (c - t)[:, :, None])[:, :, 0], axis=0)
    return tip, c, fit


def pivot_calibration(X_OM: np.ndarray, method: str = "mls-refined", robust: bool = True,
                      min_spread_deg: float = MIN_SPREAD_DEG, outlier_k: float = 5.0) -> PivotResult:
    """Tip offset ^M p_Z and pivot point in O from marker poses X_OM (N, 4, 4, metres).

    ``method``: 'mls' (the paper), 'mls-refined' (MLS then orthogonal-distance refinement) or
    'algebraic' ([R | -I] least squares). ``robust`` rejects poses whose tip lands farther than
    ``outlier_k`` robust standard deviations (1.4826 MAD, floored at 0.1 mm) from the pivot, and
    refits."""
    if method not in ("mls", "mls-refined", "algebraic"):
        raise CalibrationError(f"method must be mls, mls-refined or algebraic, got {method!r}")
    X = check_poses(X_OM, error=CalibrationError)
    if len(X) < 6:
        raise CalibrationError(f"{len(X)} poses are too few for a pivot calibration; record at least 6 (better 50+)")
    spread = angular_spread_deg(X[:, :3, :3])
    _require_spread(spread, min_spread_deg)
    keep = np.ones(len(X), bool)
    for _ in range(5):
        R, t = X[keep, :3, :3], X[keep, :3, 3]
        if method == "algebraic":
            tip, c, c_se = _algebraic(R, t)
        else:
            tip, c, fit = _mls(R, t, method == "mls-refined")
            c_se = fit.centre_std_error
        err_all = np.linalg.norm(X[:, :3, :3] @ tip + X[:, :3, 3] - c, axis=1)
        if not robust:
            break
        e = err_all[keep]
        sigma = max(1.4826 * np.median(np.abs(e - np.median(e))), 0.1e-3 / outlier_k)
        new_keep = err_all <= np.median(e) + outlier_k * sigma
        if new_keep.sum() < 6:
            break
        if np.array_equal(new_keep, keep):
            break
        keep = new_keep
    err = err_all[keep]
    rms = float(np.sqrt(np.mean(err**2)))
    quality = "good" if rms < 0.5e-3 and spread >= 25 else ("fair" if rms < 1.0e-3 else "poor")
    return PivotResult(tip, c, rms, method, int(keep.sum()), int((~keep).sum()), spread, float(np.linalg.norm(tip)),
                       c_se, quality)


# ----------------------------------------------------------------------------- streaming detection
@dataclass
class PivotDetector:
    """Sliding-window pivot detection on live poses, as in the paper.

    Each pose (``push``) refits the sphere over the last ``window`` marker origins. When the
    centres and radii of the last ``stable_fits`` fits stay within ``centre_tol`` / ``radius_tol``
    (m) and the window spans at least ``min_spread_deg``, the detector switches into fitting mode,
    collects ``collect`` more poses (about 1 s at 60 Hz) and returns the calibration. ``status``
    says what is missing (static input, too little spread, not stable yet)."""

    window: int = 40
    stable_fits: int = 15
    centre_tol: float = 1.0e-3
    radius_tol: float = 1.0e-3
    min_spread_deg: float = MIN_SPREAD_DEG
    collect: int = 60
    method: str = "mls-refined"
    _poses: deque = field(default_factory=deque, repr=False)
    _fits: deque = field(default_factory=deque, repr=False)
    _collected: list = field(default_factory=list, repr=False)
    status: str = "waiting for poses"

    def push(self, X_OM: np.ndarray) -> PivotResult | None:
        """Add one pose (4x4, m); returns the calibration once one is ready, else None."""
        X = check_poses(np.asarray(X_OM, float)[None], error=CalibrationError)[0]
        if self._collected:
            self._collected.append(X)
            if len(self._collected) >= self.collect:
                res = pivot_calibration(np.array(self._collected), self.method)
                self._collected = []
                self._fits.clear()
                self.status = "calibrated"
                return res
            self.status = f"fitting mode: {len(self._collected)}/{self.collect} poses"
            return None
        self._poses.append(X)
        if len(self._poses) > self.window:
            self._poses.popleft()
        if len(self._poses) < self.window:
            self.status = f"collecting: {len(self._poses)}/{self.window} poses"
            return None
        P = np.array(self._poses)
        spread = angular_spread_deg(P[:, :3, :3])
        if spread < STATIC_DEG:
            self.status = f"static ({spread:.2f} deg): pivot the tool about its tip"
            self._fits.clear()
            return None
        if spread < self.min_spread_deg:
            self.status = f"spread {spread:.1f} deg: pivot about {self.min_spread_deg - spread:.0f} deg more"
            self._fits.clear()
            return None
        try:
            f = sphere_fit_mls(P[:, :3, 3])
        except CalibrationError as e:
            self.status = str(e)
            return None
        self._fits.append((f.centre, f.radius))
        if len(self._fits) > self.stable_fits:
            self._fits.popleft()
        if len(self._fits) == self.stable_fits:
            cs = np.array([c for c, _ in self._fits])
            rs = np.array([r for _, r in self._fits])
            if np.linalg.norm(cs.max(0) - cs.min(0)) < self.centre_tol and rs.max() - rs.min() < self.radius_tol:
                self._collected = list(self._poses)[-self.window // 2:]
                self.status = "pivot detected: fitting mode"
                return None
        self.status = "pivoting: waiting for centre and radius to settle"
        return None


# ----------------------------------------------------------------------------- tool calibration
def tool_orientation(p_OM_start: np.ndarray, p_OM_x: np.ndarray, p_OM_y: np.ndarray, R_OM: np.ndarray) -> np.ndarray:
    """R_MT from two small robot translations along tool x and tool y (the paper): the marker
    origin moves along x_T and y_T; in the marker frame these span the tool frame. Positions in O
    (m); R_OM the marker orientation (unchanged by pure translations)."""
    dx = np.asarray(p_OM_x, float) - p_OM_start
    dy = np.asarray(p_OM_y, float) - p_OM_start
    if np.linalg.norm(dx) < 1e-4 or np.linalg.norm(dy) < 1e-4:
        raise CalibrationError("the tool-x and tool-y motions must each move the marker by at least 0.1 mm")
    x = R_OM.T @ dx
    x /= np.linalg.norm(x)
    y = R_OM.T @ dy
    y -= (y @ x) * x
    if np.linalg.norm(y) < 0.1 * np.linalg.norm(R_OM.T @ dy):
        raise CalibrationError("the tool-x and tool-y motions are (nearly) parallel")
    y /= np.linalg.norm(y)
    return np.column_stack([x, y, np.cross(x, y)])
