"""The messages the corrector reads and writes, as plain frozen dataclasses (SI, frames in the names):
tracker poses, wrenches, robot states, setpoints, control commands, status. Their binary layout on
the wire is ``ronaf.compensation.service.wire``'s (docs/PROTOCOL.md)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np


class Command(IntEnum):
    START = 1
    PAUSE = 2
    RESUME = 3
    STOP = 4
    HEARTBEAT = 5  # the operator's client is alive (ronaf stream, every 0.1 s)


class State(IntEnum):
    IDLE = 0
    RUNNING = 1
    HOLD = 2  # stale F/T: last correction held, still milling
    FEED_HOLD = 3  # controlled stop on the path
    RETRACT = 4  # backing out along the tool axis
    PAUSED = 5  # stopped on request or by the DRB monitor; resume possible
    STOPPED = 6  # stopped for good (stop command or a safety stop)
    FINISHED = 7


# the stream's state machine: which states a state may change to (a new reason in the same state is
# always allowed). The corrector refuses any other change (ronaf.models.errors.InternalError).
TRANSITIONS: dict[State, frozenset[State]] = {
    State.IDLE: frozenset({State.RUNNING, State.FEED_HOLD, State.STOPPED}),
    State.RUNNING: frozenset({State.HOLD, State.FEED_HOLD, State.RETRACT, State.FINISHED, State.STOPPED}),
    State.HOLD: frozenset({State.RUNNING, State.FEED_HOLD, State.RETRACT, State.FINISHED, State.STOPPED}),
    State.FEED_HOLD: frozenset({State.PAUSED, State.STOPPED, State.RETRACT}),
    State.RETRACT: frozenset({State.STOPPED, State.PAUSED}),  # paused: out of a breakthrough
    State.PAUSED: frozenset({State.RUNNING, State.FEED_HOLD, State.STOPPED}),
    State.STOPPED: frozenset(),
    State.FINISHED: frozenset(),
}
TERMINAL = frozenset(s for s, nxt in TRANSITIONS.items() if not nxt)  # a run has ended
ACTIVE = frozenset({State.RUNNING, State.HOLD, State.FEED_HOLD, State.RETRACT})  # the arm moves on the plan
HOLDING = frozenset(State) - ACTIVE  # the last setpoint is held

BODIES = ("tool", "patient", "base", "pointer")
# a robot state's flags: what its controller reports that stops motion (the bridges to real
# controllers set them; the streamer feed-holds on any, and refuses a start or resume while one is set)
ROBOT_FAULTS = {1: "e-stopped", 2: "in error", 4: "motion not possible", 8: "drives off"}


@dataclass(frozen=True)
class TrackerPose:
    seq: int
    t_source: float
    body: str
    frame: int
    visible: bool
    p: np.ndarray  # (3,) m, in O
    quat: np.ndarray  # (4,) w, x, y, z

    def X(self) -> np.ndarray:
        """The pose X_OB (4x4, m), built once per message (read-only; copy to modify)."""
        X = self.__dict__.get("_X")
        if X is None:
            w, x, y, z = np.asarray(self.quat, float).tolist()
            px, py, pz = np.asarray(self.p, float).tolist()
            X = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y), px],
                          [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x), py],
                          [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y), pz],
                          [0.0, 0.0, 0.0, 1.0]])
            X.setflags(write=False)
            object.__setattr__(self, "_X", X)  # a cache, not a field: equality and hashing ignore it
        return X


@dataclass(frozen=True)
class Wrench:
    seq: int
    t_source: float
    counter: int
    overrange: bool
    wrench: np.ndarray  # (6,) N, N m in the sensor frame


@dataclass(frozen=True)
class RobotState:
    seq: int
    t_source: float
    q: np.ndarray
    flags: int = 0


@dataclass(frozen=True)
class Setpoint:
    seq: int
    t_source: float
    index: int
    state: State
    q: np.ndarray
    p_cmd_W: np.ndarray


@dataclass(frozen=True)
class Control:
    seq: int
    t_source: float
    command: Command


@dataclass(frozen=True)
class Status:
    seq: int
    t_source: float
    state: State
    reason: int
    index: int
    text: str = field(default="")




@dataclass(frozen=True)
class MapUpdate:
    """The local map's cells changed since the last update (online.localmap): points (n, 6)
    float32 of x, y, z (m, the implant frame I), force (N), material index (NaN: no cut predicted)
    and breach (1: in a breakthrough region)."""

    seq: int
    t_source: float
    points: np.ndarray
