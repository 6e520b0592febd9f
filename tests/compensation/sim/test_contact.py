"""The stock-coupled cutting force of the simulated cell (sim.cell.MillingForce), checked against
the closed-form geometry of a ball burr cutting a straight slot."""

import math

import numpy as np
import pytest

from ronaf.compensation.sim.cell import MillingForce
from ronaf.models.errors import RonafValueError
from ronaf.models.milling import BONE, CuttingForceModel, HeightMap

R = 2.25e-3  # burr radius, m
DT = 0.004


def segment_area(r: float, h: float) -> float:
    """Cross-section (m^2) of a ball of radius r sunk h below a flat surface: a circular segment."""
    return r * r * math.acos((r - h) / r) - (r - h) * math.sqrt(2 * r * h - h * h)


def drive(mf: MillingForce, C: np.ndarray, arm, T: float):
    """Run the force source for T (s) with the undeflected burr at arm(t) (m, I = W) on an arm of
    compliance C (3x3, m/N): per period the time, the feed force f, the feed direction u and the
    burr's whole step (zero in the first period); and the last force."""
    F, p_prev, rows = np.zeros(3), None, []
    for k in range(int(T / DT)):
        t = (k + 1) * DT
        X = np.eye(4)
        X[:3, 3] = arm(t)
        F = mf.force_W(t, X[:3, 3] + C @ F, X, C)
        p = X[:3, 3] + C @ F
        mf.moved(t, p)
        rows.append((t, mf.f, mf.u.copy(), np.zeros(3) if p_prev is None else p - p_prev))
        p_prev = p
    t, f, u, steps = (np.array(c) for c in zip(*rows))
    return t, f, u, steps, F


def slot(C: np.ndarray, v: float, depth: float, T: float = 1.5, scale: float = 1.0):
    """Drive the undeflected burr along +x at speed v (m/s), its bottom ``depth`` below the skin, on
    an arm of compliance C (3x3, m/N, I = W); return the force source and the last force and
    deflection."""
    stock = HeightMap.flat(np.array([-5e-3, -5e-3]), np.array([15e-3, 5e-3]))
    mf = MillingForce(stock, np.eye(4), CuttingForceModel(BONE, R, scale), DT)
    F = drive(mf, C, lambda t: (v * t, 0.0, R - depth), T)[-1]
    return mf, F, C @ F


@pytest.mark.parametrize("v", [1e-3, 4e-3])
def test_rigid_arm_meets_the_cutting_model(v):
    """On a rigid arm the force is the planner's model at the slot's exact cross-section."""
    depth = 1e-3
    mf, F, _ = slot(np.zeros((3, 3)), v, depth)
    A = segment_area(R, depth)
    assert mf.A == pytest.approx(A, rel=0.01)  # 0.1 mm grid
    expected = CuttingForceModel(BONE, R).force_I(np.array([A]), np.array([v]), np.array([[1.0, 0, 0]]))[0]
    np.testing.assert_allclose(F, expected, rtol=0.01, atol=0.05)
    assert F[0] < 0 and F[2] > 0  # opposes the feed, pushes the burr out of the bed


def test_compliant_arm_settles_where_force_and_cut_agree():
    """A compliant arm: the axial force lifts the burr, the shallower cut needs less force; the steady
    state is self-consistent (deflection = C F, force = model at the reduced depth and at the feed)."""
    depth, v = 1e-3, 3e-3
    C = np.diag([1 / 17.5e3, 1 / 19.3e3, 1 / 50e3])
    mf, F, d = slot(C, v, depth, T=2.5)
    assert mf.periods == int(2.5 / DT) - 1 and mf.unsettled <= 0.05 * mf.periods  # only the entry's first periods
    rise = d[2]
    assert 0.1e-3 < rise < 0.5e-3
    A = segment_area(R, depth - rise)
    assert mf.A == pytest.approx(A, rel=0.03)
    f = CuttingForceModel(BONE, R).magnitude_parts(np.array([A]), np.array([v]))[0][0]
    assert -F[0] == pytest.approx(f, rel=0.03)
    assert F[2] == pytest.approx(BONE.k_axial * f, rel=0.03)
    # the milled slot is as deep as the deflected burr went, not as deep as commanded
    x, y = mf.stock.coords()
    floor = mf.stock.h[np.argmin(np.abs(x - 2e-3)), np.argmin(np.abs(y))]
    assert floor == pytest.approx(-(depth - rise), abs=0.02e-3)


