import numpy as np
import pytest

from ronaf.models.errors import RonafValueError
from ronaf.models.robot import RX90_DH, RX90_URDF, Robot, rx90_urdf_text


@pytest.fixture(scope="module")
def robot():
    return Robot()


def dh_fk_independent(q):
    """Modified DH chain written out from Craig's formula, without the package's helpers."""
    X = np.eye(4)
    for (al, a, d, th0), qi in zip(RX90_DH, q):
        th = th0 + qi
        rx = np.array([[1, 0, 0, 0], [0, np.cos(al), -np.sin(al), 0], [0, np.sin(al), np.cos(al), 0], [0, 0, 0, 1]])
        tx = np.eye(4); tx[0, 3] = a
        tz = np.eye(4); tz[2, 3] = d
        rz = np.array([[np.cos(th), -np.sin(th), 0, 0], [np.sin(th), np.cos(th), 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])
        X = X @ rx @ tx @ tz @ rz
    return X


def test_urdf_file_is_the_generated_one():
    assert RX90_URDF.read_text() == rx90_urdf_text()


def test_flange_at_q0(robot):
    X_WF, _ = robot.fk(np.zeros(6))
    np.testing.assert_allclose(X_WF[:3, 3], [0, 0, 1.405], atol=1e-12)


def test_fk_matches_independent_dh(robot):
    rng = np.random.default_rng(1)
    for _ in range(100):
        q = rng.uniform(robot.q_min, robot.q_max)
        X_WF, X_WT = robot.fk(q)
        X_ref = dh_fk_independent(q)
        np.testing.assert_allclose(X_WF[:3, 3], X_ref[:3, 3], atol=1e-9)
        np.testing.assert_allclose(X_WF[:3, :3], X_ref[:3, :3], atol=1e-9)
        np.testing.assert_allclose(X_WT, X_ref @ robot.tool.X_FT, atol=1e-9)


def test_jacobian_matches_finite_differences(robot):
    rng = np.random.default_rng(2)
    h = 1e-6
    for _ in range(10):
        q = rng.uniform(robot.q_min, robot.q_max) * 0.8
        X0, J = robot.fk_jacobian(q)
        for j in range(6):
            dq = np.zeros(6); dq[j] = h
            Xp, Xm = robot.X_WT(q + dq), robot.X_WT(q - dq)
            v = (Xp[:3, 3] - Xm[:3, 3]) / (2 * h)
            dR = (Xp[:3, :3] - Xm[:3, :3]) / (2 * h) @ X0[:3, :3].T
            w = np.array([dR[2, 1], dR[0, 2], dR[1, 0]])
            np.testing.assert_allclose(J[:3, j], v, atol=1e-7)
            np.testing.assert_allclose(J[3:, j], w, atol=1e-7)


def test_tool_geometry_lever_and_axis(robot):
    assert abs(robot.tool.sensor_to_tip - 0.130) < 0.005
    X_WF, X_WT = robot.fk(np.zeros(6))
    assert abs(X_WF[:3, 2] @ X_WT[:3, 2]) < 1e-12  # tool axis perpendicular to the flange axis


def test_nominal_pose_is_vertical_in_front_and_well_conditioned(robot):
    q = robot.nominal_q
    X = robot.X_WT(q)
    np.testing.assert_allclose(X[:3, 2], [0, 0, 1], atol=1e-9)
    assert 0.5 <= np.hypot(*X[:2, 3]) <= 0.6
    assert robot.within_limits(q, margin=np.deg2rad(15))
    assert robot.conditioning(q)["cond_Jv"] < 5


def test_bad_q_is_rejected(robot):
    with pytest.raises(RonafValueError, match="shape"):
        robot.fk(np.zeros(5))
    with pytest.raises(RonafValueError, match="NaN"):
        robot.fk(np.array([0, 0, np.nan, 0, 0, 0]))
    assert not robot.within_limits(np.array([3.0, 0, 0, 0, 0, 0]))


def test_dynamics_run(robot):
    import pinocchio as pin
    q = robot.nominal_q
    tau = pin.rnea(robot.model, robot.data, q, np.zeros(6), np.zeros(6))
    assert np.all(np.isfinite(tau)) and np.abs(tau[1]) > 10  # gravity loads the shoulder
    M = pin.crba(robot.model, robot.data, q)
    assert np.all(np.linalg.eigvalsh(0.5 * (M + M.T)) > 0)
