"""Acceptance on the simulated arm: joint setpoints from pre-compensation put the deflected burr
where it was planned (no zenoh)."""

import numpy as np
import pytest

from ronaf.compensation.calibration.identify import identify
from ronaf.compensation.precomp.precompensate import nominal_X_WI, precompensate
from ronaf.compensation.sim.cell import ForceProfile, SimCell
from ronaf.compensation.sim.experiments import PUSH_DIRECTIONS, push_poses, simulate_push_experiment
from ronaf.compensation.sim.ftsensor import FTConfig
from ronaf.compensation.sim.tracker import TrackerConfig
from ronaf.models.robot import Robot
from ronaf.models.stiffness import JointStiffness
from ronaf.planner.plan import PathParams, plan_path
from ronaf.planner.trajectory import time_path
from tests.planner import shapes


@pytest.fixture(scope="module")
def robot():
    return Robot()


@pytest.fixture(scope="module")
def trajectory():
    path, _ = plan_path(shapes.disc().mesh, PathParams())
    tr = time_path(path, 2.25e-3)
    # the busiest stretch: the 1500 setpoints (6 s) around the largest predicted force
    f = np.linalg.norm(tr.force, axis=1)
    k = int(np.argmax(f))
    sl = slice(max(0, k - 750), k + 750)
    return tr.t[sl] - tr.t[sl][0], tr.position[sl], tr.force[sl]


def execute(robot, X_WI, q_cmd, F_I, t, true_model):
    """Run joint setpoints on a dead-beat servo (no delay) with the given true force; return the
    actual burr positions in I."""
    F_W = F_I @ X_WI[:3, :3].T
    cell = SimCell(robot=robot, compliance=true_model, force=ForceProfile(t + 0.004, F_W), servo_delay_cycles=0,
                   tracker_config=TrackerConfig(), ft_config=FTConfig())
    cell.reset(q_cmd[0])
    X_IW = np.linalg.inv(X_WI)
    out = []
    for q in q_cmd:
        s = cell.step(q)
        out.append((X_IW @ np.append(s.X_WT_actual[:3, 3], 1.0))[:3])
    return np.array(out)


def test_exact_model_lands_within_20um(robot, trajectory):
    t, p_I, F_I = trajectory
    X_WI = nominal_X_WI(robot)
    true = JointStiffness()
    comp = precompensate(robot, X_WI, p_I, F_I, true)
    actual = execute(robot, X_WI, comp.q, F_I, t, true)
    err = np.linalg.norm(actual - p_I, axis=1)
    assert err.max() <= 0.02e-3, err.max()
    # and without compensation the error is what C F predicts: over 0.5 mm at these forces
    none = precompensate(robot, X_WI, p_I, F_I, None)
    actual0 = execute(robot, X_WI, none.q, F_I, t, true)
    err0 = np.linalg.norm(actual0 - p_I, axis=1)
    C_F = np.linalg.norm(comp.deflection_W, axis=1)
    np.testing.assert_allclose(err0, C_F, atol=0.01e-3)
    assert err0.max() > 0.5e-3
    # joint trajectory within limits and continuous: per-step motion within the speed limits
    assert all(robot.within_limits(q) for q in comp.q[::50])
    assert np.all(np.abs(np.diff(comp.q, axis=0)) <= robot.v_max * 0.004)


def test_30N_lateral_uncompensated_error_over_1mm(robot):
    q = robot.nominal_q
    X = robot.X_WT(q)
    F = 30.0 * X[:3, 0]
    d = JointStiffness().compliance_W(robot, q) @ F
    assert np.linalg.norm(d) > 1e-3


def _true_arm(seed: int = 11):
    """A compliance of the simulated world's own (joints of their own stiffness with backlash, a
    coupled and tilted tool): not a model ronaf identifies."""
    from ronaf.compensation.sim.simworld import world_params
    from ronaf.compensation.sim.truearm import TrueCompliance

    return TrueCompliance.from_world(world_params({"world": "realistic", "seed": seed}), np.random.default_rng(seed))


