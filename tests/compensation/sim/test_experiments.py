"""Tool calibration and robot-tracker registration on the simulated cell, against its truth."""

import numpy as np
import pytest

from ronaf.compensation.sim.cell import SimCell
from ronaf.compensation.sim.experiments import calibrate_tool, simulate_robot_tracker, simulate_tool_pivot
from ronaf.models.poses import invert_pose


@pytest.fixture(scope="module")
def cell():
    return SimCell(seed=4)


@pytest.fixture(scope="module")
def tool(cell):
    poses, p0, px, py, R_OM = simulate_tool_pivot(cell)
    return calibrate_tool(poses, p0, px, py, R_OM)


def test_tool_calibration_recovers_X_MT(cell, tool):
    X_MT, piv = tool
    truth = invert_pose(cell.X_TM)
    # 0.05 mm tracker noise, ~100 frames: the burr centre within 0.1 mm, the axes within 0.5 deg
    assert np.linalg.norm(X_MT[:3, 3] - truth[:3, 3]) < 0.1e-3
    ang = np.degrees(np.arccos(np.clip((np.trace(X_MT[:3, :3].T @ truth[:3, :3]) - 1) / 2, -1, 1)))
    assert ang < 0.5
    assert piv.n_outliers <= 3 and piv.angular_spread_deg > 15


def test_robot_tracker_registration(cell, tool):
    X_MT, _ = tool
    reg, p_W, p_O = simulate_robot_tracker(cell, X_MT)
    assert reg.fre < 0.1e-3
    X_WO = reg.X_AB
    # a burr position seen by the tracker maps to where FK puts it (the registration's purpose)
    target_O = invert_pose(cell.X_WO) @ np.append(cell.robot.X_WT(cell.robot.nominal_q)[:3, 3], 1.0)
    np.testing.assert_allclose(X_WO @ target_O, np.append(cell.robot.X_WT(cell.robot.nominal_q)[:3, 3], 1.0), atol=0.1e-3)


def test_hand_eye_alternative(cell):
    from ronaf.compensation.calibration.registration import hand_eye
    from ronaf.compensation.sim.experiments import simulate_hand_eye

    X_WF, X_OM = simulate_hand_eye(cell)
    X_FM, X_WO, rms = hand_eye(X_WF, X_OM)
    X_FM_true = cell.robot.tool.X_FT @ cell.X_TM
    assert np.linalg.norm(X_FM[:3, 3] - X_FM_true[:3, 3]) < 0.2e-3
    assert np.linalg.norm(X_WO[:3, 3] - cell.X_WO[:3, 3]) < 0.5e-3
    assert np.abs(X_FM[:3, :3] - X_FM_true[:3, :3]).max() < 2e-3 and rms < 0.2e-3
    # the tool frame in the marker frame, with the tool's CAD placement on the flange
    X_MT = invert_pose(X_FM) @ cell.robot.tool.X_FT
    np.testing.assert_allclose(X_MT[:3, 3], invert_pose(cell.X_TM)[:3, 3], atol=0.2e-3)
