"""The simulated world's truth: presets, the true arm, its compliance, the bone, the sensors' errors."""

import numpy as np
import pytest

from ronaf.compensation.sim.simworld import PRESETS, world_params
from ronaf.compensation.sim.truearm import TrueArm, TrueCompliance
from ronaf.models.errors import RonafValueError
from ronaf.models.robot import Robot


@pytest.fixture(scope="module")
def robot():
    return Robot()


def test_presets_and_overrides():
    w = world_params({})
    assert w.world == "realistic" and w.tracker_abs_mm == 0.25 and not w.shares_ronaf_models
    ideal = world_params({"world": "ideal", "force_scale": 1.3})
    assert ideal.force_scale == 1.3 and ideal.fle_mm == 0 and ideal.shares_ronaf_models
    assert world_params({"world": "harsh"}).backlash_urad > w.backlash_urad
    assert world_params({"seeds": [1, 2]}).seed == 0  # the dry run's list, not the world's
    assert set(PRESETS) == {"ideal", "realistic", "harsh"}
    for bad, word in (({"wrld": "ideal"}, "unknown keys"), ({"world": "moon"}, "known worlds"),
                      ({"fle_mm": -1}, "fle_mm"), ({"speed_exponent": 1.5}, "speed_exponent"), ({"seed": 1.5}, "seed")):
        with pytest.raises(RonafValueError, match=word):
            world_params(bad)


def test_true_arm_misses_nominal_kinematics_by_a_fraction_of_a_millimetre_to_about_one(robot):
    """An uncalibrated arm: nominal and true FK 0.1-1.5 mm apart over the workspace around the
    milling pose (industrial arms: about 0.5-1 mm absolute accuracy); the errors are the same for the
    same seed and differ between seeds."""
    p = world_params({"world": "realistic"})
    qs = robot.nominal_q + np.deg2rad(np.random.default_rng(9).uniform(-30, 30, (100, 6)))
    medians = []
    for seed in range(4):
        arm = TrueArm.from_world(p, robot, np.random.default_rng(seed))
        e = np.array([np.linalg.norm(arm.X_WT(q)[:3, 3] - robot.X_WT(q)[:3, 3]) for q in qs])
        assert 0.1e-3 < np.median(e) < 1.5e-3 and e.max() < 3e-3, (seed, np.median(e), e.max())
        medians.append(np.median(e))
    again = TrueArm.from_world(p, robot, np.random.default_rng(0))
    np.testing.assert_array_equal(again.X_WT(qs[0]), TrueArm.from_world(p, robot, np.random.default_rng(0)).X_WT(qs[0]))
    assert len(set(np.round(medians, 6))) == 4
    exact = TrueArm.from_world(world_params({"world": "ideal"}), robot, np.random.default_rng(0))
    np.testing.assert_allclose(exact.X_WT(qs[0]), robot.X_WT(qs[0]), atol=1e-12)


def test_true_compliance_is_the_joint_space_deflection_with_backlash(robot):
    """The secant compliance reproduces, for its force, the deflection written out in joint space:
    each joint turns tau / k + b tanh(tau / tau_b), plus the tool's full 3x3; it is symmetric,
    positive definite and load dependent (the backlash)."""
    tc = TrueCompliance.from_world(world_params({"world": "realistic", "seed": 2}), np.random.default_rng(2))
    X_WT, J = robot.fk_jacobian(robot.nominal_q)
    R = X_WT[:3, :3]
    for F in (np.array([3.0, 0.0, 1.0]), np.array([-20.0, 10.0, 25.0])):
        tau = J[:3].T @ F
        dtheta = tau * tc.inv_kq + tc.backlash * np.tanh(tau / tc.tau_b)
        expected = J[:3] @ dtheta + R @ tc.C_tool @ R.T @ F
        np.testing.assert_allclose(tc.deflection(X_WT, J, F), expected, rtol=1e-12, atol=1e-15)
        C = tc.compliance_under(X_WT, J, F)
        assert np.allclose(C, C.T) and np.linalg.eigvalsh(C).min() > 0
    small, large = (tc.compliance_under(X_WT, J, f * np.array([1.0, 0.0, 0.0])) for f in (2.0, 30.0))
    # lost motion weighs more at small loads: along the tool axis, where the joints carry most of the
    # compliance, 1.29x at 2 N over 30 N
    assert small[2, 2] > 1.15 * large[2, 2], (small[2, 2], large[2, 2])
    assert abs(tc.C_tool[0, 2]) > 0.1 * np.sqrt(tc.C_tool[0, 0] * tc.C_tool[2, 2])  # coupled x-z


