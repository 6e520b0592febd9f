"""Pivot calibration on the simulated tracker, with known truth."""

import itertools

import numpy as np
import pytest

from ronaf.compensation.calibration.pivot import (
    PivotDetector,
    pivot_calibration,
    sphere_fit_mls,
    sphere_fit_refined,
    tool_orientation,
)
from ronaf.compensation.sim.experiments import pivot_motion
from ronaf.compensation.sim.tracker import SimTracker, TrackerConfig
from ronaf.models.errors import CalibrationError
from ronaf.models.robot import make_pose, rot_x, rot_z


def brute_force_mls(p):
    """The MLS objective written out over all pairs of bisector planes, minimised by lstsq."""
    rows, rhs = [], []
    for i, j in itertools.combinations(range(len(p)), 2):
        rows.append(p[i] - p[j])
        rhs.append(0.5 * (p[i] @ p[i] - p[j] @ p[j]))
    c, *_ = np.linalg.lstsq(np.array(rows), np.array(rhs), rcond=None)
    return c


def test_mls_equals_pairwise_bisectors():
    rng = np.random.default_rng(0)
    for n in (5, 8, 13):
        d = rng.normal(size=(n, 3))
        p = np.array([0.1, -0.2, 0.3]) + 0.15 * d / np.linalg.norm(d, axis=1, keepdims=True) + rng.normal(0, 1e-3, (n, 3))
        np.testing.assert_allclose(sphere_fit_mls(p).centre, brute_force_mls(p), atol=1e-12)


def test_sphere_fit_recovers_sphere_and_reports_rms():
    rng = np.random.default_rng(1)
    c, r = np.array([0.2, 0.1, -0.9]), 0.12
    d = rng.normal(size=(500, 3))
    d[:, 2] = np.abs(d[:, 2])  # a cap, as in a pivot
    p = c + r * d / np.linalg.norm(d, axis=1, keepdims=True)
    noisy = p + rng.normal(0, 0.05e-3 / np.sqrt(3), p.shape)
    for fit in (sphere_fit_mls(noisy), sphere_fit_refined(noisy)):
        assert np.linalg.norm(fit.centre - c) < 0.05e-3
        assert abs(fit.radius - r) < 0.05e-3
        # the residual of a sphere fit to noise of 0.05 mm RMS (3-D) is its radial part: 0.05/sqrt(3)
        assert abs(fit.rms_residual - 0.05e-3 / np.sqrt(3)) < 0.2 * 0.05e-3 / np.sqrt(3)
        assert np.all(fit.centre_std_error < 0.05e-3)


def simulated(rad, noise, n=100, cone=30.0, seed=0):
    rng = np.random.default_rng(seed)
    tip = np.array([0.0, 0.0, -rad])
    piv = np.array([0.05, 0.1, -1.1])
    X = pivot_motion(tip, piv, n, cone, rng)
    tr = SimTracker(TrackerConfig(noise_rms=noise, rot_noise_rms=noise / 0.05), rng)
    return tip, piv, np.array([tr.measure(x) for x in X])


@pytest.mark.parametrize("method", ["mls", "mls-refined", "algebraic"])
def test_tip_offset_error_against_noise_and_radius(method):
    """At 0.05 mm noise the tip is found well under 0.3 mm; a longer pointer is worse (the paper:
    0.25 mm std at 88 mm, 0.33 mm at 210 mm)."""
    err = {}
    for rad in (0.088, 0.21):
        e = []
        for s in range(20):
            tip, piv, X = simulated(rad, 0.05e-3, seed=s)
            res = pivot_calibration(X, method)
            e.append(np.linalg.norm(res.tip_offset - tip))
            assert np.linalg.norm(res.pivot_point - piv) < 0.3e-3
        err[rad] = np.mean(e)
    assert err[0.088] < 0.3e-3 and err[0.21] < 0.3e-3
    assert err[0.21] > err[0.088]


def test_algebraic_and_mls_agree():
    tip, piv, X = simulated(0.15, 0.05e-3, n=200)
    a, m = pivot_calibration(X, "algebraic"), pivot_calibration(X, "mls-refined")
    assert np.linalg.norm(a.tip_offset - m.tip_offset) < 0.2e-3


def test_outliers_rejected_and_counted():
    tip, piv, X = simulated(0.12, 0.05e-3, n=100)
    bad = X.copy()
    bad[::10, :3, 3] += np.array([3e-3, -2e-3, 4e-3])  # 10 poses with a 5 mm glitch
    plain = pivot_calibration(bad, "algebraic", robust=False)
    robust = pivot_calibration(bad, "algebraic", robust=True)
    assert robust.n_outliers == 10 and robust.n_poses == 90
    assert np.linalg.norm(robust.tip_offset - tip) < 0.1e-3 < np.linalg.norm(plain.tip_offset - tip)


def test_static_and_small_spread_are_refused():
    X = np.repeat(make_pose(np.eye(3), np.array([0.0, 0.0, -1.0]))[None], 50, axis=0)
    X[:, :3, 3] += np.random.default_rng(0).normal(0, 2e-5, (50, 3))
    with pytest.raises(CalibrationError, match="static"):
        pivot_calibration(X)
    tip, piv, X = simulated(0.12, 0.05e-3, cone=4.0)
    with pytest.raises(CalibrationError, match="more"):
        pivot_calibration(X)


def test_streaming_detector_finds_the_pivot():
    det = PivotDetector()
    X0 = make_pose(np.eye(3), np.array([0.0, 0.0, -1.0]))
    for _ in range(60):  # the user holds still first
        assert det.push(X0) is None
    assert "static" in det.status
    tip, piv, X = simulated(0.1, 0.05e-3, n=400, cone=35.0)
    res = None
    for x in X:
        res = det.push(x)
        if res is not None:
            break
    assert res is not None, det.status
    assert np.linalg.norm(res.tip_offset - tip) < 0.3e-3


def test_tool_orientation_from_two_motions():
    R_OM = rot_z(0.3) @ rot_x(-0.7)
    R_MT_true = rot_x(0.2) @ rot_z(1.1)
    p0 = np.array([0.1, 0.2, -1.0])
    step = 5e-3
    px = p0 + R_OM @ R_MT_true[:, 0] * step
    py = p0 + R_OM @ R_MT_true[:, 1] * step
    np.testing.assert_allclose(tool_orientation(p0, px, py, R_OM), R_MT_true, atol=1e-12)
    with pytest.raises(CalibrationError, match="parallel"):
        tool_orientation(p0, px, p0 + (px - p0) * 2, R_OM)
