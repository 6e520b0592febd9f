"""The simulated world's dynamics, each effect on its own with its physical expectation: the joint
loops and the controller's delay, a structural mode, repeatability, thermal growth, a spindle-mounted
marker with the shank's bending and the holder's rotation, the skull yielding in its clamp, the F/T's
anti-alias filter and thermal drift, the tracker's jitter and orientation error, and the cutter's
radius, climb asymmetry and ploughing."""

import math
import tomllib
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from scipy import signal

from ronaf.compensation.sim.cell import ArmEffects, ConstantForce, ForceProfile, MillingForce, SimCell
from ronaf.compensation.sim.contact import ContactMaterial, _probes, milling_period_W
from ronaf.compensation.sim.ftsensor import FTConfig, SimFTSensor, butterworth2_response
from ronaf.compensation.sim.servo import ServoController
from ronaf.compensation.sim.simworld import PRESETS, REALISTIC_DYNAMICS, world_params
from ronaf.compensation.sim.tracker import SimTracker, TrackerConfig
from ronaf.compensation.sim.world import attach_true_force, make_cell, true_radius
from ronaf.models.errors import RonafValueError
from ronaf.models.footprint import tile_max
from ronaf.models.poses import invert_pose, make_pose, rot_x

ROOT = Path(__file__).resolve().parents[3]
QUIET_TRACKER = TrackerConfig(noise_rms=0.0, rot_noise_rms=0.0)
QUIET_FT = FTConfig(force_noise=0.0, torque_noise=0.0, bias_walk=0.0)
ISSUE_KEYS = ("servo_bandwidth_hz", "servo_damping", "controller_delay_cycles", "mode_hz", "mode_damping", "mode_share",
              "repeatability_mm", "marker_mount", "shank_compliance_um_per_n", "tool_rot_compliance_urad_per_n", "runout_mm",
              "burr_radius_error_mm", "climb_ratio", "ploughing_n", "ft_filter_hz", "ft_thermal_drift_n", "ft_thermal_tau_s",
              "arm_thermal_um", "arm_thermal_tau_s", "tracker_latency_ms", "tracker_jitter_ms", "tracker_orientation_mm",
              "head_compliance_um_per_n")


def _cell(effects=ArmEffects(), force=ConstantForce(), **kw) -> SimCell:
    cell = SimCell(effects=effects, force=force, tracker_config=QUIET_TRACKER, ft_config=QUIET_FT, **kw)
    cell.reset(cell.robot.nominal_q)
    return cell


def _run(cell: SimCell, seconds: float):
    return [cell.step(cell.robot.nominal_q) for _ in range(int(round(seconds / cell.dt)))]


def test_every_key_of_the_world_is_taken_and_checked():
    w = world_params({k: v for k, v in REALISTIC_DYNAMICS.items()} | {"burr_radius_error_mm": -0.02})
    assert set(ISSUE_KEYS) <= set(REALISTIC_DYNAMICS) and w.marker_mount == "spindle" and w.burr_radius_error_mm == -0.02
    harsh = world_params({"world": "harsh"})
    assert all(getattr(harsh, k) != getattr(world_params({"world": "ideal"}), k) for k in ISSUE_KEYS
               if k not in ("servo_damping", "mode_damping", "tracker_latency_ms", "ft_filter_hz", "ft_thermal_tau_s",
                            "arm_thermal_tau_s"))
    toml = tomllib.loads((ROOT / "examples" / "world_dynamics.toml").read_text())["sim"]
    assert toml == {"world": "realistic"} | REALISTIC_DYNAMICS  # the example is the documented values
    for bad, word in (({"marker_mount": "wrist"}, "marker_mount"), ({"controller_delay_cycles": 1.5}, "whole number"),
                      ({"mode_share": 0.3, "mode_hz": 0.0}, "mode"), ({"ft_filter_hz": 500.0}, "ft_filter_hz"),
                      ({"burr_radius_error_mm": 2.0}, "burr_radius_error_mm"), ({"climb_ratio": 0.0}, "climb_ratio"),
                      ({"shank_compliance": 1.0}, "unknown keys")):
        with pytest.raises(RonafValueError, match=word):
            world_params(bad)
    assert set(PRESETS) == {"ideal", "realistic", "harsh"}