def test_ideal_compliance_is_the_scaled_joint_model(robot):
    """The ideal world keeps the earlier truth (a scalar times ronaf's joint model), for comparison."""
    from ronaf.models.stiffness import JointStiffness, Scaled

    tc = TrueCompliance.from_world(world_params({"world": "ideal"}), np.random.default_rng(0))
    for q in (robot.nominal_q, robot.nominal_q + 0.2):
        X, J = robot.fk_jacobian(q)
        np.testing.assert_allclose(tc.compliance_under(X, J, np.array([5.0, 1.0, 9.0])),
                                   Scaled(JointStiffness(), 1.1).compliance_from_fk(X, J), rtol=1e-12)


def test_layered_bone_weights_the_engagement():
    """ball_weighted: with uniform density it is ball_cut's volume; a ball wholly in the diploe
    counts rho_canc of it; the density grid has mean 1 and the asked-for RMS."""
    from ronaf.compensation.sim.bone import density_grid
    from ronaf.compensation.sim.contact import ball_weighted
    from ronaf.models.footprint import ball_cut
    from ronaf.models.milling import HeightMap

    hm = HeightMap.flat(np.array([-5e-3, -5e-3]), np.array([5e-3, 5e-3]))
    ones, deep_inside = np.ones_like(hm.h), np.full_like(hm.h, -1.0)
    r = 2.25e-3
    shallow = ball_cut(hm.h, hm.x0, hm.y0, hm.res, 0.0, 0.0, 1.5e-3, r, False)
    assert ball_weighted(hm.h, ones, deep_inside, hm.x0, hm.y0, hm.res, 0.0,
                         0.0, 1.5e-3, r, 1.5e-3, 1.0) == pytest.approx(shallow, rel=1e-12)
    hm.h[:] = -2e-3  # the cortex milled away already: only diploe below
    deep = ball_cut(hm.h, hm.x0, hm.y0, hm.res, 0.0, 0.0, -1e-3, r, False)
    assert ball_weighted(hm.h, ones, deep_inside, hm.x0, hm.y0, hm.res, 0.0,
                         0.0, -1e-3, r, 1.5e-3, 0.55) == pytest.approx(0.55 * deep, rel=1e-12)
    big = HeightMap.flat(np.array([-30e-3, -30e-3]), np.array([30e-3, 30e-3]))
    g = density_grid(big, world_params({"density_variation": 0.1}), np.random.default_rng(1))
    assert abs(g.mean() - 1.0) < 0.03 and 0.07 < g.std() < 0.13
    assert density_grid(big, world_params({"world": "ideal"}), np.random.default_rng(1)) is None


def test_the_skull_has_an_inside():
    """Under the bed the inner table counts as cortex and the soft tissue below it almost nothing; a
    thin spot raises the inner surface to its depth with a transition about a millimetre wide; the
    truth's penetration is how far the ball reaches below it."""
    from ronaf.compensation.sim.bone import inner_surface_grid, penetration
    from ronaf.compensation.sim.contact import ball_weighted
    from ronaf.models.footprint import ball_cut
    from ronaf.models.milling import HeightMap

    w = world_params({"thin_spots": [[2.0, 0.0, 1.5, 3.0]], "skull_depth_mm": 6.0, "inner_cortex_mm": 1.0})
    hm = HeightMap.flat(np.array([-5e-3, -5e-3]), np.array([5e-3, 5e-3]))
    zin = inner_surface_grid(hm, w)
    x, y = hm.coords()
    i = lambda v: int(round((v - hm.x0) / hm.res))  # noqa: E731
    assert zin[i(2e-3), i(0.0)] == pytest.approx(-3e-3) and zin[i(-3e-3), i(0.0)] == pytest.approx(-6e-3)
    assert zin[i(2e-3 + 1.5e-3 + 0.5e-3), i(0.0)] == pytest.approx(-6e-3)  # the transition ends half a mm out
    assert -6e-3 < zin[i(2e-3 + 1.5e-3), i(0.0)] < -3e-3
    r, ones = 2.25e-3, np.ones_like(hm.h)
    hm.h[:] = -5.5e-3  # milled down into the inner table far from the spot: a ball there cuts cortex
    vol = ball_cut(hm.h, hm.x0, hm.y0, hm.res, -2.5e-3, 0.0, -5.6e-3 + r, r, False)
    assert ball_weighted(hm.h, ones, zin, hm.x0, hm.y0, hm.res, -2.5e-3, 0.0, -5.6e-3 + r, r, 1.5e-3, 0.55, 1e-3, 0.02) \
        == pytest.approx(vol, rel=1e-9)
    # over the thin spot the same cut is in soft tissue: 2 % of it
    vol = ball_cut(hm.h, hm.x0, hm.y0, hm.res, 2e-3, 0.0, -5.6e-3 + r, r, False)
    soft = ball_weighted(hm.h, ones, zin, hm.x0, hm.y0, hm.res, 2e-3, 0.0, -5.6e-3 + r, r, 1.5e-3, 0.55, 1e-3, 0.02)
    assert soft == pytest.approx(0.02 * vol, rel=1e-9)
    pen = penetration(zin, hm.x0, hm.y0, hm.res, np.array([[2e-3, 0.0, -3.2e-3 + r], [-2.5e-3, 0.0, -5.6e-3 + r]]), r)
    assert pen[0] == pytest.approx(0.2e-3, abs=1e-9) and pen[1] == pytest.approx(-0.4e-3, abs=0.02e-3)
    with pytest.raises(RonafValueError, match="thin_spots"):
        world_params({"thin_spots": [[1.0, 2.0, -1.0, 3.0]]})


