"""What every bridge to a robot controller shares (``ronaf robot rsi``, ``ronaf robot staubli``): the
newest setpoint from the streamer (``SetpointInbox``), the robot's state and faults onto the wire,
and the bridge's own status, a JSON document on ``ronaf/<cell>/robot/bridge`` (docs/PROTOCOL.md).

The robot's faults travel as the flags of its RobotState (``ROBOT_FAULTS``): on ronaf's wire with
every state; on the ros2 profile, where sensor_msgs/JointState cannot carry them, as a RobotState on
ronaf's own ``robot/state`` key beside the joint states (every change, and every 0.1 s while one is
set), which the streamer reads for the flags alone.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque

import numpy as np
import zenoh

from ronaf.compensation.online.messages import ROBOT_FAULTS, RobotState
from ronaf.compensation.service.wire import WireError, encode, key

FLAGS_REPEAT_S = 0.1  # s: a fault set is said again this often on the ros2 profile's side key
QUEUED = 8  # states and status documents waiting for the publishing thread, at most


def fault_names(flags: int) -> str:
    """The faults of a robot state's flags in words ("e-stopped, drives off"); "" for none."""
    return ", ".join(name for bit, name in ROBOT_FAULTS.items() if flags & bit)


class SetpointInbox:
    """The newest setpoint the streamer sent since the last ``take`` (joints in rad, and whether
    the streamer was at rest: None where the wire does not say), from the port's subscription."""

    def __init__(self, port) -> None:
        self.port = port
        self.lock = threading.Lock()
        self._new = threading.Condition(self.lock)
        self._q: np.ndarray | None = None
        self._at_rest: bool | None = None
        self.t_last: float | None = None  # time.monotonic() of the newest
        self.received = 0
        self.rejected = 0
        self._sub = port.subscribe_setpoint(self._on_setpoint)

    def _on_setpoint(self, sample: zenoh.Sample) -> None:
        try:
            q, at_rest = self.port.decode_setpoint(sample.payload.to_bytes())
        except WireError:
            with self.lock:
                self.rejected += 1
            return
        with self.lock:
            self._q, self._at_rest, self.t_last = q, at_rest, time.monotonic()
            self.received += 1
            self._new.notify_all()

    def wait(self, timeout: float) -> bool:
        """Wait up to ``timeout`` s for a setpoint not yet taken; whether one is there."""
        with self.lock:
            return self._new.wait_for(lambda: self._q is not None, timeout)

    def take(self) -> tuple[np.ndarray | None, bool | None]:
        """(the newest setpoint since the last take or None, whether its streamer was at rest)."""
        with self.lock:
            q, at_rest, self._q = self._q, self._at_rest, None
        return q, at_rest

    def close(self) -> None:
        self._sub.undeclare()


class RobotOut:
    """The robot's state (joints measured, rad; fault flags) onto the port, and the bridge's status
    document onto ``ronaf/<cell>/robot/bridge``: handed to a thread of its own that publishes them,
    so the controller's loop never waits on the wire (a congested link blocks a put). States queue
    up to QUEUED; beyond, the oldest is dropped (counted in ``dropped``)."""

    def __init__(self, session: zenoh.Session, port, cell: str) -> None:
        self.session, self.port, self.cell = session, port, cell
        self.seq = 0
        self.flags = -1  # the flags last published (-1: none yet, so the first state goes to the side key too)
        self.dropped = 0
        self._flags_t = 0.0
        self._side = session.declare_publisher(key(cell, "robot", "state")) if port.name == "ros2" else None
        self._status = session.declare_publisher(key(cell, "robot", "bridge"))
        self._queue: deque = deque()
        self._ready = threading.Condition()
        self._closing = False
        self._worker = threading.Thread(target=self._publish_loop, daemon=True, name="ronaf-robot-out")
        self._worker.start()

    def state(self, q: np.ndarray, flags: int = 0, t: float | None = None) -> None:
        """Publish the joints measured ``q`` (rad) with ``flags`` (``ROBOT_FAULTS`` bits), stamped ``t``
        (s, the wall clock's by default, as a real cell's drivers stamp)."""
        self.seq += 1
        self._put(RobotState(self.seq, time.time() if t is None else t, np.asarray(q, float), int(flags)))

    def status(self, doc: dict) -> None:
        """The bridge's counts and state, as JSON."""
        self._put(json.dumps(doc).encode())

    def _put(self, item) -> None:
        with self._ready:
            if len(self._queue) >= QUEUED:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append(item)
            self._ready.notify()

    def _publish_loop(self) -> None:
        while True:
            with self._ready:
                self._ready.wait_for(lambda: self._queue or self._closing)
                if not self._queue:
                    return
                item = self._queue.popleft()
            if isinstance(item, bytes):
                self._status.put(item)
                continue
            self.port.publish("robot/state", item)
            now = time.monotonic()
            if self._side is not None and (item.flags != self.flags or (item.flags and now - self._flags_t >= FLAGS_REPEAT_S)):
                self._side.put(encode(item))
                self._flags_t = now
            self.flags = item.flags

    def close(self) -> None:
        """Publish what is queued, then undeclare."""
        with self._ready:
            self._closing = True
            self._ready.notify()
        self._worker.join(timeout=2.0)
        if self._side is not None:
            self._side.undeclare()
        self._status.undeclare()
