"""The compiled hot-path kernels against their numpy / Pinocchio references.

Tolerances: the kernels do the same arithmetic in a different order, so they agree to rounding
(1e-12 on metre-scale poses and Jacobians, relative 1e-9 on compliances of ~1e-5 m/N and on
QP pieces whose entries span 1e-6..1)."""

import numpy as np
import pytest

from ronaf.compensation.online.envelope import min_sq_distance
from ronaf.compensation.online.force import nearest_index
from ronaf.compensation.precomp.ik import IKParams, box_qp_interior, box_qp_interior_kernel, errors_at, qp_pieces_at
from ronaf.models.poses import blend_pose, invert_pose, make_pose, point_in, relative_pose, rot_x, rot_y, rot_z
from ronaf.models.robot import Robot
from ronaf.models.stiffness import JointStiffness


@pytest.fixture(scope="module")
def robot():
    return Robot()


def random_qs(robot, n, seed=0):
    lo, hi = robot.q_bounds
    return np.random.default_rng(seed).uniform(lo, hi, size=(n, robot.nq))


def test_chain_kinematics_match_pinocchio(robot):
    assert robot.chain is not None  # the RX90 is a revolute-z chain: the kernel is used
    worst = 0.0
    for q in random_qs(robot, 300):
        for a, b in zip(robot.fk_sensor_jacobian(q), robot.fk_sensor_jacobian_pinocchio(q)):
            worst = max(worst, float(np.abs(a - b).max()))
    assert worst < 1e-12
    # and the Jacobian is the derivative of the burr position (a check independent of Pinocchio)
    q = robot.nominal_q
    _, J = robot.fk_jacobian(q)
    h = 1e-7
    for j in range(6):
        dq = np.zeros(6)
        dq[j] = h
        dp = (robot.X_WT(q + dq)[:3, 3] - robot.X_WT(q - dq)[:3, 3]) / (2 * h)
        assert np.allclose(dp, J[:3, j], atol=1e-8)


def test_non_chain_urdf_falls_back_to_pinocchio(tmp_path):
    urdf = tmp_path / "two.urdf"
    urdf.write_text("""<?xml version="1.0"?>
<robot name="two">
  <link name="base_link"/>
  <joint name="j1" type="revolute"><parent link="base_link"/><child link="l1"/>
    <origin xyz="0 0 0.3" rpy="0 0 0"/><axis xyz="0 1 0"/><limit lower="-2" upper="2" velocity="3" effort="50"/></joint>
  <link name="l1"><inertial><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
  <joint name="j2" type="revolute"><parent link="l1"/><child link="l2"/>
    <origin xyz="0.4 0 0" rpy="0 0 0"/><axis xyz="0 0 1"/><limit lower="-2" upper="2" velocity="3" effort="50"/></joint>
  <link name="l2"><inertial><mass value="1"/><inertia ixx="0.01" ixy="0" ixz="0" iyy="0.01" iyz="0" izz="0.01"/></inertial></link>
</robot>
""")
    r = Robot(urdf=urdf, flange_frame="l2")
    assert r.chain is None  # joint 1 turns about y: Pinocchio does the kinematics
    q = np.array([0.3, -0.7])
    X_WT, J = r.fk_jacobian(q)
    assert J.shape == (6, 2)
    h = 1e-7
    for j in range(2):  # the fallback's Jacobian is the derivative of its burr position
        dq = np.zeros(2)
        dq[j] = h
        dp = (r.X_WT(q + dq)[:3, 3] - r.X_WT(q - dq)[:3, 3]) / (2 * h)
        assert np.allclose(dp, J[:3, j], atol=1e-8)
    # and the tool sits where the geometry puts it: sensor_to_tip from the flange's sensor frame
    assert np.linalg.norm(X_WT[:3, 3] - r.X_WS(q)[:3, 3]) == pytest.approx(r.tool.sensor_to_tip, abs=1e-12)


def test_nan_joints_are_refused_before_the_kernel(robot):
    from ronaf.models.errors import RonafValueError

    with pytest.raises(RonafValueError, match="NaN"):
        robot.fk_jacobian(np.array([0.0, np.nan, 0, 0, 0, 0]))


def test_joint_compliance_matches_its_formula(robot):
    model = JointStiffness()
    for q in random_qs(robot, 50, seed=1):
        X, J = robot.fk_jacobian(q)
        R, Jv = X[:3, :3], J[:3]
        ref = (Jv * model.inv_kq) @ Jv.T + R @ model.C_tool @ R.T
        assert np.allclose(model.compliance_from_fk(X, J), ref, rtol=1e-9, atol=1e-15)


