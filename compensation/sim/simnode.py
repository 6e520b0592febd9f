"""The simulated cell on zenoh, it executes the newest setpoint each period and publishes what its sensors produced."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import zenoh

from ronaf.compensation.drivers.guard import HOLD_CYCLES, GuardEvent, RobotGuard
from ronaf.compensation.service.inputs import Sequencer
from ronaf.compensation.service.loop import Stats, polled_handler, run_periodic, weak_callback
from ronaf.compensation.service.profiles import WireProfile
from ronaf.compensation.service.realtime import RealtimeSettings, enter_realtime, leave_realtime
from ronaf.compensation.service.recording import Recorder
from ronaf.compensation.service.wire import RobotState, TrackerPose, WireError, Wrench
from ronaf.compensation.sim.cell import CellStep, SimCell
from ronaf.models.errors import RonafValueError
from ronaf.models.jit import warm_up as warm_up_kernels
from ronaf.models.poses import quat_from_R

log = logging.getLogger("ronaf.sim")


def cell_messages(step: CellStep, seq: Sequencer) -> list[tuple[str, object]]:
    """(key suffix, message) for everything the cell's sensors produced in one period."""
    out: list[tuple[str, object]] = []
    for s in step.ft:
        out.append(("ft/wrench", Wrench(seq.next("ft"), s.t, s.counter, s.overrange, s.wrench_S)))
    for f in step.tracker:
        vis = f.X_OB is not None
        p = f.X_OB[:3, 3] if vis else np.zeros(3)
        q = quat_from_R(f.X_OB[:3, :3]) if vis else np.array([1.0, 0, 0, 0])
        out.append((f"tracker/{f.body}/pose", TrackerPose(seq.next(f.body), f.t_capture, f.body, f.frame, vis, p, q)))
    out.append(("robot/state", RobotState(seq.next("robot"), step.t, step.q_meas)))
    return out