def test_a_step_settles_with_the_loops_bandwidth_after_the_controllers_delay():
    """Each joint: nothing moves for the delay, then the response of q'' = wn^2 (r - q) + 2 zeta wn
    (r' - q') to the step (ramped over one period), as scipy integrates that transfer function; a
    ramp is followed with no lag but the delay (the velocity feed-forward)."""
    dt, delay, bw, zeta, step = 0.004, 3, 15.0, 0.7, 1e-3
    s = ServoController(dt, np.full(6, 10.0), delay_cycles=delay, bandwidth_hz=bw, damping=zeta)
    s.reset(np.zeros(6))
    q = np.array([s.step(np.full(6, step))[0] for _ in range(60)])
    assert np.all(q[:delay] == 0.0) and q[delay] > 0.0
    wn = 2 * np.pi * bw
    t = np.linspace(0, 60 * dt, 60 * 80 + 1)
    r = np.clip((t - delay * dt) / dt, 0.0, 1.0) * step  # the target ramps over the period the loop first sees it
    _, y, _ = signal.lsim(([2 * zeta * wn, wn**2], [1.0, 2 * zeta * wn, wn**2]), r, t)
    expected = y[80::80]  # at the end of each period
    assert np.abs(q - expected).max() < 1e-3 * step  # exact over each period (lsim's own error aside)
    settled = np.flatnonzero(np.abs(q - step) > 0.02 * step)[-1] * dt
    assert delay * dt + 2.0 / (zeta * wn) < settled < delay * dt + dt + 5.0 / (zeta * wn)  # the 2 % band: ~4 / (zeta wn)
    v = 0.05  # rad/s
    s.reset(np.zeros(6))
    qr = np.array([s.step(np.full(6, v * dt * (k + 1)))[0] for k in range(150)])
    lag = v * dt * (np.arange(150) + 1 - delay) - qr
    assert np.abs(lag[100:]).max() < 1e-3 * v * dt


def test_the_mode_rings_at_its_frequency_and_settles_to_the_static_deflection():
    """A 20 N step on an arm whose mode holds half its compliance: the burr rings at the mode's
    frequency with its damping (log decrement), and ends where the quasi-static arm puts it."""
    F = ForceProfile(np.array([0.0, 0.1, 0.1 + 1e-9, 10.0]), np.array([[0, 0, 0], [0, 0, 0], [20.0, 0, 0], [20.0, 0, 0]]))
    f_hz, zeta = 25.0, 0.02
    ringing = _run(_cell(ArmEffects(mode_hz=f_hz, mode_damping=zeta, mode_share=0.5), F), 2.0)
    static = _run(_cell(ArmEffects(), F), 2.0)
    x = np.array([s.deflection_W[0] for s in ringing])
    x_static = static[-1].deflection_W[0]
    assert x_static > 1e-4 and x[-1] == pytest.approx(x_static, rel=0.01)
    after = x[int(0.1 / 0.004) + 1:] - x_static
    up = np.flatnonzero((after[:-1] < 0) & (after[1:] >= 0))  # upward zero crossings
    f_meas = (len(up) - 1) / ((up[-1] - up[0]) * 0.004)
    assert f_meas == pytest.approx(f_hz * math.sqrt(1 - zeta**2), rel=0.03)
    peaks = [np.abs(after[a:b]).max() for a, b in zip(up[:-1], up[1:])]
    decrement = np.log(peaks[0] / peaks[10]) / 10
    assert decrement == pytest.approx(2 * np.pi * zeta, rel=0.3)


def test_repeatability_wanders_within_its_band():
    """The burr of an arm standing still wanders by the repeatability: three standard deviations
    per axis the +-RP it is given (120 correlation times: the SD within +-30 %), and slowly."""
    cell = _cell(ArmEffects(repeatability=0.02e-3, repeatability_tau=0.5))
    p = np.array([s.X_WT_actual[:3, 3] for s in _run(cell, 60.0)])
    sd = p.std(axis=0)
    assert np.all(np.abs(sd / (0.02e-3 / 3) - 1) < 0.3), sd
    d = p - p.mean(axis=0)
    assert (d[1:] * d[:-1]).sum() / (d * d).sum() > 0.95  # a wander, not white noise


def _burr_seen(cell: SimCell, steps) -> np.ndarray:
    """The burr centre (W) as the tracked tool marker puts it, from the last tool frame."""
    X_OM = [f.X_OB for s in steps for f in s.tracker if f.body == "tool" and f.X_OB is not None][-1]
    return (cell.X_WO @ X_OM @ invert_pose(cell.X_TM))[:3, 3]


def test_a_spindle_mounted_marker_reads_the_spindle_not_the_ball():
    """10 N across the tool: the ball deflects by the shank's compliance more than the spindle; a
    marker on the spindle misses exactly that, a marker on the burr sees the ball."""
    F = ConstantForce((10.0, 0.0, 0.0))  # the tool axis is vertical at the milling pose
    for on_spindle in (True, False):
        cell = _cell(ArmEffects(marker_on_spindle=on_spindle, shank_compliance=9e-6), F)
        steps = _run(cell, 0.3)
        miss = steps[-1].X_WT_actual[:3, 3] - _burr_seen(cell, steps)
        if on_spindle:
            np.testing.assert_allclose(miss, [9e-6 * 10.0, 0.0, 0.0], atol=1e-7)
        else:
            assert np.linalg.norm(miss) < 1e-8