def test_qp_pieces_match_the_numpy_formulation(robot):
    prm = IKParams(dt=0.004)
    rng = np.random.default_rng(2)
    q_ref = robot.nominal_q
    for q in random_qs(robot, 50, seed=3):
        X, J = robot.fk_jacobian(q)
        target = X[:3, 3] + rng.normal(scale=1e-3, size=3)
        z_t = rng.normal(size=3)
        z_t /= np.linalg.norm(z_t)
        H, g, lb, ub, e_p, e_a = qp_pieces_at(robot, q, X, J, target, z_t, q_ref, prm)
        r_ep, r_ea, Jp, Ja = errors_at(X, J, target, z_t)
        A = np.vstack((Jp * np.sqrt(prm.w_position), Ja * np.sqrt(prm.w_axis)))
        e = np.concatenate((r_ep * np.sqrt(prm.w_position), r_ea * np.sqrt(prm.w_axis)))
        H_ref = 2 * A.T @ A + 2 * (prm.w_posture + prm.damping) * np.eye(6)
        g_ref = -2 * (A.T @ e + prm.w_posture * (q_ref - q))
        lo, hi = robot.q_bounds
        step = robot.v_max * prm.dt
        ub_ref = np.minimum(hi - prm.limit_margin - q, step)
        lb_ref = np.minimum(np.maximum(lo + prm.limit_margin - q, -step), ub_ref)
        assert np.allclose(H, H_ref, rtol=1e-9, atol=1e-15) and np.allclose(g, g_ref, rtol=1e-9, atol=1e-15)
        assert np.allclose(lb, lb_ref, atol=1e-15) and np.allclose(ub, ub_ref, atol=1e-15)
        assert np.allclose(e_p, r_ep, atol=1e-15) and np.allclose(e_a, r_ea, atol=1e-15)


def test_box_qp_interior_is_the_unconstrained_minimiser_or_nothing():
    rng = np.random.default_rng(4)
    B = rng.normal(size=(6, 6))
    H = B @ B.T + 0.1 * np.eye(6)
    g = rng.normal(size=6)
    x_ref = np.linalg.solve(H, -g)
    x = box_qp_interior(H, g, x_ref - 1.0, x_ref + 1.0)
    assert x is not None and np.allclose(x, x_ref, rtol=1e-10, atol=1e-12)
    lb = x_ref - 1.0
    lb[2] = x_ref[2] + 1e-6  # a bound that the minimiser violates
    assert box_qp_interior(H, g, lb, x_ref + 1.0) is None
    # an indefinite H has no minimiser: refused, so the caller's QP solver decides
    x, ok = box_qp_interior_kernel(H - 10 * np.eye(6) * np.abs(np.linalg.eigvalsh(H)).max(), g, lb - 10, lb + 10)
    assert not ok


def test_pose_kernels_match_numpy():
    X_OA = make_pose(rot_z(0.3) @ rot_x(-0.2), np.array([0.1, -0.4, 1.2]))
    X_OB = make_pose(rot_y(1.1) @ rot_z(-0.5), np.array([-0.3, 0.2, 0.9]))
    X_BC = make_pose(rot_x(0.7), np.array([0.01, 0.02, 0.13]))
    assert np.allclose(relative_pose(X_OA, X_OB), invert_pose(X_OA) @ X_OB, atol=1e-15)
    assert np.allclose(point_in(X_OA, X_OB, X_BC), (X_OA @ X_OB @ X_BC)[:3, 3], atol=1e-15)
    # blending two nearby poses: a rotation again, between the two
    X_near = X_OA @ make_pose(rot_z(1e-3), np.array([1e-4, 0, 0]))
    M = blend_pose(X_OA, X_near, 0.5)
    assert np.allclose(M[:3, :3].T @ M[:3, :3], np.eye(3), atol=1e-14)
    mid = X_OA @ make_pose(rot_z(0.5e-3), np.array([0.5e-4, 0, 0]))
    assert np.allclose(M, mid, atol=1e-9)


def test_distance_and_index_kernels():
    rng = np.random.default_rng(5)
    P = rng.normal(size=(100, 3))
    p = rng.normal(size=3)
    d2 = ((P - p) ** 2).sum(axis=1)
    assert min_sq_distance(P, p, 10, 30) == pytest.approx(d2[10:30].min(), rel=1e-14)
    assert min_sq_distance(P, p, -20, 500) == pytest.approx(d2.min(), rel=1e-14)  # the window is clipped to P
    assert min_sq_distance(P, p, 200, 300) == np.inf
    t = np.array([-np.inf, -np.inf, 0.1, 0.2, 0.35])
    assert nearest_index(t, 0.26) == 3 and nearest_index(t, -5.0) == 2


def _ball_reference(h, x0, y0, res, c, r):
    """The height-map ball cut in plain numpy (what models.milling.ball_cut compiles)."""
    nx, ny = h.shape
    x = x0 + res * np.arange(nx) - c[0]
    y = y0 + res * np.arange(ny) - c[1]
    d2 = x[:, None] ** 2 + y[None, :] ** 2
    inside = d2 < r * r
    zb = c[2] - np.sqrt(np.where(inside, r * r - d2, 0.0))
    new = np.where(inside, np.minimum(h, zb), h)
    return float((h - new).sum()) * res * res, new


