import numpy as np
import pytest

from ronaf.compensation.sim.cell import SimCell
from ronaf.compensation.sim.ftsensor import FTConfig, SimFTSensor, wrench_at_sensor
from ronaf.compensation.sim.servo import ServoController
from ronaf.compensation.sim.tracker import SimTracker, TrackerConfig
from ronaf.models.errors import RonafValueError
from ronaf.models.robot import make_pose


def test_tracker_noise_matches_setting():
    cfg = TrackerConfig(rate_hz=60, noise_rms=0.05e-3, latency=0.02)
    tr = SimTracker(cfg, seed=3)
    X = make_pose(np.eye(3), np.array([0.1, 0.2, -1.0]))
    got = []
    t = 0.0
    while len(got) < 3000:
        t += 0.004
        got += tr.step(t, {"tool": X})
    err = np.array([f.X_OB[:3, 3] - X[:3, 3] for f in got])
    rms = np.sqrt((err**2).sum(axis=1).mean())
    # 3000 samples of a chi distribution with 3 dof: relative std of the RMS ~ 1/sqrt(2*3*3000)
    assert abs(rms - 0.05e-3) < 0.05 * 0.05e-3
    assert np.abs(err.mean(axis=0)).max() < 5 * 0.05e-3 / np.sqrt(3 * 3000)
    frames = np.array([f.frame for f in got])
    assert np.all(np.diff(frames) == 1)
    lat = np.array([f.t_available - f.t_capture for f in got])
    np.testing.assert_allclose(lat, 0.02)
    dt_cap = np.diff([f.t_capture for f in got])
    np.testing.assert_allclose(dt_cap, 1 / 60, rtol=1e-9)


def test_tracker_absolute_error_and_dropouts():
    cfg = TrackerConfig(noise_rms=0.0, rot_noise_rms=0.0, absolute_error=0.35e-3, dropout=0.2)
    tr = SimTracker(cfg, seed=4)
    pts = np.random.default_rng(0).uniform(-0.5, 0.5, (4000, 3))
    e = np.array([tr.field_error(p) for p in pts])
    assert abs(np.sqrt((e**2).sum(1).mean()) - 0.35e-3) < 0.1 * 0.35e-3
    frames = []
    t = 0.0
    for _ in range(3000):
        t += 0.004
        frames += tr.step(t, {"b": np.eye(4)})
    lost = np.mean([f.X_OB is None for f in frames])
    assert abs(lost - 0.2) < 0.04


def test_ft_overrange_is_flagged_and_clipped():
    ft = SimFTSensor(FTConfig(force_noise=0, torque_noise=0, bias_walk=0), seed=0)
    s = ft.sample(0.001, np.array([70.0, 0, 0, 0, 0, 0]))
    assert s.overrange and s.wrench_S[0] == pytest.approx(63.0)
    s = ft.sample(0.002, np.array([10.0, -5, 3, 0.1, 0, 6.0]))
    assert s.overrange and s.wrench_S[5] == pytest.approx(5.0)
    s = ft.sample(0.003, np.array([10.0, -5, 3, 0.1, 0, 0]))
    assert not s.overrange
    res = 63.0 / 4000
    assert np.allclose(s.wrench_S[:3] / res, np.round(s.wrench_S[:3] / res))
    assert s.counter == 3
    with pytest.raises(RonafValueError):
        FTConfig(rate_hz=500)


def test_ft_noise_and_counter_rate():
    cell = SimCell(seed=5)
    q = cell.robot.nominal_q
    cell.reset(q)
    samples = []
    for _ in range(250):
        samples += cell.step(q).ft
    assert len(samples) == 1000  # 1 kHz for 1 s
    f = np.array([s.wrench_S[:3] for s in samples])
    assert 0.01 < f[:, 0].std() < 0.06
    assert [s.counter for s in samples] == list(range(1, 1001))


def test_wrench_torque_is_lever_cross_force():
    X_WS = np.eye(4)
    w = wrench_at_sensor(np.array([0, 0, 10.0]), X_WS, np.array([0.13, 0, 0]))
    np.testing.assert_allclose(w, [0, 0, 10, 0, -1.3, 0])


def test_servo_lag_and_speed_limit():
    s = ServoController(dt=0.004, v_max=np.full(6, 1.0), delay_cycles=2, gain=1.0)
    s.reset(np.zeros(6))
    q1 = np.full(6, 0.002)
    out = [s.step(q1) for _ in range(4)]
    np.testing.assert_allclose(out[0], 0)
    np.testing.assert_allclose(out[1], 0)
    np.testing.assert_allclose(out[2], 0.002)
    big = s.step(np.full(6, 1.0))  # one more delayed small step
    far = [s.step(np.full(6, 1.0)) for _ in range(3)]
    assert np.all(np.diff(np.array([big] + far)[:, 0]) <= 0.004 + 1e-15)


def test_same_seed_same_run():
    def run(seed):
        c = SimCell(seed=seed)
        q = c.robot.nominal_q
        c.reset(q)
        def sample(s):  # the wrench and the first tracked body's position
            seen = [f.X_OB[:3, 3] for f in s.tracker if f.X_OB is not None][:1]
            return np.concatenate([s.ft[-1].wrench_S] + (seen or [np.zeros(3)]))

        return np.array([sample(c.step(q)) for _ in range(50)], dtype=object)
    a, b, c = run(1), run(1), run(2)
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c))
