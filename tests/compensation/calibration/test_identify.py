"""Which compliance model the identification recommends, judged by the residual."""

import numpy as np
import pytest

from ronaf.compensation.calibration.identify import PushData, identify
from ronaf.compensation.sim.experiments import PUSH_DIRECTIONS, push_poses
from ronaf.models.robot import Robot
from ronaf.models.stiffness import JointStiffness


def _pushes(robot, compliance_T, noise=2e-6, seed=0):
    """25 N pushes along 9 directions at 5 poses; displacement = compliance_T(q) F (tool frame) + noise."""
    rng = np.random.default_rng(seed)
    F, d, q = [], [], []
    for qi in push_poses(robot.nominal_q):
        C = compliance_T(qi)
        for u in PUSH_DIRECTIONS:
            F.append(25.0 * u)
            d.append(C @ F[-1] + rng.normal(0, noise, 3))
            q.append(qi)
    return PushData(np.array(F), np.array(d), np.array(q))


def test_the_joint_model_is_chosen_where_it_explains_the_pushes():
    robot = Robot()
    js = JointStiffness()

    def C_T(q):
        X, J = robot.fk_jacobian(q)
        return X[:3, :3].T @ js.compliance_from_fk(X, J) @ X[:3, :3]

    ident = identify(_pushes(robot, C_T), robot)
    model, why = ident.choice
    assert model == "joint" and "joint model residual" in why
    d = ident.to_json()
    assert d["model"] == "joint" and d["r2_model"] > 0.99 and d["max_residual_model_m"] < 3 * 2e-6 * np.sqrt(3) * 3


def test_the_3x3_is_chosen_where_the_joint_model_cannot_explain_the_pushes():
    """A compliance constant in the tool frame with a strong x-z coupling (a holder, not the joints):
    the joint model's fit is worse than the constant 3x3's, or degenerate; the 3x3 is recommended and
    the reason says why, with its R^2 and largest residual."""
    robot = Robot()
    c = np.array([5.5e-5, 5.2e-5, 1.2e-5])
    C = np.diag(c)
    C[0, 2] = C[2, 0] = 0.6 * np.sqrt(c[0] * c[2])
    ident = identify(_pushes(robot, lambda q: C), robot)
    model, why = ident.choice
    assert model == "matrix", (model, why)
    assert "3x3" in why or "joint model" in why
    d = ident.to_json()
    assert d["model"] == "matrix" and d["r2_model"] > 0.99 and d["max_residual_model_m"] < 2e-5
    np.testing.assert_allclose(ident.C, C, atol=2e-7)


def test_the_tool_bench_measures_what_a_spindle_marker_misses():
    """The bench's loads and dial readings give the shank's and the holder's compliance across the
    tool axis, to the indicator's 1 um resolution over 20 N."""
    from ronaf.compensation.calibration.identify import lateral_compliance_fit
    from ronaf.compensation.sim.cell import ArmEffects, SimCell
    from ronaf.compensation.sim.experiments import simulate_tool_bench
    from ronaf.models.errors import IdentificationError

    cell = SimCell(effects=ArmEffects(marker_on_spindle=True, shank_compliance=9e-6, holder_rot_compliance=4e-6))
    F, d = simulate_tool_bench(cell, np.random.default_rng(0))
    c, res = lateral_compliance_fit(F, d)
    true = 9e-6 + 4e-6 * 0.04
    assert abs(c - true) < 2e-6 / 20.0 and res < 2e-6
    for bad in ((np.zeros(3), np.ones(3)), (np.ones(1), np.ones(1)), (np.ones(3), -np.ones(3))):
        with pytest.raises(IdentificationError):
            lateral_compliance_fit(*bad)