def test_ball_cut_matches_the_numpy_reference():
    from ronaf.models.milling import HeightMap

    rng = np.random.default_rng(6)
    hm = HeightMap.flat((-5e-3, -5e-3), (5e-3, 5e-3), 0.1e-3)
    hm.h[:] = rng.uniform(-0.5e-3, 0.0, hm.h.shape)
    r = 2.25e-3
    for c in ([0.0, 0.0, 1e-3], [4.9e-3, -4.0e-3, 0.5e-3], [-7e-3, 0.0, 0.0], [1e-3, 2e-3, 3e-3]):
        c = np.array(c)
        vol_ref, new_ref = _ball_reference(hm.h, hm.x0, hm.y0, hm.res, c, r)
        assert hm.ball_volume(c, r) == pytest.approx(vol_ref, rel=1e-12, abs=1e-20)
        assert hm.cut_ball(c, r) == pytest.approx(vol_ref, rel=1e-12, abs=1e-20)
        np.testing.assert_allclose(hm.h, new_ref, rtol=0, atol=1e-15)  # the same heights to rounding (1e-15 m)
    # a ball at 1 mm depth, fully inside a flat stock, removes a spherical cap's volume to grid accuracy
    flat = HeightMap.flat((-5e-3, -5e-3), (5e-3, 5e-3), 0.05e-3)
    depth = 1e-3
    cap = np.pi * depth**2 * (3 * r - depth) / 3
    assert flat.ball_volume(np.array([0.0, 0.0, r - depth]), r) == pytest.approx(cap, rel=0.01)


def test_secular_direction_solves_the_step_equation():
    from ronaf.compensation.sim.contact import secular_direction

    rng = np.random.default_rng(7)
    u_old = np.array([0.0, 0.0, -1.0])
    solved = 0
    for _ in range(200):
        B = rng.normal(size=(3, 3))
        Cf = 1e-5 * (B @ B.T)  # m: compliance times force, PSD
        b = rng.normal(scale=1e-4, size=3)
        u = secular_direction(Cf, b, u_old)
        assert np.linalg.norm(u) == pytest.approx(1.0, abs=1e-12)
        if u is u_old or np.array_equal(u, u_old):
            continue
        solved += 1
        lam_u = b - Cf @ u  # must be lambda u with lambda >= 0
        lam = float(lam_u @ u)
        assert lam >= -1e-12 and np.linalg.norm(lam_u - lam * u) < 1e-9 * max(np.linalg.norm(b), 1e-12)
    assert solved > 100
    # a step shorter than the deflection it would carry has no solution: the old direction is kept
    assert np.array_equal(secular_direction(1e-3 * np.eye(3), np.array([1e-5, 0, 0]), u_old), u_old)


def test_sensor_kernels_match_numpy():
    """The F/T reading (wrench at the sensor, bias walk, vibration, noise, clipping, quantisation) and
    the tracker's noisy pose against the same arithmetic in numpy."""
    from ronaf.compensation.sim.ftsensor import FT_DTYPE, ft_sample, wrench_in_S
    from ronaf.compensation.sim.tracker import noisy_pose
    from ronaf.models.poses import rotvec_to_R

    rng = np.random.default_rng(4)
    for _ in range(50):
        X_WS = make_pose(rot_z(rng.uniform(-3, 3)) @ rot_x(rng.uniform(-3, 3)), rng.normal(0, 0.5, 3))
        p_WT = rng.normal(0, 0.5, 3)
        F_W = rng.normal(0, 30.0, 3)  # now and then beyond the 63 N range
        z, zv = rng.standard_normal(9), rng.standard_normal(3)
        sd, rg = np.array([0.03] * 3 + [0.002] * 3), np.array([63.0] * 3 + [5.0] * 3)
        res = rg / 4000
        rec = np.zeros(1, FT_DTYPE)
        s = rec[0]
        s["noise_sd"], s["range"], s["res"], s["bias_walk"] = sd, rg, res, 0.01
        s["bias"] = bias = rng.normal(0, 0.5, 6)
        s["t_last"], s["has_last"], s["vib_t"] = 0.1, True, 0.1
        s["vib_on"], s["vib_dir"], s["vib_phase"], s["vib_hz"] = True, rng.normal(0, 1.0, 3), rng.uniform(0, 6, 3), 483.0
        t = 0.104
        R = X_WS[:3, :3]
        w = np.concatenate([R.T @ F_W, np.cross(R.T @ (p_WT - X_WS[:3, 3]), R.T @ F_W)])  # r x f about S's origin
        np.testing.assert_allclose(wrench_in_S(F_W, X_WS, p_WT), w, atol=1e-12)
        b_ref = bias.copy()
        b_ref[:3] += 0.01 * np.sqrt(0.004) * z[:3]
        phase = s["vib_phase"] + 0.5 * np.sqrt(0.004) * zv
        vib = np.concatenate([s["vib_dir"] * np.sin(2 * np.pi * 483.0 * t + phase), np.zeros(3)])
        m = w + b_ref + vib + sd * z[3:]
        ref = np.round(np.clip(m, -rg, rg) / res) * res
        out, over = ft_sample(rec[0], t, w, z, zv)
        np.testing.assert_allclose(out, ref, atol=1e-12)
        np.testing.assert_allclose(rec[0]["bias"], b_ref, atol=1e-15)  # the bias walked in place
        assert over == bool(np.any(np.abs(m) > rg)) and rec[0]["counter"] == 1
        X = make_pose(rot_y(rng.uniform(-3, 3)) @ rot_z(rng.uniform(-3, 3)), rng.normal(0, 1, 3))
        dp, dw = rng.normal(0, 1e-4, 3), rng.normal(0, 1e-3, 3)
        np.testing.assert_allclose(noisy_pose(X, dp, dw), make_pose(rotvec_to_R(dw) @ X[:3, :3], X[:3, 3] + dp), atol=1e-14)
    np.testing.assert_allclose(noisy_pose(X, dp, np.zeros(3)), make_pose(X[:3, :3], X[:3, 3] + dp), atol=1e-15)