def _wind_up(C: np.ndarray, v: float = 3e-3, T: float = 1.0):
    """A slot entered at full depth (1 mm) at feed v on an arm of compliance C: per period the feed
    force f, the feed direction u and the burr's whole step (m, I = W)."""
    stock = HeightMap.flat(np.array([-5e-3, -5e-3]), np.array([15e-3, 5e-3]))
    mf = MillingForce(stock, np.eye(4), CuttingForceModel(BONE, R), DT)
    _, f, u, steps, _ = drive(mf, C, lambda t: (v * t, 0.0, R - 1e-3), T)
    return f, u, steps


def test_force_builds_up_with_the_feed_compliance():
    """Along the feed the burr lags while the force winds up: the build-up takes about
    tau = c dF/dv (c the compliance along the feed, dF/dv = e F / v from the model), not one period.
    The arm is stiff along z here, so the axial force does not lift the burr and the slot stays as
    deep as commanded (the one-dimensional build-up the formula describes)."""
    v = 3e-3
    C = np.diag([1 / 17.5e3, 1 / 19.3e3, 1 / 5e6])
    f, _, _ = _wind_up(C, v)
    t63 = (np.argmax(f >= 0.63 * f[-1]) + 1) * DT
    tau = C[0, 0] * BONE.exponent * f[-1] / v
    assert 0.5 * tau < t63 < 2.0 * tau, (t63, tau)


def test_wind_up_on_a_compliant_arm_cuts_along_the_burrs_own_step():
    """The paper's arm (soft along z too): while the force winds up, its axial part lifts the burr,
    so the burr climbs as it cuts. Each period's whole step (the arm's drive plus the change of the
    deflection under the feed and the axial force it ends with) lies along the feed direction the
    force opposes and the engagement is probed along. Solved with the axial force of the period
    before, the step climbed up to 60 degrees off that direction (p95 29 degrees) while the burr was
    taken to cut level. The build-up has no chatter."""
    C = np.diag([1 / 17.5e3, 1 / 19.3e3, 1 / 50e3])
    f, u, steps = _wind_up(C)
    cutting = f > 1.0
    cos = np.einsum("ij,ij->i", steps, u) / np.maximum(np.linalg.norm(steps, axis=1), 1e-15)
    angle = np.degrees(np.arccos(np.clip(cos[cutting], -1.0, 1.0)))
    assert np.median(angle) < 1.0 and np.percentile(angle, 95) < 3.0, (np.median(angle), np.percentile(angle, 95))
    climbing = steps[cutting][:, 2] > 0
    assert climbing[: int(0.2 / DT)].all()  # the first 0.2 s of the cut: the axial force grows, the burr rises
    # winds up without chatter: at most a small overshoot while the rising burr's cut gets shallower
    assert f.max() < 1.03 * f[-1]
    rise = f[: np.argmax(f >= 0.95 * f[-1])]
    assert np.all(np.diff(rise) > 0)


def test_no_stock_no_force_and_bad_parameters():
    stock = HeightMap.flat(np.array([-5e-3, -5e-3]), np.array([5e-3, 5e-3]))
    mf = MillingForce(stock, np.eye(4), CuttingForceModel(BONE, R), DT)
    X = np.eye(4)
    for k in range(20):  # in the air, 1 mm above the skin
        X[:3, 3] = (1e-4 * k, 0.0, R + 1e-3)
        assert np.all(mf.force_W(k * DT, X[:3, 3], X, np.eye(3) * 1e-4) == 0.0)
        mf.moved(k * DT, X[:3, 3])
    assert np.all(stock.h == 0.0)
    with pytest.raises(RonafValueError):
        MillingForce(stock, np.eye(4), CuttingForceModel(BONE, R), 0.0)