@pytest.mark.parametrize("which", ["matrix", "joint"])
def test_identified_model_takes_90_percent_of_the_deflection(robot, trajectory, which):
    """Identify from pushes measured as a user measures them (tool calibrated by pivoting, tracker
    registered from tool points), on an arm whose compliance ronaf's models do not share; the
    identified model then pre-compensates a cut on that arm."""
    from ronaf.compensation.sim.experiments import calibrate_tool, simulate_robot_tracker, simulate_tool_pivot

    t, p_I, F_I = trajectory
    true = _true_arm()
    cell = SimCell(robot=robot, compliance=true, seed=11)
    X_MT, _ = calibrate_tool(*simulate_tool_pivot(cell))
    X_WO = simulate_robot_tracker(cell, X_MT)[0].X_AB
    data = simulate_push_experiment(cell, push_poses(robot.nominal_q), 25.0 * PUSH_DIRECTIONS, X_MT, X_WO)
    ident = identify(data, robot)
    assert ident.choice[0] == "joint", ident.choice  # the pose-dependent model explains the pushes best
    assert ident.kq is not None and ident.r2_joint.min() > 0.98, ident.notes
    X_WI = nominal_X_WI(robot)
    # the matrix model is fitted over all poses: at a single pose it is only as good as the spread
    model = ident.model("joint") if which == "joint" else identify(
        type(data)(data.F[:9], data.d[:9], data.q[:9]), robot).model("matrix")
    comp = precompensate(robot, X_WI, p_I, F_I, model)
    actual = execute(robot, X_WI, comp.q, F_I, t, true)
    err = np.linalg.norm(actual - p_I, axis=1)
    uncompensated = np.linalg.norm(execute(robot, X_WI, precompensate(robot, X_WI, p_I, F_I, None).q, F_I, t, true) - p_I,
                                   axis=1)
    # uncompensated the burr misses by the arm's deflection, 0.77 mm at worst on this stretch; a
    # joint-stiffness model compensates up to ~95 % of an arm's deflection (the literature's figure):
    # at least 90 % of it must go, on an arm with backlash and a coupled tool the model does not have
    assert uncompensated.max() > 0.5e-3, uncompensated.max()
    assert err.max() <= 0.1 * uncompensated.max(), (err.max(), uncompensated.max())  # 0.072x measured, both models


def test_the_compiled_sweep_is_the_python_loop(robot, trajectory):
    """On the RX90's compiled chain with a joint-stiffness model (and with none) the sweep runs in
    the compiled precompensate_rows; it gives the Python loop's rows to rounding. A
    2 mm jump in the path (one linearised step misses the tolerance there) sends that row back to the
    loop's own code mid-sweep, and the sweep goes on after it."""
    t, p_I, F_I = trajectory
    X_WI = nominal_X_WI(robot)
    jump = p_I.copy()
    jump[len(jump) // 2:] += np.array([2e-3, -1e-3, 0.5e-3])
    for model, p in ((JointStiffness(), p_I), (None, p_I), (JointStiffness(), jump)):
        a = precompensate(robot, X_WI, p, F_I, model, dt=0.004)
        b = precompensate(robot, X_WI, p, F_I, model, dt=0.004, compiled=False)
        np.testing.assert_allclose(a.q, b.q, atol=1e-10)
        np.testing.assert_allclose(a.p_cmd_W, b.p_cmd_W, atol=1e-12)
        np.testing.assert_allclose(a.deflection_W, b.deflection_W, atol=1e-12)


def test_the_lead_fades_out_before_the_engagement_ends():
    """Where the predicted force falls to nothing (a breakout into a cavity milled before), the force
    the lead is made for falls linearly to it over the distance its own deflection reaches, so the
    pre-compensated burr has nothing left to spring past the bed when it leaves the stock; elsewhere
    it is the predicted force, in its direction and never above it, and smoothed as the force is
    it stays within both."""
    from ronaf.compensation.precomp.precompensate import lead_force

    ds = 0.01e-3  # 10 um per row
    s = np.arange(400) * ds
    F = np.tile([3.0, 0.0, 12.0], (400, 1))
    F[300:] = 0.0  # the stock ends at s = 3 mm
    C = np.diag([0.02e-3, 0.02e-3, 0.01e-3])  # m/N: a deflection of 0.13 mm under 12.4 N
    reach = np.linalg.norm(C @ F[0])
    lead = lead_force(s, F, C)
    f, fl = np.linalg.norm(F, axis=1), np.linalg.norm(lead, axis=1)
    assert np.all(fl <= f + 1e-12) and np.allclose(np.cross(lead, F), 0.0)
    far = s < s[300] - reach - ds
    assert np.allclose(lead[far], F[far])  # untouched farther from the end than the deflection reaches
    near = (s > s[300] - reach + ds) & (s < s[300])
    expected = f[0] * (s[300] - s[near]) / reach  # linear to nothing at the end
    assert np.allclose(fl[near], expected, rtol=1e-9, atol=1e-9)
    assert fl[299] < 0.1 * f[0] and np.all(fl[300:] == 0.0)
    assert np.abs(np.diff(fl[:300])).max() <= f[0] * ds / reach * (1 + 1e-9)  # no jump: the setpoints stay smooth
    smooth = np.linalg.norm(lead_force(s, F, C, smooth_rows=3.0), axis=1)
    assert np.all(smooth <= f + 1e-12) and np.abs(smooth - fl).max() < 0.1 * f[0]
    assert np.allclose(smooth[far][:-10], f[far][:-10])
