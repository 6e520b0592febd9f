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


def _bed_scene(rng, fle=0.5e-3, touch_sd=0.02e-3, landmark_bias=np.zeros(3)):
    """A placement X_AB, five landmarks around a bed (B: the bone surface z = 0, one on a post), and
    eight burr centres (radius 2.25 mm) touched on the surface around it, measured in A."""
    X = make_pose(rot_z(0.4) @ rot_x(0.03) @ rot_y(-0.02), np.array([0.55, -0.1, 0.25]))
    L_B = np.array([[-12, -9, 0], [12, -9, 0], [12, 9, 0], [-12, 9, 0], [0, 0, 2]]) * 1e-3
    r = 2.25e-3
    T_B = np.array([[x, y, 0.0] for x, y in [(-15, -11), (15, -11), (15, 11), (-15, 11), (0, -11), (0, 11), (-15, 0), (15, 0)]]) \
        * 1e-3 + [0.0, 0.0, r]
    L_A = L_B @ X[:3, :3].T + X[:3, 3] + landmark_bias + rng.normal(0.0, fle / np.sqrt(3), (5, 3))
    T_A = T_B @ X[:3, :3].T + X[:3, 3] + rng.normal(0.0, touch_sd, (8, 1)) * X[:3, 2]
    return X, L_A, L_B, T_A, r


def test_touches_recover_the_depth_and_tilt_the_landmarks_miss():
    """Landmarks 0.3 mm too high (a pointer's offset) and noisy: the paired-point fit carries the
    offset into the bed's depth; with the touched surface the depth at the bed is right to the
    touches' error (0.02 mm each, eight of them), and the plane's tilt with it, while the lateral
    placement stays the landmarks'."""
    from ronaf.compensation.calibration.registration import fuse_registration

    rng = np.random.default_rng(3)
    X, L_A, L_B, T_A, r = _bed_scene(rng, landmark_bias=0.3e-3 * np.array([0.0, 0.0, 1.0]))
    target = np.array([0.0, 0.0, -4e-3])
    only = fuse_registration(L_A, L_B, 0.5e-3 / np.sqrt(3))
    fused = fuse_registration(L_A, L_B, 0.5e-3 / np.sqrt(3), T_A, 0.02e-3, level_B=r)
    np.testing.assert_allclose(only.X_AB, paired_point(L_A, L_B).X_AB, atol=1e-9)

    def depth_error(Xh):
        e = Xh[:3, :3] @ target + Xh[:3, 3] - (X[:3, :3] @ target + X[:3, 3])
        return float(e @ X[:3, 2])

    assert abs(depth_error(only.X_AB)) > 0.15e-3  # the landmarks' offset, in depth
    assert abs(depth_error(fused.X_AB)) < 0.03e-3  # 5 sigma of 0.02 mm / sqrt(8), and the tilt's lever
    n_true, n_fused = X[:3, 2], fused.X_AB[:3, 2]
    # the tilt's standard deviation: 0.02 mm over the touches' lever (13 mm rms) and sqrt(8): 0.03 deg
    assert np.degrees(np.arccos(min(1.0, n_true @ n_fused))) < 0.1
    assert fused.depth_sd(target) < 0.2 * only.depth_sd(target)
    assert np.all(np.abs(fused.surface_residuals) < 0.1e-3)


def test_the_fused_bound_covers_the_error_it_predicts():
    """Over 300 draws of landmark and touch errors the predicted 95 % bound of the fused
    registration's error at the bed holds in 90-99 % of the draws (0.95 within the binomial's
    spread), and the depth's predicted standard deviation is the draws' own within 25 %."""
    from ronaf.compensation.calibration.registration import fuse_registration

    rng = np.random.default_rng(4)
    target, inside, depth = np.array([0.0, 0.0, -4e-3]), 0, []
    for _ in range(300):
        X, L_A, L_B, T_A, r = _bed_scene(rng)
        f = fuse_registration(L_A, L_B, 0.5e-3 / np.sqrt(3), T_A, 0.02e-3, level_B=r)
        e = f.X_AB[:3, :3] @ target + f.X_AB[:3, 3] - (X[:3, :3] @ target + X[:3, 3])
        inside += np.linalg.norm(e) <= f.tre95(target)
        depth.append(e @ X[:3, 2])
    assert 0.90 <= inside / 300 <= 0.99
    assert f.depth_sd(target) == pytest.approx(np.std(depth), rel=0.25)


def test_fusion_refuses_what_it_cannot_use():
    from ronaf.compensation.calibration.registration import fuse_registration

    X, L_A, L_B, T_A, r = _bed_scene(np.random.default_rng(5))
    for bad in (dict(sigma_landmark=0.0), dict(sigma_landmark=float("nan"))):
        with pytest.raises(CalibrationError, match="landmarks' error"):
            fuse_registration(L_A, L_B, touched_A=T_A, sigma_touch=1e-5, level_B=r, **bad)
    with pytest.raises(CalibrationError, match="touched points' error"):
        fuse_registration(L_A, L_B, 1e-4, T_A, 0.0, level_B=r)
    with pytest.raises(CalibrationError, match="NaN"):
        fuse_registration(L_A, L_B, 1e-4, np.full((2, 3), np.nan), 1e-5)
    with pytest.raises(CalibrationError, match="normal"):
        fuse_registration(L_A, L_B, 1e-4, T_A, 1e-5, normal_B=np.zeros(3))


def test_the_touches_lie_on_intact_bone_around_the_bed():
    """touch_points_I: n points on the bone surface (z = 0), each outside the cut (at least the burr
    radius and 2 mm from every planned centre across the surface), spread around the bed: for four,
    the corners of the grown extent; for eight, on all four sides."""
    from ronaf.compensation.dryrun.calibrate import TOUCH_CLEARANCE, touch_points_I

    t = np.linspace(0.0, 2 * np.pi, 400)
    bed = np.c_[6e-3 * np.cos(t), 4e-3 * np.sin(t), np.full(t.size, -1e-3)]
    r = 2.25e-3
    lo, hi = bed[:, :2].min(0) - r - TOUCH_CLEARANCE, bed[:, :2].max(0) + r + TOUCH_CLEARANCE
    for n in (4, 8, 13):
        T = touch_points_I(bed, r, n)
        assert T.shape == (n, 3) and np.all(T[:, 2] == 0.0)
        d = np.linalg.norm(T[:, None, :2] - bed[None, :, :2], axis=2).min(axis=1)
        assert np.all(d >= r + TOUCH_CLEARANCE - 1e-12)
        on = [np.isclose(T[:, 0], lo[0]), np.isclose(T[:, 0], hi[0]), np.isclose(T[:, 1], lo[1]), np.isclose(T[:, 1], hi[1])]
        assert all(side.any() for side in on) and np.all(np.any(on, axis=0))  # every side, nothing off the outline
    corners = touch_points_I(bed, r, 4)[:, :2]
    np.testing.assert_allclose(corners, [[lo[0], lo[1]], [hi[0], lo[1]], [hi[0], hi[1]], [lo[0], hi[1]]], atol=1e-12)