def test_milling_period_in_W_is_the_period_in_I():
    """milling_period_W: the same period as milling_period on the burr, compliance and force mapped
    between W and I by X_WI."""
    from ronaf.compensation.sim.contact import ContactMaterial, milling_period, milling_period_W
    from ronaf.models.footprint import ball_cut, tile_max

    rng = np.random.default_rng(5)
    res, x0, y0 = 1e-4, -4e-3, -4e-3
    mat = ContactMaterial(5e6, 3e-3, 0.6, 1.4, 1e3, 1.2, 2.25e-3, 5e-5)
    X_WI = make_pose(rot_z(0.7) @ rot_x(0.2), np.array([0.5, 0.1, 0.3]))
    R, o = X_WI[:3, :3], X_WI[:3, 3]
    for _ in range(20):
        n_I = np.array([rng.uniform(-1e-3, 1e-3), rng.uniform(-1e-3, 1e-3), 1.5e-3])
        last_I = n_I - rng.normal(0, 10e-6, 3)
        p_I = n_I + rng.normal(0, 20e-6, 3)
        p_act = last_I + rng.normal(0, 5e-6, 3)
        h = np.zeros((80, 80))  # fresh bone, a slot milled along +x up to where the burr was
        for x in np.linspace(-3e-3, p_act[0], 60):
            ball_cut(h, x0, y0, res, x, p_act[1], p_act[2], 2.25e-3, True)
        C_I = np.diag([5e-5, 5e-5, 1.2e-5])
        u0 = np.array([1.0, 0.0, 0.0])
        rho, zin = np.ones_like(h), np.full_like(h, -1.0)
        u, f, A, ok, rv = milling_period(h, tile_max(h), rho, zin, x0, y0, res, n_I, p_I, p_act, True, C_I,
                                         True, u0, 2.0, n_I - last_I,
                                         mat, 0.004, 1e-4, 1.0, 4)
        assert not rv.any()  # no radial part in this material
        F_W, n_out, u2, f2, A2, ok2 = milling_period_W(h, tile_max(h), rho, zin, x0, y0, res, X_WI, R @ n_I + o,
                                                       R @ p_I + o, p_act, True,
                                                       R @ C_I @ R.T, True, u0, 2.0, last_I, mat, 0.004, 1e-4, 1.0, 4)
        np.testing.assert_allclose(n_out, n_I, atol=1e-15)
        np.testing.assert_allclose(u2, u, atol=1e-9)
        assert abs(f2 - f) <= 1e-9 * max(f, 1.0) and abs(A2 - A) <= 1e-15 and ok2 == ok
        F_I = (-u + np.array([0.0, 0.0, mat.k_axial * max(1 - u[2] ** 2, 0.0)])) * f if A > 1e-12 else np.zeros(3)
        np.testing.assert_allclose(F_W, R @ F_I, atol=1e-9)
        assert A > 0 and f > 0  # the burr cuts


def test_streaming_ik_step_is_the_ik_step(robot):
    """DifferentialIK.stream_step (FK, QP and its interior solution in one compiled call) gives the
    same q as step, with and without an active bound."""
    from ronaf.compensation.precomp.ik import DifferentialIK

    ik = DifferentialIK(robot)
    for q in random_qs(robot, 20, seed=6):
        X = robot.X_WT(q)
        for d in (np.array([1e-4, -2e-4, 5e-5]), np.array([0.05, 0.02, -0.03])):  # small, and beyond the step limit
            target = X[:3, 3] + d
            np.testing.assert_allclose(ik.stream_step(q, target, X[:3, 2]), ik.step(q, target, X[:3, 2])[0], atol=1e-12)


def limit_rate(current, desired, max_rate, dt, release_factor=1.0):
    """current moved toward desired by at most max_rate dt (Euclidean), release_factor times more
    where the correction shrinks: the rate limit of the force correction in numpy."""
    d = desired - current
    n = float(np.sqrt(d @ d))
    step = max_rate * dt * (release_factor if float(desired @ desired) < float(current @ current) else 1.0)
    return desired.copy() if n <= step else current + d * (step / n)


