"""What the corrector remembers between cycles (explicit, so a step is a pure function of it and the samples), and what a step returns."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import ruckig

from ronaf.compensation.online.messages import State, Wrench
from ronaf.compensation.online.safety import DRBMonitor, Reason


@dataclass
class CorrectorState:
    mode: State = State.IDLE
    tau: float = 0.0
    rate: float = 0.0
    rate_acc: float = 0.0
    target_rate: float = 0.0
    after_feed_hold: State = State.PAUSED
    reason: Reason = Reason.NONE
    q: np.ndarray | None = None
    p_cmd_W: np.ndarray | None = None
    p_est_I: np.ndarray | None = None  # the burr where the encoders and the deflection put it (m, registered I)
    index: int = 0
    tare: np.ndarray | None = None
    ft_rejected: str | None = None  # why the newest F/T sample was refused (None: it was taken)
    tare_n: int = 0  # samples averaged into the tare so far (0: frozen)
    tare_t0: float = 0.0
    F_W: np.ndarray = field(default_factory=lambda: np.zeros(3))
    F_pred_W: np.ndarray = field(default_factory=lambda: np.zeros(3))  # predicted force through the same filter
    force_scale: float = 1.0  # learnt measured over predicted force
    override: float = 1.0  # feed override from the measured force, (0, 1]
    scale_num: float = 0.0
    scale_den: float = 0.0
    force_scale_slow: float = 1.0  # the same ratio averaged over scale_slow_filter_s
    slow_num: float = 0.0
    slow_den: float = 0.0
    corr_force: np.ndarray = field(default_factory=lambda: np.zeros(3))
    corr_tracker: np.ndarray = field(default_factory=lambda: np.zeros(3))
    corr_lateral: np.ndarray = field(default_factory=lambda: np.zeros(3))  # "scale": the measured lateral part (m, W)
    retract: float = 0.0
    ft_last: Wrench | None = None
    ft_state: str = "stop"
    tracker_on: bool = False
    tracker_frame: int = -1
    drb: DRBMonitor | None = None
    drb_frames: tuple = (-1, -1)
    drb_avg: np.ndarray | None = None
    drb_n: int = 0
    rejected: dict = field(default_factory=dict)
    # ring buffer of (sensor time s, the robot's burr estimate in I m) for matching tracker frames to
    # the cycle they were captured in
    hist_t: np.ndarray = field(default_factory=lambda: np.full(HISTORY, -np.inf))
    hist_p: np.ndarray = field(default_factory=lambda: np.zeros((HISTORY, 3)))
    hist_n: int = 0
    clamped: bool = False  # the online correction is being clamped to the envelope
    retract_then: State = State.STOPPED  # where a retract ends: stopped, or paused out of a breakthrough
    breakthroughs: int = 0


@dataclass(frozen=True)
class StepOut:
    """q: the joint setpoint to send (the last one again while holding); sent False means the
    setpoint was refused (envelope) and nothing may be sent; events: (state, reason, text)."""

    q: np.ndarray
    p_cmd_W: np.ndarray
    index: int
    state: State
    sent: bool
    events: list


HISTORY = 256  # cycles of robot estimates kept (1 s at 4 ms: tracker latency is tens of ms)


class PlanClock:
    """Plan time tau advancing at the rate r in [0, 1] (1: the plan's own pace, 0: feed hold),
    smoothed toward the state's target rate by ruckig (velocity interface, limits on the rate's
    change ``accel`` 1/s^2 and ``jerk`` 1/s^3), tau clipped to the plan's duration (s)."""

    def __init__(self, dt: float, accel: float, jerk: float, duration: float) -> None:
        self.dt, self.duration = dt, duration
        self._otg = ruckig.Ruckig(1, dt)
        self._inp = ruckig.InputParameter(1)
        self._out = ruckig.OutputParameter(1)
        self._inp.control_interface = ruckig.ControlInterface.Velocity
        self._inp.max_velocity = [10.0]
        self._inp.max_acceleration = [accel]
        self._inp.max_jerk = [jerk]

    def advance(self, s: CorrectorState) -> None:
        """One period: s.rate and s.rate_acc toward s.target_rate, s.tau on by rate * dt."""
        inp, out = self._inp, self._out
        if s.rate == s.target_rate and s.rate_acc == 0.0:  # at the target rate, at rest: ruckig keeps it (most cycles)
            s.tau = min(s.tau + s.rate * self.dt, self.duration)
            return
        inp.current_position = [s.tau]
        inp.current_velocity = [s.rate]
        inp.current_acceleration = [s.rate_acc]
        inp.target_velocity = [s.target_rate]
        inp.target_acceleration = [0.0]
        self._otg.update(inp, out)
        s.rate = min(max(float(out.new_velocity[0]), 0.0), 1.0)
        s.rate_acc = float(out.new_acceleration[0])
        s.tau = min(s.tau + s.rate * self.dt, self.duration)
