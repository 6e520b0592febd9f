"""Force-limited feeds and jerk-limited ruckig timing."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ronaf.models.milling import VERTICAL
from ronaf.planner.feeds import FeedParams
from ronaf.planner.path import CUT, PLUNGE
from ronaf.planner.plan import PathParams, plan_path
from ronaf.planner.timing import TimingParams, time_along
from ronaf.planner.trajectory import time_path
from tests.planner import shapes

TP = TimingParams()
FP = FeedParams()


@pytest.fixture(scope="module")
def disc_traj():
    path, _ = plan_path(shapes.disc().mesh, PathParams())
    return path, time_path(path, 2.25e-3, FP, TP)


def fd_limits_ok(t, s, v_max_profile, p: TimingParams):
    """Finite differences of s(t): |v| <= limit, |a| <= a_max, |j| <= j_max. The discrete
    derivatives of a jerk-limited curve sampled at dt deviate from the continuous ones by at most one
    sample's change of the next derivative: tolerances a: j dt, j: 2 j (a jerk step inside a sample)."""
    dt = p.dt
    v = np.diff(s) / dt
    a = np.diff(v) / dt
    j = np.diff(a) / dt
    assert np.all(np.abs(np.diff(t) - dt) < 1e-12)
    assert np.all(v >= -1e-12)
    assert np.all(v <= v_max_profile + p.a_max * dt + 1e-12)
    assert np.abs(a).max() <= p.a_max + p.j_max * dt + 1e-9
    assert np.abs(j).max() <= 2 * p.j_max + 1e-6


def test_rows_exactly_dt_apart_and_limits(disc_traj):
    path, tr = disc_traj
    np.testing.assert_allclose(tr.t, np.arange(len(tr.t)) * TP.dt, atol=1e-12)
    fd_limits_ok(tr.t, tr.s, max(FP.v_air, FP.v_max), TP)
    assert np.all(tr.v <= tr.feed_limit * (1 + 1e-4) + 1e-9)
    assert abs(tr.v[0]) < 1e-12 and abs(tr.v[-1]) < 1e-12


def test_force_within_limit(disc_traj):
    path, tr = disc_traj
    f = np.linalg.norm(tr.force, axis=1)
    assert f.max() <= FP.force_limit * 1.02
    assert f.max() > 0.5 * FP.force_limit  # the limit is actually binding somewhere
    cutting = tr.kind == CUT
    assert np.median(f[cutting]) > 1.0


def test_follows_polyline(disc_traj):
    """Every trajectory sample lies on the path polyline within the smoothing's own deviation: a
    Gaussian of sigma along a loop of any radius R pulls it in by R (1 - exp(-sigma^2 / 2 R^2)),
    at most 0.45 sigma; a corner of theta <= corner_deg is cut by about theta sigma / sqrt(2 pi)."""
    path, tr = disc_traj
    P = path.points
    a, b = P[:-1], P[1:]
    ab = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-30)
    idx = np.random.default_rng(0).choice(len(tr.t), 400, replace=False)
    for p in tr.position[idx]:
        t = np.clip(np.einsum("ij,ij->i", p - a, ab) / L2, 0, 1)
        d = np.linalg.norm(a + t[:, None] * ab - p, axis=1).min()
        assert d <= 0.5 * TP.path_smoothing


def cartesian_figures(t, P):
    """Largest |v|, |a|, |j| (m/s, m/s^2, m/s^3) of positions P (K, 3) sampled every dt, by finite
    differences, per row (v at the row a step arrives at, a and j centred as well as they go)."""
    dt = t[1] - t[0]
    v = np.linalg.norm(np.diff(P, axis=0), axis=1) / dt
    a = np.linalg.norm(np.diff(P, 2, axis=0), axis=1) / dt**2
    j = np.linalg.norm(np.diff(P, 3, axis=0), axis=1) / dt**3
    return v, a, j


@pytest.fixture(scope="module", params=[pytest.param((f.__name__, dt), marks=[pytest.mark.slow] if f.__name__ == "dummy" else [],
                                                    id=f"{f.__name__}-{dt * 1e3:g}ms")
                                       for f in shapes.ALL for dt in (0.002, 0.004)])
def timed_shape(request):
    name, dt = request.param
    shape = getattr(shapes, name)()
    path, _ = plan_path(shape.mesh, PathParams())
    tp = TimingParams(dt=dt)
    return shape, path, tp, time_path(path, 2.25e-3, FP, tp)


