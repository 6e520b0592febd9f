"""The stream's state machine as the compiled step uses it: the states and reasons as integers, the
changes each state allows (``messages.TRANSITIONS``), and the two moves every phase makes: a change
of state said as an event (``event``) and a feed hold (``feed_hold``)."""

from __future__ import annotations

import numpy as np

from ronaf.compensation.online.messages import TRANSITIONS, State
from ronaf.compensation.online.records import EVENT_VALUES, MAX_EVENTS
from ronaf.compensation.online.safety import Reason
from ronaf.models.jit import njit

IDLE, RUNNING, HOLD, FEED_HOLD, RETRACT, PAUSED, STOPPED, FINISHED = (int(s) for s in State)
assert (IDLE, FINISHED) == (State.IDLE, State.FINISHED) and len(State) == 8
START, PAUSE, RESUME, STOP = 1, 2, 3, 4  # messages.Command
OPERATOR_LOST = 6  # the streamer's own: the operator's heartbeat stopped (not a command on the wire)

# allowed[a, b]: the state a may change to b
ALLOWED = np.zeros((8, 8), np.bool_)
for _a, _nxt in TRANSITIONS.items():
    for _b in _nxt:
        ALLOWED[int(_a), int(_b)] = True
HOLDING_STATES = np.array([s not in (State.RUNNING, State.HOLD, State.FEED_HOLD, State.RETRACT) for s in State])
TERMINAL_STATES = np.array([not TRANSITIONS[s] for s in State])

# the internal errors a cycle can meet instead of raising (online.corrector says each in words)
ERR_TRANSITION, ERR_IK = 1, 2
ERRORS = {ERR_TRANSITION: "the state machine was asked for a change it does not allow",
          ERR_IK: "the IK QP returned no finite step"}

# the reasons as plain integers (the compiled step's constants)
R_NONE = 0
R_STARTED = 1
R_FT_STALE_HOLD = 2
R_FT_STALE_FEED_HOLD = 3
R_FT_RECOVERED = 4
R_TRACKER_STALE = 5
R_TRACKER_RECOVERED = 6
R_BAD_SAMPLE = 7
R_CORRECTION_LIMIT = 8
R_ENVELOPE = 9
R_FORCE_LIMIT = 10
R_RETRACTED = 11
R_DRB_MOVED = 12
R_PAUSE_REQUEST = 13
R_RESUME_REQUEST = 14
R_STOP_REQUEST = 15
R_FINISHED = 16
R_ROBOT_STALE = 17
R_INTERNAL_ERROR = 18
R_ENVELOPE_CLAMP = 19
R_BREAKTHROUGH = 20
R_OPERATOR_LOST = 21
R_TRACKER_SILENT = 22
R_ROBOT_FAULT = 23
assert all(globals()[f"R_{r.name}"] == r for r in Reason)


@njit(cache=True)
def holding(mode: int) -> bool:
    """The last setpoint is held (idle, paused, stopped, finished)."""
    return HOLDING_STATES[mode]


@njit(cache=True)
def terminal(mode: int) -> bool:
    """A run has ended (stopped, finished)."""
    return TERMINAL_STATES[mode]


@njit(cache=True)
def say(out, mode: int, reason: int, code: int, v0: float = 0.0, v1: float = 0.0, v2: float = 0.0, v3: float = 0.0,
        v4: float = 0.0, v5: float = 0.0, v6: float = 0.0) -> None:
    """Append an event (the state, the reason, its text's code and numbers) to the cycle's output."""
    n = out.n_events
    if n >= MAX_EVENTS:
        return
    e = out.ev[n]
    e[0], e[1], e[2] = mode, reason, code
    vals = (v0, v1, v2, v3, v4, v5, v6)
    for i in range(EVENT_VALUES):
        e[3 + i] = vals[i]
    out.n_events = n + 1


@njit(cache=True)
def event(st, out, mode: int, reason: int, code: int, v0: float = 0.0, v1: float = 0.0, v2: float = 0.0,
          v3: float = 0.0, v4: float = 0.0, v5: float = 0.0, v6: float = 0.0) -> None:
    """Change to ``mode`` for ``reason``, said once (nothing when both are as they are); a change the
    state machine does not allow is an internal error of the cycle (st.error) and is not made."""
    if st.mode != mode and not ALLOWED[st.mode, mode]:
        st.error = ERR_TRANSITION
        return
    if st.mode != mode or st.reason != reason:
        st.mode, st.reason = mode, reason
        say(out, mode, reason, code, v0, v1, v2, v3, v4, v5, v6)


@njit(cache=True)
def feed_hold(st, out, then: int, reason: int, code: int, v0: float = 0.0, v1: float = 0.0, v2: float = 0.0,
              v3: float = 0.0, v4: float = 0.0) -> None:
    """A controlled stop on the path, then ``then`` (paused, stopped or retract; a retract already
    asked for stays)."""
    if terminal(st.mode):
        return
    st.target_rate = 0.0
    st.after_feed_hold = then if st.after_feed_hold != RETRACT else RETRACT
    event(st, out, FEED_HOLD if st.mode != RETRACT else st.mode, reason, code, v0, v1, v2, v3, v4)