def test_the_holder_turns_under_the_force_and_tilts_the_burr():
    """The holder's rotation rot_c |F| about F x axis tilts the burr's frame by that angle and moves
    the ball by it times the shank's length."""
    F = ConstantForce((10.0, 0.0, 0.0))
    tilted = _run(_cell(ArmEffects(holder_rot_compliance=1e-4, shank_length=0.04), F), 0.1)[-1].X_WT_actual
    plain = _run(_cell(ArmEffects(), F), 0.1)[-1].X_WT_actual
    R = plain[:3, :3].T @ tilted[:3, :3]
    assert math.acos(min((np.trace(R) - 1) / 2, 1.0)) == pytest.approx(1e-4 * 10.0, rel=1e-3)
    np.testing.assert_allclose(tilted[:3, 3] - plain[:3, 3], [1e-4 * 0.04 * 10.0, 0, 0], atol=1e-8)


def test_the_skull_yields_in_its_clamp_and_the_drb_sees_it():
    """10 N down on the bone moves the skull, and the patient reference on it, by the clamp's
    compliance (the burr bears +F, the bone -F)."""
    F = ConstantForce((0.0, 0.0, 10.0))
    seen = {}
    for c in (0.0, 2e-6):
        cell = _cell(ArmEffects(head_compliance=c), F)
        steps = _run(cell, 0.2)
        seen[c] = [(cell.X_WO @ f.X_OB)[:3, 3] for s in steps for f in s.tracker if f.body == "patient"][-1]
    np.testing.assert_allclose(seen[2e-6] - seen[0.0], [0.0, 0.0, -2e-6 * 10.0], atol=1e-9)


def test_the_arm_grows_as_it_warms():
    cell = _cell(ArmEffects(thermal_growth=50e-6, thermal_tau=2.0))
    ref = _cell(ArmEffects())
    grown = _run(cell, 2.0)[-1].X_WT_actual[:3, 3] - _run(ref, 2.0)[-1].X_WT_actual[:3, 3]
    assert np.linalg.norm(grown) == pytest.approx(50e-6 * (1 - math.exp(-1.0)), rel=0.01)


def test_the_ft_filter_removes_the_spindles_alias_and_passes_the_force():
    """483 Hz vibration of 1 N RMS sampled at 1 kHz: without the filter it is all there (aliased to
    17 Hz at the controller's 250 Hz); through a 125 Hz Butterworth it is cut to the filter's gain
    there (0.067), and a steady force passes unchanged."""
    rms = {}
    for fc in (0.0, 125.0):
        ft = SimFTSensor(FTConfig(vibration_rms=1.0, filter_hz=fc, force_noise=0.0, torque_noise=0.0, bias_walk=0.0), seed=2)
        w = np.zeros(6)
        w[2] = 5.0
        x = np.array([ft.sample(0.001 * (k + 1), w).wrench_S[:3] for k in range(4000)])[1000::4]  # at 250 Hz
        assert x[:, 2].mean() == pytest.approx(5.0, abs=0.05)
        rms[fc] = np.sqrt(((x - x.mean(axis=0)) ** 2).sum(axis=1).mean())
    gain = butterworth2_response(125.0, 483.0)[0]
    assert gain == pytest.approx(0.067, abs=0.002)
    assert rms[0.0] == pytest.approx(1.0, rel=0.2) and rms[125.0] < 2 * gain + 0.02


def test_the_ft_tare_drifts_as_the_spindle_warms():
    ft = SimFTSensor(FTConfig(thermal_drift=0.3, thermal_tau=600.0, force_noise=0.0, torque_noise=0.0, bias_walk=0.0), seed=1)
    drift = ft.sample(600.0, np.zeros(6)).wrench_S[:3]
    assert np.linalg.norm(drift) == pytest.approx(0.3 * (1 - math.exp(-1.0)), abs=0.02)  # quantised to 63/4000 N


def test_the_trackers_frames_come_late_by_a_jitter_and_their_stamps_are_off_by_another():
    period, latency, jitter = 1 / 60, 0.015, 1e-3
    tr = SimTracker(TrackerConfig(latency=latency, jitter=jitter, noise_rms=0.0, rot_noise_rms=0.0), seed=4)
    X = make_pose(np.eye(3), np.array([0.0, 0.0, -1.5]))
    late, stamp_err = [], []
    for k in range(1, 60001):  # 60 s at 1 kHz
        for f in tr.step(k * 1e-3, {"tool": X}):
            late.append(k * 1e-3 - f.frame * period)
            stamp_err.append(f.t_capture - f.frame * period)
    late, stamp_err = np.array(late), np.array(stamp_err)
    assert len(late) > 3500 and late.min() >= latency - 1e-9
    assert (late - latency).mean() == pytest.approx(jitter * math.sqrt(2 / math.pi) + 0.5e-3, rel=0.25)  # + half a step
    assert stamp_err.std() == pytest.approx(jitter, rel=0.15) and abs(stamp_err.mean()) < 0.2 * jitter


