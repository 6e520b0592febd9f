import numpy as np
import pytest

from ronaf.compensation.calibration.registration import assess, expected_fre, expected_tre, frame_from_points, paired_point
from ronaf.models.errors import CalibrationError
from ronaf.models.robot import make_pose, rot_x, rot_y, rot_z


def test_recovers_known_transform_and_fre_statistics():
    rng = np.random.default_rng(0)
    X = make_pose(rot_z(0.4) @ rot_y(-0.2) @ rot_x(1.1), np.array([0.5, -0.2, 0.3]))
    fle = 0.35e-3
    fre2 = []
    for _ in range(400):
        B = rng.uniform(-0.03, 0.03, (6, 3))
        A = B @ X[:3, :3].T + X[:3, 3]
        reg = paired_point(A + rng.normal(0, fle / np.sqrt(3), A.shape), B)
        fre2.append(reg.fre**2)
    np.testing.assert_allclose(paired_point(A, B).X_AB, X, atol=1e-12)
    # E[FRE^2] = (1 - 2/N) FLE^2 for N = 6 (400 trials: a few percent)
    assert abs(np.sqrt(np.mean(fre2)) - expected_fre(fle, 6)) < 0.05 * expected_fre(fle, 6)


def test_reflection_never_returned():
    rng = np.random.default_rng(1)
    B = rng.uniform(-1, 1, (5, 3))
    A = B * np.array([1, 1, -1])  # a mirror image
    reg = paired_point(A, B)
    assert np.linalg.det(reg.X_AB[:3, :3]) > 0.999


def test_expected_tre_matches_monte_carlo():
    rng = np.random.default_rng(2)
    fle = 0.3e-3
    F = np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.04, 0], [0.03, 0.03, 0.01], [-0.02, 0.01, 0.02]], float)
    target = np.array([0.08, -0.03, 0.0])
    errs = []
    for _ in range(3000):
        reg = paired_point(F + rng.normal(0, fle / np.sqrt(3), F.shape), F)
        errs.append(np.linalg.norm(reg.X_AB[:3, :3] @ target + reg.X_AB[:3, 3] - target))
    mc = np.sqrt(np.mean(np.square(errs)))
    assert abs(mc - expected_tre(F, target, fle)) < 0.08 * mc


def test_degenerate_inputs_refused():
    line = np.column_stack([np.linspace(0, 0.1, 5), np.zeros(5), np.zeros(5)])
    with pytest.raises(CalibrationError, match="collinear"):
        paired_point(line, line)
    with pytest.raises(CalibrationError, match="at least 3"):
        paired_point(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(CalibrationError, match="collinear"):
        frame_from_points(np.zeros(3), np.array([0.01, 0, 0]), np.array([0.02, 0, 0]))


def test_frame_from_points_and_go_no_go():
    X = frame_from_points(np.array([0.5, 0, 0.2]), np.array([0.52, 0, 0.2]), np.array([0.5, 0.01, 0.2]))
    np.testing.assert_allclose(X[:3, :3], np.eye(3), atol=1e-12)
    F = np.array([[0, 0, 0], [0.05, 0, 0], [0, 0.04, 0], [0.03, 0.03, 0.01]])
    reg = paired_point(F, F)
    assert assess(reg, F, np.zeros(3), fle=0.2e-3).go
    assert not assess(reg, F, np.array([0.5, 0.5, 0]), fle=0.2e-3).go  # target far outside the fiducials