def _force_correction_reference(p_I, p_cmd_rows, F_rows, u_rows, k, w, R_WI, t_WI, C, F_meas, F_pred_f, corr_force,
                                corr_tracker, a, slow, fresh_running, min_sq, b_fast, b_slow, learnt, mode, along_min,
                                max_step, release_factor, kappa=1.0, lateral_gain=0.0, corr_lateral=None):
    """The corrector's force correction written out in numpy, as Corrector.step had it in Python."""
    num, den, snum, sden, fs, fss = learnt
    p_plan = (1 - w) * p_I[k] + w * p_I[k + 1]
    p_cmd = (1 - w) * p_cmd_rows[k] + w * p_cmd_rows[k + 1]
    F_pred = (1 - w) * F_rows[k] + w * F_rows[k + 1]
    Ff = F_pred_f + a * (F_pred - F_pred_f)
    p_plan_W = R_WI @ p_plan + t_WI
    n2 = float(Ff @ Ff) * slow * slow
    if fresh_running and n2 > min_sq:
        m = float(F_meas @ Ff) * slow
        num += b_fast * (m - num)
        den += b_fast * (n2 - den)
        fs = min(max(num / den, 0.5), 2.0)
        snum += b_slow * (m - snum)
        sden += b_slow * (n2 - sden)
        fss = min(max(snum / sden, 0.5), 2.0)
    cf = corr_force.copy()
    if mode == 1:
        lead = -(slow * fs) * (C @ F_pred)
        along = min(fs, fss) if along_min else fs
        if along < fs:
            u = u_rows[k]
            lead = lead - ((1.0 - along / fs) * float(lead @ u)) * u
        cf = slow * (p_plan_W - p_cmd) + lead
        if lateral_gain > 0:
            wv = np.cross(R_WI[:, 2], u_rows[k])
            if fresh_running and np.linalg.norm(wv) >= 0.1:
                wv = wv / np.linalg.norm(wv)
                corr_lateral = limit_rate(corr_lateral, -lateral_gain * (C @ ((F_meas @ wv) * wv)), max_step, 1.0, release_factor)
            cf = cf + corr_lateral
    elif mode == 2 and fresh_running:
        desired = (p_plan_W - p_cmd) - kappa * (C @ F_meas)
        u = u_rows[k]
        desired = desired - (desired @ u) * u
        cf = limit_rate(corr_force, desired, max_step, 1.0, release_factor)
    unload = (1.0 - slow) * (p_plan_W - p_cmd) if mode != 2 else np.zeros(3)
    return Ff, p_cmd, F_pred, cf, unload, cf + corr_tracker, num, den, snum, sden, fs, fss, corr_lateral


