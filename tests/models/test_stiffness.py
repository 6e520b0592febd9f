import numpy as np
import pytest

from ronaf.compensation.sim.cell import ConstantForce, SimCell
from ronaf.models.errors import RonafValueError
from ronaf.models.robot import Robot
from ronaf.models.stiffness import PAPER_K, JointStiffness, ToolDiagonal, ToolMatrix, to_tool_frame


@pytest.fixture(scope="module")
def robot():
    return Robot()


def test_joint_model_matches_paper_table_at_nominal_pose(robot):
    q = robot.nominal_q
    C_T = to_tool_frame(JointStiffness().compliance_W(robot, q), robot.X_WT(q)[:3, :3])
    k_diag = 1.0 / np.diag(C_T)
    np.testing.assert_allclose(k_diag, PAPER_K, rtol=0.05)
    # the kinematics couple x and z: a real off-diagonal term
    assert abs(C_T[0, 2]) > 0.05 * np.sqrt(C_T[0, 0] * C_T[2, 2])
    np.testing.assert_allclose(C_T, C_T.T, atol=1e-15)


def test_joint_model_is_pose_dependent(robot):
    q = robot.nominal_q.copy()
    m = JointStiffness()
    q2 = q + np.deg2rad([20, -10, 15, 0, 10, 0])
    assert np.abs(m.compliance_W(robot, q) - m.compliance_W(robot, q2)).max() > 1e-7


def test_tool_models_rotate_with_the_tool(robot):
    q = robot.nominal_q
    R = robot.X_WT(q)[:3, :3]
    d = ToolDiagonal()
    np.testing.assert_allclose(to_tool_frame(d.compliance_W(robot, q), R), np.diag(1 / np.array(PAPER_K)), atol=1e-15)
    C = np.array([[5e-5, 1e-6, 2e-6], [1e-6, 4e-5, 0], [2e-6, 0, 1e-5]])
    np.testing.assert_allclose(to_tool_frame(ToolMatrix(C).compliance_W(robot, q), R), C, atol=1e-15)


def test_30N_along_tool_x_moves_burr_by_paper_amount(robot):
    """At the nominal pose a 30 N force along tool x deflects T by 30/17.52 mm within 5 %."""
    q = robot.nominal_q
    x_T = robot.X_WT(q)[:3, 0]
    cell = SimCell(robot=robot, force=ConstantForce(tuple(30.0 * x_T)))
    cell.reset(q)
    for _ in range(3):
        s = cell.step(q)
    d = s.X_WT_actual[:3, 3] - robot.X_WT(q)[:3, 3]
    assert abs(d @ x_T - 30.0 / 17.52e3) < 0.05 * 30.0 / 17.52e3


def test_invalid_models_rejected():
    with pytest.raises(RonafValueError):
        ToolDiagonal((1.0, -2.0, 3.0))
    with pytest.raises(RonafValueError, match="symmetric"):
        ToolMatrix(np.array([[1, 2, 0], [0, 1, 0], [0, 0, 1.0]]))
    with pytest.raises(RonafValueError):
        JointStiffness(kq=(1.0, 0.0, 1, 1, 1, 1))
