"""The simulated robot's command watchdog, period by period."""

import numpy as np

from ronaf.compensation.drivers.guard import HOLD_CYCLES, REARM_TOL, RobotGuard


def test_it_holds_within_three_cycles_and_never_follows_a_late_setpoint():
    g = RobotGuard()
    q0 = np.zeros(6)
    q, ev = g.step(q0, True, q0)  # the run's start: a streamer at rest
    assert ev.kind == "rearmed" and np.array_equal(q, q0)
    for k in range(1, 50):  # following a running streamer
        q, ev = g.step(q0 + 1e-4 * k, False, q0 + 1e-4 * (k - 1))
        assert ev is None and np.allclose(q, q0 + 1e-4 * k)
    q_meas = q0 + 1e-4 * 49
    for _ in range(HOLD_CYCLES - 1):  # the setpoints stop: the last one is kept for a few periods
        q, ev = g.step(None, None, q_meas)
        assert ev is None and np.allclose(q, q0 + 1e-4 * 49)
    q, ev = g.step(None, None, q_meas)  # the third period without one: hold where it stands
    assert ev.kind == "hold" and np.array_equal(q, q_meas) and g.holds == 1
    q, ev = g.step(q_meas + 1e-5, False, q_meas)  # late, from a streamer still running: refused, said once
    assert ev.kind == "refused" and np.array_equal(q, q_meas)
    q, ev = g.step(q_meas + 2e-5, False, q_meas)
    assert ev is None and np.array_equal(q, q_meas) and g.refused == 2
    q, ev = g.step(q_meas + 10 * REARM_TOL, True, q_meas)  # at rest but elsewhere: refused
    assert np.array_equal(q, q_meas) and g.refused == 3
    q_rest = q_meas + 0.5 * REARM_TOL
    q, ev = g.step(q_rest, True, q_meas)  # paused where the robot holds: follows again
    assert ev.kind == "rearmed" and np.array_equal(q, q_rest) and g.armed


def test_on_a_wire_that_does_not_say_only_the_position_rearms_it():
    g = RobotGuard(hold_cycles=2)
    q0 = np.full(6, 0.3)
    assert g.step(None, None, None) == (None, None)  # nothing known, nothing commanded
    g.step(q0, None, q0)
    g.step(None, None, q0)
    q, ev = g.step(None, None, q0)
    assert ev.kind == "hold"
    q, ev = g.step(q0 + 2 * REARM_TOL, None, q0)
    assert ev.kind == "refused" and np.array_equal(q, q0)
    q, ev = g.step(q0 + 0.5 * REARM_TOL, None, q0)
    assert ev.kind == "rearmed"


def test_the_first_setpoint_of_a_running_stream_arms_it_only_where_the_arm_stands():
    q0 = np.zeros(6)
    g = RobotGuard()
    q, ev = g.step(q0 + 5 * REARM_TOL, False, q0)  # running, elsewhere: refused
    assert ev.kind == "refused" and np.array_equal(q, q0) and not g.armed
    q, ev = g.step(q0 + 0.2 * REARM_TOL, False, q0)  # running, where the arm stands: the start
    assert ev.kind == "rearmed" and g.armed