def test_cartesian_velocity_acceleration_and_jerk_within_the_declared_limits(timed_shape):
    """The planned burr centre itself, by finite differences at the plan's dt, keeps v_max in the
    cut (v_air in air moves), |a| within 1.1 a_max and |j| within 1.25 j_max on every test shape
    and the dummy: the path is smoothed between stops and the speed limited by its curvature
    (BUDGET keeps the continuous figures within 1.0 a_max and 1.0 j_max)."""
    shape, path, tp, tr = timed_shape
    v, a, j = cartesian_figures(tr.t, tr.position)
    cut = tr.kind[1:] == CUT
    assert v[cut].max() <= FP.v_max * (1 + 1e-3)
    assert v.max() <= FP.v_air * (1 + 1e-3)
    assert a.max() <= 1.1 * tp.a_max
    assert j.max() <= 1.25 * tp.j_max
    assert a.max() > 0.5 * tp.a_max  # the limits are what shapes the timing, not a path that never moves


def test_the_smoothed_path_is_gouge_free(timed_shape):
    """The timed positions (the smoothed path, every dt) keep the burr inside the shape grown by
    the clearance, as the polyline does (test_path.test_gouge_free, the same exact check)."""
    from tests.planner.test_path import GOUGE_TOL, C, R

    shape, path, tp, tr = timed_shape
    depth = -min(p[0] for p in shape.prisms) if shape.prisms else 2.5e-3
    assert shapes.max_gouge(shape, tr.position, R - C, depth) <= GOUGE_TOL


def test_force_limit_changes_milling_time():
    path, _ = plan_path(shapes.disc().mesh, PathParams())
    slow = time_path(path, 2.25e-3, FeedParams(force_limit=15.0), TP)
    fast = time_path(path, 2.25e-3, FeedParams(force_limit=30.0), TP)
    assert slow.duration > fast.duration
    assert np.linalg.norm(slow.force, axis=1).max() <= 15.0 * 1.02


@settings(max_examples=25, deadline=None)
@given(st.lists(st.floats(0.2e-3, 8e-3), min_size=2, max_size=8), st.floats(2e-3, 30e-3))
def test_random_limit_profiles(levels, length):
    """Piecewise-constant random limits on a straight line: never above a limit, limits respected."""
    s = np.linspace(0, length, 400)
    lim = np.repeat(levels, int(np.ceil(400 / len(levels))))[:400]
    stops = np.zeros(400, bool)
    stops[[0, -1]] = True
    t, s_t, v, a = time_along(s, lim, stops, TP)
    assert abs(s_t[-1] - length) < 1e-9 and abs(v[-1]) < 1e-12
    here = lim[np.clip(np.searchsorted(s, s_t, side="right") - 1, 0, 399)]
    here = np.minimum(here, lim[np.clip(np.searchsorted(s, s_t, side="left"), 0, 399)])
    assert np.all(v <= here * (1 + 1e-4) + 1e-9)
    fd_limits_ok(t, s_t, lim.max(), TP)


