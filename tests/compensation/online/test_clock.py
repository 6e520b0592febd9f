"""The plan clock's jerk-limited rate is ruckig's velocity interface: the same rate and change one
period on, from any state, toward any target, under the corrector's two sets of limits."""

import numpy as np
import pytest
import ruckig

from ronaf.compensation.online.clock import rate_step

DT = 0.004


def _ruckig(v0: float, a0: float, vf: float, A: float, J: float) -> tuple[float, float]:
    otg, inp, out = ruckig.Ruckig(1, DT), ruckig.InputParameter(1), ruckig.OutputParameter(1)
    inp.control_interface = ruckig.ControlInterface.Velocity
    inp.max_velocity, inp.max_acceleration, inp.max_jerk = [10.0], [A], [J]
    inp.current_position, inp.current_velocity, inp.current_acceleration = [0.0], [v0], [a0]
    inp.target_velocity, inp.target_acceleration = [vf], [0.0]
    assert otg.update(inp, out) in (ruckig.Result.Working, ruckig.Result.Finished)
    return out.new_velocity[0], out.new_acceleration[0]


@pytest.mark.parametrize("A, J", [(4.0, 40.0), (50.0, 5000.0)])  # the feed's clock, a breakthrough's stop
def test_rate_step_is_ruckig_s_velocity_interface(A, J):
    rng = np.random.default_rng(int(A))
    for _ in range(3000):
        v0, vf = rng.uniform(0, 1), rng.choice([0.0, 1.0, rng.uniform(0, 1)])
        a0 = rng.uniform(-A, A) if rng.uniform() < 0.7 else 0.0
        v, a = rate_step(v0, a0, vf, A, J, DT)
        rv, ra = _ruckig(v0, a0, vf, A, J)
        # the same profile: equal to rounding (the rate is of order 1, its change of order A)
        assert abs(v - rv) < 1e-12 and abs(a - ra) < 1e-12 * A, (v0, a0, vf, v, rv, a, ra)


def test_a_change_beyond_its_limit_is_brought_down_as_ruckig_does():
    """A clock handed over with a change above its limit (a breakthrough's stop clock left at
    50 /s^2 when the feed's clock, limited to 4, takes over)."""
    for a0 in (10.0, 30.0, -20.0):
        for vf in (0.0, 0.5, 1.0):
            v, a = rate_step(0.5, a0, vf, 4.0, 40.0, DT)
            rv, ra = _ruckig(0.5, a0, vf, 4.0, 40.0)
            assert abs(v - rv) < 1e-12 and abs(a - ra) < 1e-11, (a0, vf, v, rv, a, ra)


def test_at_its_target_and_at_rest_the_rate_stays():
    for rate in (0.0, 1e-9, 0.2, 0.37, 1.0):
        assert rate_step(rate, 0.0, rate, 4.0, 40.0, DT) == (rate, 0.0) == _ruckig(rate, 0.0, rate, 4.0, 40.0)
