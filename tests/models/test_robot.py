import numpy as np
import pytest

from ronaf.models.errors import RonafValueError
from ronaf.models.robot import RX90_URDF, Robot, rx90_urdf_text


@pytest.fixture(scope="module")
def robot():
    return Robot()


def test_urdf_file_is_the_generated_one():
    assert RX90_URDF.read_text() == rx90_urdf_text()


def test_flange_at_q0(robot):
    X_WF, _ = robot.fk(np.zeros(6))
    np.testing.assert_allclose(X_WF[:3, 3], [0, 0, 1.405], atol=1e-12)


def test_fk_matches_the_arm_s_geometry(robot):
    """FK against the RX90's published dimensions, not its DH table: shoulder axis 0.420 m above the
    base on the vertical joint 1, upper arm and forearm 0.450 m each between parallel joints 2 and
    3 (their angles add; q = 0 is the arm upright), the wrist centre 0.085 m behind the flange along
    its axis, joint 5 bending the flange axis off the forearm. Each relation holds whatever the
    joints' sign conventions."""
    rng = np.random.default_rng(1)
    for _ in range(100):
        q = rng.uniform(robot.q_min, robot.q_max)
        X_WF, X_WT = robot.fk(q)
        wrist = X_WF[:3, 3] - 0.085 * X_WF[:3, 2]
        shoulder = np.array([0.0, 0.0, 0.420])
        assert np.linalg.norm(wrist - shoulder) == pytest.approx(0.9 * abs(np.cos(q[2] / 2)), abs=1e-9)
        assert np.hypot(*wrist[:2]) == pytest.approx(abs(0.45 * np.sin(q[1]) + 0.45 * np.sin(q[1] + q[2])), abs=1e-9)
        assert wrist[2] == pytest.approx(0.420 + 0.45 * np.cos(q[1]) + 0.45 * np.cos(q[1] + q[2]), abs=1e-9)
        elbow_to_wrist = wrist - _elbow(q, wrist)
        cos5 = elbow_to_wrist @ X_WF[:3, 2] / np.linalg.norm(elbow_to_wrist)
        assert cos5 == pytest.approx(np.cos(q[4]), abs=1e-9)
        # the burr: 0.125 m out along the flange's x, 0.070 m above its face (sensor and spindle)
        np.testing.assert_allclose(np.linalg.inv(X_WF) @ X_WT[:, 3], [0.125, 0.0, 0.070, 1.0], atol=1e-12)


def _elbow(q, wrist):
    """The elbow (joint 3's axis point on the arm's plane): 0.45 m from the shoulder at angle q2
    from the vertical, in the vertical plane of the wrist's azimuth (joint 1)."""
    az = np.arctan2(wrist[1], wrist[0])
    s = 0.45 * np.sin(q[1]) + 0.45 * np.sin(q[1] + q[2])  # the wrist's signed reach
    sign = np.sign(s) if abs(s) > 1e-12 else 1.0
    r = sign * 0.45 * np.sin(q[1])
    return np.array([r * np.cos(az), r * np.sin(az), 0.420 + 0.45 * np.cos(q[1])])


def test_jacobian_matches_finite_differences(robot):
    rng = np.random.default_rng(2)
    h = 1e-6
    for _ in range(10):
        q = rng.uniform(robot.q_min, robot.q_max) * 0.8
        X0, J = robot.fk_jacobian(q)
        for j in range(6):
            dq = np.zeros(6)
            dq[j] = h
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