def test_turn_radius_of_a_sampled_circle():
    from ronaf.planner.timing import turn_radius

    for R in (0.2e-3, 1e-3, 5e-3):
        phi = np.arange(0, 2 * np.pi, 0.05e-3 / R)
        pts = np.c_[R * np.cos(phi), R * np.sin(phi), np.zeros_like(phi)]
        s = np.r_[0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
        got = turn_radius(pts, s, 0.3e-3)[20:-20]
        np.testing.assert_allclose(got, R, rtol=0.01)
    line = np.c_[np.linspace(0, 5e-3, 50), np.zeros(50), np.zeros(50)]
    assert np.all(np.isinf(turn_radius(line, line[:, 0], 0.3e-3)))


def _turn_rates(tr, k: int = 25) -> np.ndarray:
    """Turn rate (rad/s) of the feed while cutting: the angle between the chords k samples before
    and after each sample, over k periods (chords shorter than 0.05 mm left out)."""
    P = tr.position
    a, b = P[k:-k] - P[:-2 * k], P[2 * k:] - P[k:-k]
    la, lb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
    moving = (la > 0.05e-3) & (lb > 0.05e-3) & (tr.kind[k:-k] == CUT)
    cosang = np.einsum("ij,ij->i", a[moving], b[moving]) / (la[moving] * lb[moving])
    return np.arccos(np.clip(cosang, -1, 1)) / (k * TP.dt)


def test_feed_turns_no_faster_than_turn_rate(disc_traj):
    """On curves the feed direction turns at most turn_rate and the lateral acceleration stays under
    a_max: measured from the timed positions as the turn between the chords 0.1 s before and after
    each sample (slack: the chords cut corners of the 0.1 mm polyline, which itself turns ~3 deg per
    vertex on the rings)."""
    path, tr = disc_traj
    omega = _turn_rates(tr)
    assert len(omega) > 1000
    assert np.percentile(omega, 99) <= 1.15 * TP.turn_rate, np.percentile(omega, [50, 99, 100])
    # without the limit the same path turns much faster somewhere (so the check above can fail); the
    # Cartesian acceleration limit alone also bounds the turn rate (v kappa = a_n / v), so it is
    # raised too
    free = time_path(path, 2.25e-3, FP, TimingParams(turn_rate=1e3, a_max=0.2, j_max=20.0))
    assert np.percentile(_turn_rates(free), 99) > 1.5 * TP.turn_rate
    assert tr.duration > free.duration


def test_predicted_force_turns_smoothly_at_corner_stops(disc_traj):
    """At a corner stop the plain model turns the force from one setpoint to the next (a plunge's
    axial force becomes the next cut's feed force, 3-4 N at once on this bed), and the
    pre-compensated command p - C F would jump with it (about 0.2 mm on the RX90's 17.5 N/mm). Smoothed
    (Gaussian, sigma 20 ms = 5 setpoints), an isolated step of size S changes by at most
    S / (sigma sqrt(2 pi)), about S / 12.5, per setpoint; what remains are the ramps of the timing
    itself (a deceleration into a stop drops the force by under 1 N per setpoint). Away from the
    corners the force is the same: in steady cutting it changes little over 20 ms."""
    path, tr = disc_traj
    plain = time_path(path, 2.25e-3, FP, TimingParams(force_smoothing=0.0))
    np.testing.assert_allclose(plain.t, tr.t)  # the smoothing leaves the timing alone
    step_plain = np.linalg.norm(np.diff(plain.force, axis=0), axis=1)
    step = np.linalg.norm(np.diff(tr.force, axis=0), axis=1)
    assert step_plain.max() > 2.0, step_plain.max()  # the plain force does jump (N per setpoint)
    assert step.max() < 1.0 and step.max() < 0.25 * step_plain.max(), (step.max(), step_plain.max())
    f, f0 = np.linalg.norm(tr.force, axis=1), np.linalg.norm(plain.force, axis=1)
    cutting = (tr.kind == CUT) & (f0 > 2.0)
    assert np.median(np.abs(f[cutting] / f0[cutting] - 1.0)) < 0.02
    assert f.max() <= f0.max() + 1e-9  # smoothing never raises the peak
    with pytest.raises(Exception, match="force_smoothing"):
        TimingParams(force_smoothing=-0.01)


def test_ramps_keep_the_plunge_force_limit_and_rate_of_descent():
    """A ramp (a sideways PLUNGE) is timed under the plunge's force limit, with the force as
    CuttingForceModel.force_I predicts it along the slanted feed, and sinks no faster than a
    vertical plunge (v_plunge_max) while moving up to v_max along the path."""
    path, _ = plan_path(shapes.dummy().mesh, PathParams(entry="ramp"))
    tr = time_path(path, 2.25e-3, FP, TP)
    u = tr.velocity / np.maximum(tr.v, 1e-12)[:, None]
    ramp = (tr.kind == PLUNGE) & (np.abs(u[:, 2]) <= VERTICAL) & (tr.v > 1e-6)  # sinking while moving sideways
    f = np.linalg.norm(tr.force, axis=1)
    assert ramp.sum() > 100 and f[ramp].max() > 0.5 * FP.plunge_force_limit
    assert f[ramp].max() <= FP.plunge_force_limit * 1.02  # the tolerance of test_force_within_limit
    sink = tr.v[ramp] * np.abs(u[ramp, 2])
    assert sink.max() <= FP.v_plunge_max * (1 + 1e-4) + TP.a_max * TP.dt
    assert tr.v[ramp].max() > 1.5 * FP.v_plunge_max  # faster along the path than a plunge sinks