def test_radial_force_pushes_the_burr_away_from_the_wall():
    """A burr cutting along +x with bone only on its left (+y) feels a force toward -y; with the
    bone on both sides (a slot in fresh bone) none."""
    from ronaf.compensation.sim.contact import ContactMaterial, _probes
    from ronaf.models.footprint import tile_max
    from ronaf.models.milling import HeightMap

    mat = ContactMaterial(5e6, 3e-3, 0.7, 1.7, 1e3, 1.0, 2.25e-3, 5e-5, 0.3, 0.0, 1.5e-3, 1.0)
    hm = HeightMap.flat(np.array([-6e-3, -6e-3]), np.array([6e-3, 6e-3]))
    x, y = hm.coords()
    hm.h[:, y < 0.5e-3] = -3e-3  # the right side (-y) already milled down
    p, u = np.array([0.0, 0.0, 1.0e-3]), np.array([1.0, 0.0, 0.0])
    rv = _probes(hm.h, tile_max(hm.h), np.ones_like(hm.h), np.full_like(hm.h, -1.0), hm.x0, hm.y0, hm.res, p, u, 0.1e-3, mat)[2]
    assert rv[1] < -0.1 and abs(rv[0]) < 1e-12 and abs(rv[2]) < 1e-12 and np.linalg.norm(rv) <= 0.3 + 1e-12
    fresh = HeightMap.flat(np.array([-6e-3, -6e-3]), np.array([6e-3, 6e-3]))
    assert np.linalg.norm(_probes(fresh.h, tile_max(fresh.h), np.ones_like(fresh.h), np.full_like(fresh.h, -1.0), fresh.x0,
                                  fresh.y0, fresh.res, p, u, 0.1e-3, mat)[2]) < 0.02


def test_ft_vibration_and_tracker_occlusions():
    """The F/T at rest reads the spindle's vibration (its RMS as set, zero mean); the tool marker is
    hidden for about rate x length of the time, the patient's DRB never."""
    from ronaf.compensation.sim.ftsensor import FTConfig, SimFTSensor
    from ronaf.compensation.sim.tracker import SimTracker, TrackerConfig

    ft = SimFTSensor(FTConfig(vibration_rms=1.0, force_noise=0.0, bias_walk=0.0), np.random.default_rng(3))
    f = np.array([ft.sample(k * 1e-3, np.zeros(6)).wrench_S[:3] for k in range(20000)])
    assert np.linalg.norm(f.mean(axis=0)) < 0.1
    assert np.sqrt(np.mean(np.sum(f**2, axis=1))) == pytest.approx(1.0, rel=0.1)
    tr = SimTracker(TrackerConfig(occlusion_rate=0.1, occlusion_s=0.5), np.random.default_rng(4))
    seen = {"tool": 0, "patient": 0}
    n = 0
    for k in range(1, 60 * 600):
        for fr in tr.step(k / 60.0, {"tool": np.eye(4), "patient": np.eye(4)}):
            seen[fr.body] += fr.X_OB is None
            n += fr.body == "tool"
    hidden = seen["tool"] / n
    assert 0.02 < hidden < 0.09, hidden  # rate 0.1/s x 0.5 s: ~5 % of the frames
    assert seen["patient"] == 0