class SimNode:
    """The simulated cell on zenoh: executes the newest setpoint each period and publishes what its
    sensors produced. ``ft_enabled(t)`` can silence the F/T (to test staleness). ``ft_latest_only``
    publishes only the newest of the period's F/T samples (the sensor samples at 1 kHz, four per
    4 ms period): the streamer takes the newest sample each cycle and nothing else, so its inputs are
    the same, with three messages fewer per period (the dry run's lockstep uses it). ``wire``: the
    profile it speaks (``tracker_enabled(t)`` likewise the tracker; ronaf's own by default; on ros2
    it is a ROS 2 node playing the robot, the F/T and the tracker on their topics). ``wall_clock``:
    stamps on the wall clock (default on the ros2
    profile), so the cell's robot can run beside real sensors' drivers; ``sensors``: which of the
    cell's robot, ft and tracker it publishes. ``hold_cycles``: the robot's command watchdog
    (``RobotGuard``): it holds position after that many periods without a setpoint and takes
    setpoints again only from a streamer at rest where it holds. ``setpoints``: "wire" (the port's
    setpoint key or topic) or None (only ``command``)."""

    def __init__(self, session: zenoh.Session, sim: SimCell, cell: str = "ronaf", recorder: Recorder | None = None,
                 ft_enabled=None, ft_latest_only: bool = False, polled: bool = False,
                 wire: WireProfile | None = None, wall_clock: bool | None = None,
                 sensors: tuple[str, ...] = ("robot", "ft", "tracker"), hold_cycles: int = HOLD_CYCLES,
                 tracker_enabled=None, setpoints: str | None = "wire") -> None:
        warm_up_kernels()  # the cell's stock and feed-direction kernels, before the first period
        self.ft_latest_only = ft_latest_only
        self.session, self.sim, self.cell = session, sim, cell
        self.recorder = recorder
        self.ft_enabled = ft_enabled or (lambda t: True)
        self.tracker_enabled = tracker_enabled or (lambda t: True)
        unknown = set(sensors) - {"robot", "ft", "tracker"}
        if unknown or not sensors:
            raise RonafValueError(f"sensors: some of robot, ft, tracker, got {sorted(sensors)}")
        self.sensors = tuple(sensors)  # what it publishes (the rest comes from real sensors' drivers)
        self.realtime: dict[str, str] = {}
        self.q_set: np.ndarray | None = None  # the newest setpoint since the last period (None: none came)
        self.at_rest: bool | None = None  # whether its streamer was at rest (None: the wire does not say)
        if hold_cycles < 1:
            raise RonafValueError(f"hold_cycles must be >= 1, got {hold_cycles}")
        self.guard = RobotGuard(dt=sim.dt, hold_cycles=hold_cycles)
        self.guard_events: list[GuardEvent] = []
        self.setpoints = 0
        self.rejected = 0
        self.lock = threading.Lock()
        self.sequencer = Sequencer()
        wire = wire or WireProfile(cell=cell)
        if wall_clock is None:
            wall_clock = wire.name == "ros2"
        # stamps: the cell's time, or (wall_clock) the wall clock's, re-anchored every period, as
        # sensors on a real cell's host stamp (ROS time on the ros2 profile)
        self.wall_clock = wall_clock
        self.port = wire.sim_port(session, "sim")
        if recorder is not None:
            recorder.describe = self.port.channel
        # polled as in Streamer: setpoints queue until ``poll``; none: the setpoints come through
        # ``command`` (the cell behind a controller's interface, sim.controllers)
        self._sub = None if setpoints is None else \
            self.port.subscribe_setpoint(polled_handler() if polled else weak_callback(self._on_setpoint))
        self.stats = Stats()

    def command(self, q: np.ndarray) -> None:
        """The next period's joint setpoint (rad) from the controller it sits behind."""
        with self.lock:
            self.q_set, self.at_rest = np.asarray(q, float), None

    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        try:
            q, at_rest = self.port.decode_setpoint(sample.payload.to_bytes())
        except WireError:
            self.rejected += 1
            return
        with self.lock:
            self.q_set, self.at_rest = q, at_rest
            self.setpoints += 1

    def tick(self):
        with self.lock:
            q_new, at_rest, self.q_set = self.q_set, self.at_rest, None
        q_here = self.sim.servo.q
        q_cmd, event = self.guard.step(q_new, at_rest, q_here if q_here is not None else q_new)
        if event is not None:
            self.guard_events.append(event)
            log.warning("robot %s: %s", event.kind, event.text)
        step = self.sim.step(q_cmd if q_cmd is not None else self.sim.servo.q)
        if self.wall_clock:
            self.port.stamp_offset = time.time() - step.t
        msgs = cell_messages(step, self.sequencer)
        last_ft = -1
        for i, (suffix, _) in enumerate(msgs):
            if suffix == "ft/wrench":
                last_ft = i
        for i, (suffix, msg) in enumerate(msgs):
            if suffix == "ft/wrench" and (not self.ft_enabled(step.t) or (self.ft_latest_only and i != last_ft)):
                continue
            tracker_off = suffix.startswith("tracker/") and not self.tracker_enabled(step.t)
            if suffix.split("/", 1)[0] not in self.sensors or tracker_off:
                continue
            sent = self.port.publish(suffix, msg)
            if sent is not None and self.recorder is not None:
                self.recorder.write(*sent, msg.t_source)
        return step

    def run(self, stop: threading.Event, realtime: RealtimeSettings | None = None) -> Stats:
        """Step the cell every period until ``stop``; ``realtime`` as in Streamer.run."""
        if realtime is None:
            return run_periodic(self.tick, stop, self.sim.dt, self.stats)
        self.realtime = enter_realtime(realtime)
        try:
            return run_periodic(self.tick, stop, self.sim.dt, self.stats)
        finally:
            leave_realtime(realtime)

    def poll(self) -> int:
        """Handle every queued setpoint (``polled`` nodes); returns how many there were."""
        n = 0
        while (sample := self._sub.try_recv()) is not None:
            self._on_setpoint(sample)
            n += 1
        return n

    def close(self) -> None:
        if self._sub is not None:
            self._sub.undeclare()
        self.port.close()