def test_the_trackers_error_follows_the_markers_angle_to_the_cameras():
    tr = SimTracker(TrackerConfig(orientation_error=0.1e-3, noise_rms=0.0, rot_noise_rms=0.0))
    p = np.array([0.0, 0.0, 1.5])
    facing = make_pose(rot_x(np.pi), p)  # the marker's z toward the cameras at the origin
    assert np.linalg.norm(tr.measure(facing)[:3, 3] - p) < 1e-12
    turned = make_pose(rot_x(np.pi + np.pi / 4), p)
    assert np.linalg.norm(tr.measure(turned)[:3, 3] - p) == pytest.approx(0.1e-3, rel=1e-6)


def test_the_burr_cuts_with_its_true_radius():
    """A ball of the nominal radius plus its error and runout: the stock under its centre is cut to
    that depth (the scoring's grid stays the nominal one)."""
    w = world_params({"burr_radius_error_mm": 0.02, "runout_mm": 0.01})
    r = true_radius(w, 2.25e-3)
    assert r == pytest.approx(2.28e-3)
    plan = SimpleNamespace(p_I=np.array([[0.0, 0.0, -1e-3], [1e-3, 0.0, -1e-3]]), dt=0.004)
    cell = make_cell(w, np.eye(4))
    stock = attach_true_force(cell, plan, cell.X_WD0, w, "bone", 2.25e-3)
    assert isinstance(cell.force, MillingForce) and cell.force.record[0]["tool_radius"] == pytest.approx(r)
    cell.force.moved(0.0, np.array([0.0, 0.0, -1e-3]))
    assert stock.h.min() == pytest.approx(-1e-3 - r, abs=0.01e-3)


def _stock(bone):
    """Bone at z <= 0 where ``bone(x, y)`` (m) holds, cut away elsewhere; h[i, j] at x0 + res i, y0 + res j."""
    res, n = 0.05e-3, 160
    c = -4e-3 + res * np.arange(n)
    x, y = np.meshgrid(c, c, indexing="ij")
    return np.ascontiguousarray(np.where(bone(x, y), 0.0, -6e-3)), -4e-3, -4e-3, res


def _side_stock(left: bool):
    """Bone on one side (+y: the left of a feed along +x), cut away on the other."""
    return _stock((lambda x, y: y > 0.5e-3) if left else (lambda x, y: y < -0.55e-3))


def _material(climb=1.0, plough=0.0) -> ContactMaterial:
    return ContactMaterial(5e6, 3e-3, 0.6, 1.4, 1e3, 1.0, 2.25e-3, 5e-5, 0.3, 0.0, 1.5e-3, 1.0, 1e-3, 1.0, climb, plough)


def test_the_wall_pushes_harder_in_climb_than_in_conventional_milling():
    """The same side engagement, mirrored: bone left of the feed is cut climbing (the spindle
    clockwise seen from above) and pushes climb_ratio times as hard across the feed."""
    u, p = np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.0, -1e-3])
    push = {}
    for left in (True, False):
        h, x0, y0, res = _side_stock(left)
        ones = np.ones_like(h)
        _, _, rv = _probes(h, tile_max(h), ones, np.full_like(h, -1.0), x0, y0, res, p, u, 0.1e-3, _material(climb=1.5))
        push[left] = rv
    assert push[True][1] < 0 < push[False][1]  # away from the bone
    assert abs(push[True][1]) / abs(push[False][1]) == pytest.approx(1.5, rel=0.02)


def test_the_edge_ploughs_at_any_feed_while_engaged():
    """The ploughing force adds plough sqrt(A / (pi r^2 / 2)) against the feed to the cutting law's
    force, for the same engagement, whatever the feed."""
    h, x0, y0, res = _stock(lambda x, y: x > 0.5e-3)  # bone ahead of a feed along +x
    ones, inner = np.ones_like(h), np.full_like(h, -1.0)
    n = np.array([0.0, 0.0, -1e-3])
    F = {}
    for plough in (0.0, 2.0):
        F[plough], _, u, f, A, _ = milling_period_W(h, tile_max(h), ones, inner, x0, y0, res, np.eye(4), n, n, n, False,
                                                     np.zeros((3, 3)), False, np.array([1.0, 0.0, 0.0]), 0.0, n,
                                                     _material(plough=plough), 0.004, 0.1e-3, 1.0, 8)
        assert A > 0
    fp = 2.0 * math.sqrt(min(A / (0.5 * math.pi * 2.25e-3**2), 1.0))
    np.testing.assert_allclose(F[2.0] - F[0.0], -fp * u, atol=1e-9)
