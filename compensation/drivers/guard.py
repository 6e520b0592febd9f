"""The robot side's command watchdog: what a real controller does when its setpoints stop (KUKA RSI
stops the arm after its timeout; ros2_control's joint_trajectory_controller after its
``cmd_timeout``; forward_command_controller never does, docs/CELL.md). A pure state machine, stepped
once per controller period; the I/O is its user's: the simulated cell (``SimNode``) and the bridges
to real controllers (``ronaf robot rsi``, ``ronaf robot staubli``)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

HOLD_CYCLES = 3  # periods without a new setpoint before the robot holds (12 ms at 250 Hz)
REARM_TOL = 5e-4  # rad: a held robot takes setpoints again only this close to where it holds (~0.4 mm at the RX90's reach)


@dataclass
class GuardEvent:
    """What the guard did this period, for the controller's log: ``kind`` is ``hold``, ``rearmed``
    or ``refused``; ``text`` says why."""

    kind: str
    text: str


@dataclass
class RobotGuard:
    """Hold position (rad, the joints measured) within ``hold_cycles`` periods of the last setpoint;
    once holding, never move on a late setpoint: only a setpoint from a streamer at rest (``at_rest``:
    not running; None when the wire does not say, as on ROS 2) within ``rearm_tol`` rad of the held
    joints re-arms it (a streamer that has paused where the robot stands, then is resumed by the
    operator). The first setpoint arms it from anywhere if it comes from a streamer at rest, or
    from a running one where the arm stands (the run's start)."""

    dt: float = 0.004
    hold_cycles: int = HOLD_CYCLES
    rearm_tol: float = REARM_TOL
    armed: bool = False
    started: bool = False
    q_hold: np.ndarray | None = None
    q_last: np.ndarray | None = None
    since: int = 0
    holds: int = 0
    refused: int = 0
    _said_refused: bool = field(default=False, repr=False)

    def step(self, q_new: np.ndarray | None, at_rest: bool | None,
             q_meas: np.ndarray | None) -> tuple[np.ndarray | None, GuardEvent | None]:
        """One period: ``q_new`` the newest setpoint that came since the last period (None: none),
        ``q_meas`` the joints measured now (None: not yet known). Returns the joints to command (None:
        stay where it is) and what happened."""
        if q_meas is None and self.q_hold is None and not self.armed:
            if q_new is None or at_rest is False:
                return None, None
            q_meas = q_new
        if self.armed:
            if q_new is not None:
                self.since, self.q_last = 0, q_new
                return q_new, None
            self.since += 1
            if self.since < self.hold_cycles:
                return self.q_last, None
            self.armed, self.q_hold, self._said_refused = False, np.array(q_meas, float), False
            self.holds += 1
            return self.q_hold, GuardEvent("hold", f"no setpoint for {self.since} cycles "
                                                   f"({self.since * self.dt * 1e3:.0f} ms): "
                                                   "holding position; a new start re-arms it")
        q_here = self.q_hold if self.q_hold is not None else np.array(q_meas, float)
        if q_new is None:
            return q_here, None
        off = float(np.max(np.abs(q_new - q_here)))
        # the run's start: a streamer at rest (anywhere: the servo takes the arm there), or a setpoint
        # where the arm stands; after a hold: a streamer at rest where the arm stands
        if (not self.started and (at_rest is not False or off <= self.rearm_tol)) or \
                (at_rest is not False and off <= self.rearm_tol):
            first = not self.started
            self.armed, self.started, self.since, self.q_last = True, True, 0, q_new
            return q_new, GuardEvent("rearmed", "first setpoint: following" if first else
                                     f"setpoint {off * 1e3:.2f} mrad from the held position from a streamer "
                                     f"at rest: following again")
        self.refused += 1
        event = None
        if not self._said_refused:
            self._said_refused = True
            why = "from a running streamer (a late setpoint)" if at_rest is False else \
                f"{off * 1e3:.2f} mrad from the held position (more than {self.rearm_tol * 1e3:.2f})"
            event = GuardEvent("refused", f"holding: setpoint {why} refused; pause the run where the "
                                          f"robot stands and resume it")
        return q_here, event

    def hold_here(self, q_here: np.ndarray, text: str) -> GuardEvent:
        """Hold at ``q_here`` (rad) from now on, for a reason of its user's (a setpoint it refused):
        as after the watchdog's hold, only a new start re-arms it."""
        self.armed, self.q_hold, self._said_refused = False, np.array(q_here, float), False
        self.holds += 1
        return GuardEvent("hold", text)
