"""The deflection estimators of the dry run (the paper's p_meas + C F) on data of known truth."""

import numpy as np

from ronaf.compensation.dryrun.estimators import TARE_CYCLES, estimate_residuals, measured_force_W, summary_mm
from ronaf.models.robot import Robot
from ronaf.models.stiffness import JointStiffness, ToolDiagonal


def test_estimators_against_a_known_deflection():
    """A force that steps on after the tare, seen by a sensor with an offset: the estimate through
    the true model leaves nothing once the filter has settled; through the paper's diagonal model it
    leaves what the diagonal misses of the coupled truth."""
    robot = Robot()
    n, dt = 400, 0.004
    q = np.tile(robot.nominal_q, (n, 1))
    X_WS, X_WT, J = robot.fk_sensor_jacobian(robot.nominal_q)
    F_W = np.zeros((n, 3))
    F_W[TARE_CYCLES + 20:] = [8.0, -3.0, 15.0]
    offset_S = np.array([0.7, -0.2, 1.1])  # the sensor's zero: taken out by the tare
    ft_S = F_W @ X_WS[:3, :3] + offset_S  # R_WS^T F per row
    F = measured_force_W(q, ft_S, robot, dt, filter_s=0.03)
    np.testing.assert_allclose(F[-1], F_W[-1], atol=1e-6)
    truth = JointStiffness()
    C = truth.compliance_from_fk(X_WT, J)
    deflection = F_W @ C.T
    mask = np.arange(n) > TARE_CYCLES + 220  # settled: 200 cycles = 0.8 s after the step, 27 time constants
    diag = ToolDiagonal(tuple(1.0 / np.diag(X_WT[:3, :3].T @ C @ X_WT[:3, :3])))
    res = estimate_residuals(q, F, deflection, mask, robot, {"true": truth, "paper": diag})
    assert res["true"].max() < 1e-9
    expected = np.linalg.norm(diag.compliance_from_fk(X_WT, J) @ F_W[-1] - deflection[-1])
    assert expected > 5e-6  # the joint model's x-z coupling, which a diagonal misses
    np.testing.assert_allclose(res["paper"], expected, rtol=1e-5)
    np.testing.assert_allclose(res["uncorrected"], np.linalg.norm(deflection[-1]))
    s = summary_mm(res)
    assert abs(s["paper"]["rms_mm"] - expected * 1e3) < 1e-6 and abs(s["paper"]["max_mm"] - expected * 1e3) < 1e-6