def test_arm_backing_off_unloads_the_burr_without_a_jump():
    """At a planned stop the pre-compensated command falls back along the feed while the tool is still
    loaded. The burr stays against the stock and the spring unloads (by the arm's travel over the
    compliance): no sudden loss of the force, no burr springing forward or back."""
    C = np.diag([1 / 17.5e3, 1 / 19.3e3, 1 / 50e3])
    v, depth = 3e-3, 1e-3
    stock = HeightMap.flat(np.array([-5e-3, -5e-3]), np.array([15e-3, 5e-3]))
    mf = MillingForce(stock, np.eye(4), CuttingForceModel(BONE, R), DT)
    F, x_arm, p_prev, f_prev = np.zeros(3), 0.0, None, None
    steps, forces = [], []
    for k in range(int(2.5 / DT)):
        t = (k + 1) * DT
        x_arm += v * DT if t < 2.0 else -1.5e-3 * DT  # cut for 2 s, then back off at 1.5 mm/s
        X = np.eye(4)
        X[:3, 3] = (x_arm, 0.0, R - depth)
        F = mf.force_W(t, X[:3, 3] + C @ F, X, C)
        p = X[:3, 3] + C @ F
        mf.moved(t, p)
        if t > 2.0:
            steps.append(p[0] - p_prev[0])
            forces.append((f_prev, mf.f))
        p_prev, f_prev = p, mf.f
    steps = np.array(steps)
    # no jump: the burr keeps cutting forward, ever slower, while the spring unloads, then follows the
    # arm back once free; never faster than the feed it was cutting at
    assert np.all(np.abs(steps) < 1.05 * v * DT), np.abs(steps).max()
    assert steps[0] > 0 and steps[-1] < 0
    # the unloading: until the spring is free (afterwards the burr, back at its undeflected depth,
    # re-cuts the floor it left higher on the way in, which is real too)
    n_unload = next(i for i, (a, b) in enumerate(forces) if b < 0.5)
    df = np.array([a - b for a, b in forces[:n_unload]])
    c = C[0, 0]
    # the spring gives up the arm's travel plus what the burr still cuts, over the compliance: no sudden drop
    assert len(df) > 10 and np.all(df < 1.05 * DT * (1.5e-3 + v) / c) and np.all(df > 0), (df.max(), df.min())


def test_scalar_feed_force_equals_the_vectorised_one():
    """The cell's per-period scalar form gives the model's force to rounding, including no force
    without engagement and none below zero feed."""
    m = CuttingForceModel(BONE, 2.25e-3, 1.25)
    rng = np.random.default_rng(0)
    A, v = rng.uniform(-1e-6, 6e-6, 2000), rng.uniform(-1e-3, 6e-3, 2000)
    ref = m.magnitude_parts(A, v)[0]
    got = np.array([m.feed_force(a, b) for a, b in zip(A, v)])
    assert np.allclose(got, ref, rtol=1e-14, atol=0.0)
    assert m.feed_force(0.0, 3e-3) == 0.0 and m.feed_force(4e-6, 0.0) == pytest.approx(1.25 * 1.0e3 * 4e-6 / 2.25e-3)


def _tilted_tool_compliance(deg: float) -> np.ndarray:
    """The paper's diagonal tool compliance (17.5 / 19.3 / 86.7 N/mm) with the tool tilted ``deg``
    about y: soft across the tool, stiff along it, so a force along z also deflects along x."""
    a = math.radians(deg)
    Ry = np.array([[math.cos(a), 0, math.sin(a)], [0, 1, 0], [-math.sin(a), 0, math.cos(a)]])
    return Ry @ np.diag([1 / 17.5e3, 1 / 19.3e3, 1 / 86.7e3]) @ Ry.T


