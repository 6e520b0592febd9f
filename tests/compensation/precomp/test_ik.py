import numpy as np
import pytest

from ronaf.compensation.calibration.identify import PushData, identify, read_push_csv
from ronaf.compensation.precomp.ik import DifferentialIK
from ronaf.models.errors import IdentificationError, UnreachableError
from ronaf.models.robot import Robot


def synthetic(C, n=40, noise=0.0, seed=0):
    rng = np.random.default_rng(seed)
    F = rng.normal(0, 15, (n, 3))
    d = F @ C.T + rng.normal(0, noise, (n, 3))
    return PushData(F, d)


def test_recovers_diagonal_and_matrix():
    C = np.array([[5.7e-5, 0, 8e-6], [0, 5.2e-5, 0], [8e-6, 0, 1.15e-5]])
    ident = identify(synthetic(C))
    np.testing.assert_allclose(ident.C, C, atol=1e-12)
    assert ident.r2.min() > 0.999999 and ident.linearity < 1e-6
    # diagonal fit: k_i = sum F_i^2 / sum F_i d_i (coupling averages out over random directions)
    assert np.all(np.abs(ident.k * np.diag(C) - 1) < 0.1)


def test_refuses_degenerate_data(tmp_path):
    C = np.diag([5e-5, 5e-5, 1e-5])
    with pytest.raises(IdentificationError, match="at least"):
        identify(synthetic(C, n=4))
    F = np.column_stack([np.linspace(1, 20, 30), np.zeros(30), np.zeros(30)])
    with pytest.raises(IdentificationError, match="directions"):
        identify(PushData(F, F @ C.T))
    f = tmp_path / "bad.csv"
    f.write_text("fx,fy,fz,dx,dy\n1,2,3,4,5\n")
    with pytest.raises(IdentificationError, match="missing columns"):
        read_push_csv(f)


def test_ik_reaches_target_and_reports_unreachable():
    r = Robot()
    q0 = r.nominal_q
    target = r.X_WT(q0)[:3, 3] + np.array([0.02, -0.01, 0.005])
    for backend, interior_first in (("osqp", True), ("osqp", False), ("casadi", False), ("dls", False)):
        # interior_first False: the backend solves every step (True, the default, calls it only
        # when a bound binds)
        res = DifferentialIK(r, backend=backend, interior_first=interior_first).solve(q0, target)
        X = r.X_WT(res.q)
        assert np.linalg.norm(X[:3, 3] - target) < 1e-6
        assert np.arccos(min(1.0, X[2, 2])) < 1e-5
    with pytest.raises(UnreachableError) as e:
        DifferentialIK(r).solve(q0, np.array([2.0, 0.0, 0.0]))
    assert "p_target" in e.value.problem


def test_interior_shortcut_equals_the_qp_solution():
    """box_qp_interior answers only when no bound binds, and then with the QP's minimiser: the same
    burr motion as OSQP's solution (within 1 nm) at an objective no higher. (The joint steps may
    differ along the nearly free rotation about the tool axis, which only the 1e-6 posture weight
    pins down and OSQP resolves to its tolerance.) With a binding bound it declines."""
    from ronaf.compensation.precomp.ik import IKParams, _Osqp, box_qp_interior, qp_pieces

    robot = Robot()
    prm = IKParams(dt=0.004)
    rng = np.random.default_rng(4)
    q0 = robot.nominal_q.copy()
    X, _ = robot.fk_jacobian(q0)
    z = X[:3, 2]
    n_in = n_out = 0
    for k in range(60):
        # small targets (a streaming step) and large ones (the 4 ms step limit binds)
        d = rng.normal(size=3) * (0.05e-3 if k % 2 else 20e-3)
        H, g, lb, ub, _, _ = qp_pieces(robot, q0, X[:3, 3] + d, z, robot.nominal_q, prm)
        ref = _Osqp(robot.nq).solve(H, g, lb, ub)
        x = box_qp_interior(H, g, lb, ub)
        if x is None:
            n_out += 1
            assert np.any(np.isclose(ref, lb, atol=1e-7) | np.isclose(ref, ub, atol=1e-7))
        else:
            n_in += 1
            J = robot.fk_jacobian(q0)[1]
            np.testing.assert_allclose(J[:3] @ x, J[:3] @ ref, atol=1e-9)
            assert 0.5 * x @ H @ x + g @ x <= 0.5 * ref @ H @ ref + g @ ref + 1e-16
    assert n_in >= 25 and n_out >= 20


def test_the_compiled_active_set_solves_the_box_qp_as_osqp_does():
    """box_qp_active_set (the streaming step's solver where a bound binds): on the IK's own QPs
    with the 4 ms step limit binding, and on random positive definite ones with bounds on both
    sides and fixed variables, a feasible point at an objective no higher than OSQP's (to its
    tolerance, 1e-9), the same burr motion within 1 nm on the IK's QPs."""
    from ronaf.compensation.precomp.ik import IKParams, _Osqp, box_qp_active_set, qp_pieces

    robot = Robot()
    prm = IKParams(dt=0.004)
    rng = np.random.default_rng(7)
    q0 = robot.nominal_q.copy()
    X, J = robot.fk_jacobian(q0)
    f = lambda x, H, g: 0.5 * x @ H @ x + g @ x  # noqa: E731
    bound = 0
    for _ in range(40):
        H, g, lb, ub, _, _ = qp_pieces(robot, q0, X[:3, 3] + rng.normal(size=3) * 60e-3, X[:3, 2], robot.nominal_q, prm)
        x, ok = box_qp_active_set(H, g, lb, ub)
        ref = np.clip(_Osqp(robot.nq).solve(H, g, lb, ub), lb, ub)  # OSQP meets its bounds to its tolerance
        assert ok and np.all(x >= lb) and np.all(x <= ub)
        bound += bool(np.any(np.isclose(x, lb) | np.isclose(x, ub)))
        np.testing.assert_allclose(J[:3] @ x, J[:3] @ ref, atol=1e-9)
        assert f(x, H, g) <= f(ref, H, g) + 1e-9 * abs(f(ref, H, g))
    assert bound >= 30  # the step limit binds on most of these
    for k in range(300):
        A = rng.normal(size=(6, 6))
        H = A @ A.T + 1e-3 * np.eye(6)
        g = rng.normal(size=6) * 10.0
        lb, ub = -rng.uniform(0, 1, 6), rng.uniform(0, 1, 6)
        if k % 5 == 0:
            lb[2] = ub[2] = 0.0  # a joint at its limit with no room either way
        x, ok = box_qp_active_set(H, g, lb, ub)
        ref = np.clip(_Osqp(6).solve(H, g, lb, ub), lb, ub)
        assert ok and np.all(x >= lb) and np.all(x <= ub)
        assert f(x, H, g) <= f(ref, H, g) + 1e-7 * (1.0 + abs(f(ref, H, g)))
        np.testing.assert_allclose(x, ref, atol=1e-4)