def test_force_correction_matches_the_numpy_reference():
    from ronaf.compensation.online.force import ForceGains, LearntScale, PlanRows, force_correction

    rng = np.random.default_rng(4)
    n = 6
    p_I, p_cmd, F = rng.normal(0, 1e-3, (n, 3)), rng.normal(0, 1e-3, (n, 3)), rng.normal(0, 10.0, (n, 3))
    u = rng.normal(size=(n - 1, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    u[2] = 0.0  # where the plan stands still
    R = rot_z(0.3) @ rot_x(0.2)
    A = rng.normal(size=(3, 3))
    C = 1e-5 * (A @ A.T + np.eye(3))
    for trial in range(60):
        mode, k = trial % 3, trial % (n - 1)
        args = (p_I, p_cmd, F, u, k, rng.uniform(), R, rng.normal(0, 0.5, 3), C, rng.normal(0, 10, 3), rng.normal(0, 10, 3),
                rng.normal(0, 1e-4, 3), rng.normal(0, 1e-4, 3), 0.1, rng.uniform(0.2, 1.0), bool(trial % 4), 1.0, 0.02, 0.004)
        learnt = tuple(rng.uniform(0.5, 50.0, 4)) + tuple(rng.uniform(0.5, 2.0, 2))
        tail = (mode, bool(trial % 5), rng.uniform(1e-6, 1e-4), 3.0, rng.uniform(0.3, 1.0), rng.uniform(0.0, 1.0))
        lateral = rng.normal(0, 2e-5, 3)
        p_I_, p_cmd_, F_, u_, k_, w_, R_, t_, C_, F_meas, F_pred_f, corr_force, corr_tracker = args[:13]
        a, slow, fresh, min_sq, b_fast, b_slow = args[13:]
        gains = ForceGains(a, min_sq, b_fast, b_slow, *tail)
        got = force_correction(PlanRows(p_I_, p_cmd_, F_, u_, R_, t_), k_, w_, C_, F_meas, F_pred_f, corr_force, corr_tracker,
                               slow, fresh, gains, LearntScale(*learnt), lateral.copy())
        got = got[:6] + tuple(got[6]) + (got[7],)
        ref = _force_correction_reference(*args, learnt, *tail, corr_lateral=lateral.copy())
        for g, r_ in zip(got, ref):
            np.testing.assert_allclose(g, r_, rtol=1e-12, atol=1e-18)


# ----------------------------------------------------------------------------- where the kernels are cached
def test_private_cache_dir_is_this_users_and_closed_to_others(tmp_path):
    import os
    import stat

    from ronaf.models.jit import private_cache_dir

    if not hasattr(os, "getuid"):
        pytest.skip("no user ids on this system")
    d = private_cache_dir(str(tmp_path / "a"))  # a missing base is created
    assert d is not None and os.path.isdir(d) and stat.S_IMODE(os.stat(d).st_mode) == 0o700
    assert private_cache_dir(str(tmp_path / "a")) == d  # the same one again
    (tmp_path / "b" / f"ronaf-numba-{os.getuid()}").mkdir(parents=True)
    os.chmod(tmp_path / "b" / f"ronaf-numba-{os.getuid()}", 0o777)  # others could plant cache files (code) in it
    assert private_cache_dir(str(tmp_path / "b")) is None
    (tmp_path / "c").mkdir()
    os.symlink(d, tmp_path / "c" / f"ronaf-numba-{os.getuid()}")  # a link, even to a good directory, is refused
    assert private_cache_dir(str(tmp_path / "c")) is None


def _kernel_in_fresh_process(tmp_path, home: str):
    """Import a kernel module in a new interpreter with HOME at ``home``, no NUMBA_CACHE_DIR and the
    temporary directory in tmp_path, and run one kernel."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {k: v for k, v in os.environ.items() if k not in ("NUMBA_CACHE_DIR", "XDG_CACHE_HOME")}
    env |= {"HOME": home, "TMPDIR": str(tmp_path), "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    code = ("import numpy as np; from ronaf.compensation.online.force import nearest_index; "
            "print(nearest_index(np.array([0.0, 0.25, 0.5, 0.75]), 0.6))")
    return subprocess.run([sys.executable, "-W", "always", "-c", code], env=env, capture_output=True, text=True, timeout=300)


@pytest.mark.slow
def test_kernels_cache_in_a_private_directory_where_the_user_has_no_home(tmp_path):
    """A service account without a home (HOME where no directory can be made): the kernels are
    cached in the user's private directory under TMPDIR, named by ronaf's sources, and a second
    process finds them there."""
    import os

    from ronaf.models.jit import source_hash

    if not hasattr(os, "getuid"):
        pytest.skip("no user ids on this system")
    (tmp_path / "home").write_text("a file, not a directory")
    for _ in range(2):
        r = _kernel_in_fresh_process(tmp_path, str(tmp_path / "home" / "user"))
        assert r.returncode == 0 and r.stdout.strip() == "2", r.stderr
        assert "RuntimeWarning" not in r.stderr, r.stderr
    d = tmp_path / f"ronaf-numba-{os.getuid()}" / f"numba-{source_hash()}"
    assert list(d.rglob("*nearest_index*.nbi")) and list(d.rglob("*nearest_index*.nbc")), sorted(map(str, d.rglob("*")))


@pytest.mark.slow
def test_kernels_run_uncached_with_a_warning_where_nothing_is_writable(tmp_path):
    """No home and no usable private directory (something else sits where it would be): compiled
    in the process, with one warning that says what to set."""
    import os

    if not hasattr(os, "getuid"):
        pytest.skip("no user ids on this system")
    (tmp_path / "home").write_text("a file, not a directory")
    (tmp_path / f"ronaf-numba-{os.getuid()}").write_text("not a directory either")
    r = _kernel_in_fresh_process(tmp_path, str(tmp_path / "home" / "user"))
    assert r.returncode == 0 and r.stdout.strip() == "2", r.stderr
    assert r.stderr.count("RuntimeWarning") == 1 and "NUMBA_CACHE_DIR" in r.stderr, r.stderr


def test_the_cache_is_named_by_every_source_a_kernel_is_made_of(tmp_path):
    """A kernel calling another module's kernel keeps it compiled in; numba only watches a kernel's
    own file. The cache directory is named by a hash of every source the kernels are made of (the
    modules with kernels and what they import at import time), so a change there starts a fresh one;
    the command line and the streamer are not among them."""
    import shutil
    from pathlib import Path

    from ronaf.models.jit import source_hash

    root = Path(__file__).resolve().parents[2]
    copy = tmp_path / "ronaf"
    for d in ("models", "planner", "compensation"):
        shutil.copytree(root / d, copy / d, ignore=shutil.ignore_patterns("__pycache__"))
    assert source_hash(copy) == source_hash(root)
    same = source_hash(root)
    for f in (copy / "compensation" / "cli" / "main.py", copy / "compensation" / "service" / "streamer.py"):
        f.write_text(f.read_text() + "\n# an edit\n")  # the command line; the streamer (imported only inside functions)
        assert source_hash(copy) == same
    for f in (copy / "compensation" / "sim" / "contact.py", copy / "compensation" / "online" / "messages.py"):
        f.write_text(f.read_text() + "\n# an edit\n")  # a kernel's module, a module a kernel's module imports
        assert source_hash(copy) != same
        same = source_hash(copy)


def test_four_balls_in_one_pass_are_four_balls():
    """ball_removals4: the same removals as four calls of ball_removal, weighted and not, where the
    balls overlap, where one lies off the grid and where one is above the bone."""
    from ronaf.models.footprint import ball_removal, ball_removals4
    from ronaf.models.milling import HeightMap

    rng = np.random.default_rng(9)
    hm = HeightMap.flat((-5e-3, -5e-3), (5e-3, 5e-3), 0.1e-3)
    hm.h[:] = rng.uniform(-1.5e-3, 0.0, hm.h.shape)
    rho, zin = rng.uniform(0.8, 1.2, hm.h.shape), np.full(hm.h.shape, -1.2e-3)
    r = 2.25e-3
    for C in (np.array([[0.0, 0.0, 1e-3], [1e-4, 0.0, 1e-3], [0.0, 1e-4, 1e-3], [0.0, -1e-4, 1e-3]]),
              np.array([[4.9e-3, -4.0e-3, 0.5e-3], [-7e-3, 0.0, 0.0], [1e-3, 2e-3, 3e-3], [0.0, 0.0, -0.5e-3]])):
        for weighted in (False, True):
            got = ball_removals4(hm.h, rho, zin, hm.x0, hm.y0, hm.res, C, r, weighted, 0.5e-3, 0.55, 0.3e-3, 0.02)
            ref = [ball_removal(hm.h, rho, zin, hm.x0, hm.y0, hm.res, *c, r, False, weighted,
                                0.5e-3, 0.55, 0.3e-3, 0.02) for c in C]
            np.testing.assert_allclose(got, ref, rtol=1e-12, atol=1e-22)


def test_lowering_the_stock_is_the_ball_cut():
    """ball_lower (the simulated cut's commit) leaves the height map as ball_cut's commit does."""
    from ronaf.models.footprint import ball_lower
    from ronaf.models.milling import HeightMap

    rng = np.random.default_rng(11)
    a = HeightMap.flat((-5e-3, -5e-3), (5e-3, 5e-3), 0.1e-3)
    a.h[:] = rng.uniform(-1.0e-3, 0.0, a.h.shape)
    b = a.copy()
    for c in rng.uniform([-6e-3, -6e-3, -0.5e-3], [6e-3, 6e-3, 3e-3], (40, 3)):
        a.cut_ball(c, 2.25e-3)
        ball_lower(b.h, b.x0, b.y0, b.res, *c, 2.25e-3)
        np.testing.assert_array_equal(a.h, b.h)


def test_the_tiled_kernels_skip_only_what_no_ball_reaches():
    """tiled_removal / tiled_removals4 / tiled_lower (the blocks a ball cannot reach skipped): the
    plain kernels' removals and cuts, on a pocket milled by a path (where most blocks are skipped) and
    on random stock, with balls off the grid and above the bone; the tile grid they keep stays the
    highest cell of each block; ball_path (tiled) cuts as ball_cut does one ball after another."""
    from ronaf.models.footprint import (
        ball_cut,
        ball_removal,
        ball_removals4,
        tile_max,
        tiled_lower,
        tiled_removal,
        tiled_removals4,
    )
    from ronaf.models.milling import HeightMap

    rng = np.random.default_rng(13)
    r = 2.25e-3
    t = np.linspace(0.0, 4 * np.pi, 1500)
    path = np.c_[(1e-3 + 2e-3 * t / t[-1]) * np.cos(t), (1e-3 + 2e-3 * t / t[-1]) * np.sin(t), np.full(t.size, r - 0.8e-3)]
    pocket = HeightMap.over(path, r)
    plain = pocket.copy()
    vols = pocket.cut_path(path, r)
    ref = [ball_cut(plain.h, plain.x0, plain.y0, plain.res, *c, r, True) for c in path]
    np.testing.assert_allclose(vols, ref, rtol=1e-9, atol=1e-22)
    np.testing.assert_array_equal(pocket.h, plain.h)
    rough = HeightMap.flat((-5e-3, -5e-3), (5e-3, 5e-3), 0.1e-3)
    rough.h[:] = rng.uniform(-1.5e-3, 0.0, rough.h.shape)
    for hm in (pocket, rough):
        rho, zin = rng.uniform(0.8, 1.2, hm.h.shape), np.full(hm.h.shape, -1.2e-3)
        tm = tile_max(hm.h)
        for _ in range(60):
            c = rng.uniform([-6e-3, -6e-3, -1e-3], [6e-3, 6e-3, 3e-3])
            C = c + rng.normal(0.0, 1e-4, (4, 3))
            for weighted in (False, True):
                args = (rho, zin, hm.x0, hm.y0, hm.res)
                np.testing.assert_allclose(tiled_removals4(hm.h, tm, *args, C, r, weighted, 0.5e-3, 0.55, 0.3e-3, 0.02),
                                           ball_removals4(hm.h, *args, C, r, weighted, 0.5e-3, 0.55, 0.3e-3, 0.02),
                                           rtol=1e-9, atol=1e-22)
                assert tiled_removal(hm.h, tm, *args, *c, r, False, weighted, 0.5e-3, 0.55, 0.3e-3, 0.02) == pytest.approx(
                    ball_removal(hm.h, *args, *c, r, False, weighted, 0.5e-3, 0.55, 0.3e-3, 0.02), rel=1e-9, abs=1e-22)
        b = hm.copy()
        for c in rng.uniform([-6e-3, -6e-3, -0.5e-3], [6e-3, 6e-3, 3e-3], (40, 3)):
            ball_cut(hm.h, hm.x0, hm.y0, hm.res, *c, r, True)
            tiled_lower(b.h, tm, b.x0, b.y0, b.res, *c, r)
            np.testing.assert_array_equal(hm.h, b.h)
        np.testing.assert_array_equal(tm, tile_max(b.h))


def test_a_ball_skips_only_the_shadow_of_the_ball_before():
    """tiled_lower after a ball (its shadow skipped) and ball_path_lower / HeightMap.lower_path (each
    ball after the one before it) leave the stock exactly as ball_cut does ball by ball: along a
    jittered spiral, on plunges and retracts straight down and up, on the same centre twice, on jumps
    longer than the ball and across the grid's edge."""
    from ronaf.models.footprint import ball_cut, tile_max, tiled_lower
    from ronaf.models.milling import HeightMap

    rng = np.random.default_rng(17)
    r = 2.25e-3
    t = np.linspace(0.0, 6 * np.pi, 1200)
    spiral = np.c_[(0.5e-3 + 3e-3 * t / t[-1]) * np.cos(t), (0.5e-3 + 3e-3 * t / t[-1]) * np.sin(t), np.full(t.size, r - 1e-3)]
    spiral += rng.normal(0.0, 2e-5, spiral.shape)
    plunge = np.c_[np.full(30, 1e-3), np.full(30, -1e-3), np.linspace(r + 0.5e-3, r - 1.5e-3, 30)]
    path = np.vstack([plunge, spiral, spiral[-1], plunge[::-1], rng.uniform([-7e-3, -7e-3, 0.0], [7e-3, 7e-3, 3e-3], (40, 3))])
    stock = HeightMap.flat((-6e-3, -6e-3), (6e-3, 6e-3), 0.1e-3)
    stock.h[:] = rng.uniform(-0.3e-3, 0.0, stock.h.shape)
    plain, lowered, pairwise = stock.copy(), stock.copy(), stock.copy()
    for c in path:
        ball_cut(plain.h, plain.x0, plain.y0, plain.res, *c, r, True)
    lowered.lower_path(path, r)
    np.testing.assert_array_equal(lowered.h, plain.h)
    tm = tile_max(pairwise.h)
    tiled_lower(pairwise.h, tm, pairwise.x0, pairwise.y0, pairwise.res, *path[0], r)
    for p, c in zip(path[:-1], path[1:]):
        tiled_lower(pairwise.h, tm, pairwise.x0, pairwise.y0, pairwise.res, *c, r, *p, True)
    np.testing.assert_array_equal(pairwise.h, plain.h)
    np.testing.assert_array_equal(tm, tile_max(pairwise.h))


def test_a_kernels_result_does_not_depend_on_its_arguments_layout():
    """The same stock in a contiguous array and in a strided view (numba compiles another
    specialisation for it, which a process may or may not have compiled before): bit-identical
    removals, weighted and not, one ball and four, plain and tiled. What makes the same seed give the
    same figures whatever the kernel cache holds (``models.jit.EXACT_FASTMATH``)."""
    from ronaf.models.footprint import ball_removal, ball_removals4, tile_max, tiled_removal, tiled_removals4

    rng = np.random.default_rng(21)
    h = rng.uniform(-1.5e-3, 0.0, (100, 100))
    rho, zin = rng.uniform(0.8, 1.2, h.shape), np.full(h.shape, -1.2e-3)

    def strided(a: np.ndarray) -> np.ndarray:
        big = np.zeros((a.shape[0], 2 * a.shape[1]))
        big[:, ::2] = a
        return big[:, ::2]

    hs, rs, zs = strided(h), strided(rho), strided(zin)
    assert not hs.flags.c_contiguous
    tm = tile_max(h)
    for _ in range(30):
        c = rng.uniform([-4e-3, -4e-3, -1e-3], [4e-3, 4e-3, 2e-3])
        C = c + rng.normal(0.0, 1e-4, (4, 3))
        for weighted in (False, True):
            rest = (-5e-3, -5e-3, 0.1e-3)
            mat = (0.5e-3, 0.55, 0.3e-3, 0.02)
            assert ball_removal(h, rho, zin, *rest, *c, 2.25e-3, False, weighted, *mat) == \
                ball_removal(hs, rs, zs, *rest, *c, 2.25e-3, False, weighted, *mat)
            assert ball_removals4(h, rho, zin, *rest, C, 2.25e-3, weighted, *mat) == \
                ball_removals4(hs, rs, zs, *rest, C, 2.25e-3, weighted, *mat)
            assert tiled_removal(h, tm, rho, zin, *rest, *c, 2.25e-3, False, weighted, *mat) == \
                tiled_removal(hs, tm, rs, zs, *rest, *c, 2.25e-3, False, weighted, *mat)
            assert tiled_removals4(h, tm, rho, zin, *rest, C, 2.25e-3, weighted, *mat) == \
                tiled_removals4(hs, tm, rs, zs, *rest, C, 2.25e-3, weighted, *mat)


def test_fast_math_that_reorders_sums_is_refused():
    """models.jit.njit refuses the fast-math flags that let a sum's order depend on vectorisation."""
    from ronaf.models.jit import EXACT_FASTMATH, njit

    for bad in (True, {"reassoc"}, {"nnan", "contract"}, {"fast"}):
        with pytest.raises(ValueError, match="fastmath"):
            njit(cache=False, fastmath=bad)
    njit(cache=False, fastmath=EXACT_FASTMATH)(lambda x: x + 1.0)(1.0)