@pytest.mark.parametrize("compensate", [False, True])
def test_cross_coupled_plunge_moves_the_burr_along_the_direction_its_force_opposes(compensate):
    """A slow plunge (0.14 mm/s) on an arm whose compliance couples z into x. The burr's whole step
    each period, the arm's drive plus the change of its deflection, lies along the feed direction the
    cutting force opposes. So the deflection that winds up sideways is cut through against the bone,
    and an arm that cancels it (here an oracle: the command minus C times the last force) keeps the
    burr on the vertical, with no sideways force from the bone. Solved with the force of the period
    before instead, the sideways deflection went through the bone for free. The cancelling arm then
    appeared to cut sideways, with about as much lateral force as axial (about 6 N)."""
    C = _tilted_tool_compliance(3.0)
    v = 0.14e-3
    stock = HeightMap.flat(np.array([-5e-3, -5e-3]), np.array([5e-3, 5e-3]))
    mf = MillingForce(stock, np.eye(4), CuttingForceModel(BONE, R), DT)
    F, p_prev, angles, lateral, axial, p = np.zeros(3), None, [], [], [], np.zeros(3)
    for k in range(int(6.0 / DT)):
        t = (k + 1) * DT
        target = np.array([0.0, 0.0, R + 0.05e-3 - v * t])  # touches the skin after about 0.35 s
        X = np.eye(4)
        X[:3, 3] = target - (C @ F if compensate else 0.0)
        F = mf.force_W(t, X[:3, 3] + C @ F, X, C)
        p = X[:3, 3] + C @ F
        mf.moved(t, p)
        if p_prev is not None and mf.f > 1.0:
            step = p - p_prev
            angles.append(math.degrees(math.acos(min(1.0, float(step @ mf.u) / float(np.linalg.norm(step))))))
            lateral.append(math.hypot(F[0], F[1]))
            axial.append(F[2])
        p_prev = p
    angles, lateral, axial = np.array(angles), np.array(lateral), np.array(axial)
    assert len(angles) > 500 and axial[-1] > 5.0  # a real plunge, several newtons deep
    assert np.median(angles) < 0.1, np.median(angles)
    # the force of a plunge pushes back along the tool: sideways only what the lag of the oracle's
    # cancellation and the tilt leave (well below the 1x the inconsistent step gave)
    assert np.max(lateral / axial) < 0.15, np.max(lateral / axial)
    if compensate:
        # the burr went straight down: its sideways position is the cancellation's one-period lag
        assert abs(p[0]) < 2e-6, p
    else:
        # uncompensated, the winding-up z force pushes the burr sideways (c_xz dF_z) and it cuts its
        # way there through the bone, against a sideways force f u_x. With u = (u_x, 0, -1) constant
        # and the step along u, the x and z parts of the step per unit time give
        #   u_x = fdot c_xz / (v + fdot (c_xx - c_zz)),  x = c_xz F_z - c_xx f u_x
        # (the sideways deflection less what the bone's resistance takes back)
        fdot = float(np.polyfit(np.arange(len(axial[-250:])) * DT, axial[-250:], 1)[0])  # N/s over the last second
        c_xx, c_xz, c_zz = C[0, 0], C[0, 2], C[2, 2]
        u_x = fdot * c_xz / (v + fdot * (c_xx - c_zz))
        assert mf.u[0] == pytest.approx(u_x, rel=0.1), (mf.u, u_x)
        x = c_xz * F[2] - c_xx * mf.f * u_x
        assert p[0] == pytest.approx(x, rel=0.1), (p[0], x)


def _plunge_then_slot(plunge: bool, C: np.ndarray, T: float = 2.0):
    """Sink 1 mm into fresh bone at 0.3 mm/s (or start in the cut at once), then feed sideways at
    2 mm/s for T (1.25x force): the periods of the sideways feed in which the loaded burr stepped
    back against its feed direction, how many were loaded, and the feed force at the end."""
    stock = HeightMap.flat(np.array([-6e-3, -6e-3]), np.array([8e-3, 6e-3]))
    mf = MillingForce(stock, np.eye(4), CuttingForceModel(BONE, R, 1.25), DT)
    v_sink, depth, v = 0.3e-3, 1e-3, 2e-3
    T_sink = (depth + 0.05e-3) / v_sink if plunge else 0.0
    arm = lambda t: (0.0, 0.0, R + 0.05e-3 - v_sink * t) if t <= T_sink else (v * (t - T_sink), 0.0, R - depth)  # noqa: E731
    t, f, u, steps, _ = drive(mf, C, arm, T_sink + T)
    loaded = (t > T_sink) & (f > 1.0)
    loaded[0] = False  # no step yet
    back = np.einsum("ij,ij->i", steps[loaded], u[loaded]) < 0.0
    return int(back.sum()), int(loaded.sum()), mf.f


def test_burr_turning_out_of_a_plunge_does_not_step_back_against_its_cut():
    """At the bottom of a plunge the spring holds the plunge's axial force and the arm starts
    sideways at a few micrometres per period. While the feed turns, the axial force grows and lifts
    the burr; in periods where its step cannot lie along a direction it cuts in, the force is at
    most what the spring holds with the burr at rest (more would push it back against its own
    cut). Without that cap 9-10 % of the loaded periods of the turn stepped backward. After the
    turn the slot is cut as if it had been entered sideways."""
    C = np.diag([1 / 17.5e3, 1 / 19.3e3, 1 / 50e3])
    back, loaded, f = _plunge_then_slot(True, C)
    assert loaded > 400 and back <= 0.01 * loaded, (back, loaded)
    _, _, f_slot = _plunge_then_slot(False, C)
    assert f == pytest.approx(f_slot, rel=1e-3)
