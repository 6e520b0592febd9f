"""What the stream says at each change of state: the compiled step emits an event code and a few
numbers (``statemachine.say``), and ``text`` turns them into the sentence the status carries. Every
hold, pause and stop names the check that fired, the value against its limit, and what the
operator can do."""

from __future__ import annotations

from enum import IntEnum

from ronaf.compensation.online.messages import ROBOT_FAULTS
from ronaf.compensation.online.statemachine import ERRORS


class Say(IntEnum):
    """The events' codes (the numbers each carries are in ``_TEXTS``' formats, in order)."""

    NO_FT_YET = 1
    STARTED = 2
    PAUSE_REQUEST = 3
    RESUMED = 4
    RESUMED_DOWN = 5
    STOP_REQUEST = 6
    FT_SILENT = 7
    FT_SILENT_EVER = 8
    FT_REJECTED = 9
    FT_STALE_HOLD = 10
    FT_FRESH = 11
    ROBOT_STALE = 12
    FORCE_LIMIT = 13
    AT_REST_RETRACT = 14
    AT_REST_PAUSED = 15
    AT_REST_STOPPED = 16
    FINISHED = 17
    TRACKER_ON = 18
    TRACKER_OFF = 19
    DRB_MOVED = 20
    CORRECTION_LIMIT = 21
    ENVELOPE = 22
    ENVELOPE_CLAMP = 23
    ENVELOPE_CLEAR = 24
    BREAKTHROUGH = 25
    RETRACTED_PAUSED = 26
    RETRACTED = 27
    FAULT = 28
    OPERATOR_LOST = 29
    RESUMED_RESYNC = 30
    TRACKER_SILENT = 31
    ROBOT_FAULT = 32
    ROBOT_FAULT_REFUSED = 33


# the codes as plain integers (the compiled step's constants)
S_NO_FT_YET = 1
S_STARTED = 2
S_PAUSE_REQUEST = 3
S_RESUMED = 4
S_RESUMED_DOWN = 5
S_STOP_REQUEST = 6
S_FT_SILENT = 7
S_FT_SILENT_EVER = 8
S_FT_REJECTED = 9
S_FT_STALE_HOLD = 10
S_FT_FRESH = 11
S_ROBOT_STALE = 12
S_FORCE_LIMIT = 13
S_AT_REST_RETRACT = 14
S_AT_REST_PAUSED = 15
S_AT_REST_STOPPED = 16
S_FINISHED = 17
S_TRACKER_ON = 18
S_TRACKER_OFF = 19
S_DRB_MOVED = 20
S_CORRECTION_LIMIT = 21
S_ENVELOPE = 22
S_ENVELOPE_CLAMP = 23
S_ENVELOPE_CLEAR = 24
S_BREAKTHROUGH = 25
S_RETRACTED_PAUSED = 26
S_RETRACTED = 27
S_FAULT = 28
S_OPERATOR_LOST = 29
S_RESUMED_RESYNC = 30
S_TRACKER_SILENT = 31
S_ROBOT_FAULT = 32
S_ROBOT_FAULT_REFUSED = 33
assert all(globals()[f"S_{x.name}"] == x for x in Say)

# why an F/T sample was refused (the state's ft_rej and its two values)
FT_REJECTIONS = {1: "over-range or non-finite F/T sample", 2: "force {0:.1f} N beyond the sensor range {1:g} N",
                 3: "force jumped {0:.1f} N in {1:.1f} ms"}

_TEXTS = {
    Say.NO_FT_YET: "cannot start: no F/T data yet",
    Say.STARTED: "started",
    Say.PAUSE_REQUEST: "pause requested",
    Say.RESUMED: "resumed",
    Say.RESUMED_DOWN: "resumed: coming down {0:.1f} mm, then on with the excluded region lifted over",
    Say.STOP_REQUEST: "stop requested",
    Say.FT_SILENT: "F/T silent for {0:.0f} ms: feed hold",
    Say.FT_SILENT_EVER: "F/T silent for ever: feed hold",
    Say.FT_REJECTED: "F/T samples rejected ({why}) for {age}: feed hold",
    Say.FT_STALE_HOLD: "F/T {0:.0f} ms old: holding the last correction",
    Say.FT_FRESH: "F/T fresh again",
    Say.ROBOT_STALE: "robot state {0:.0f} ms old: feed hold",
    Say.FORCE_LIMIT: "|F| {0:.1f} N above {1:g} N: feed hold, then retract",
    Say.AT_REST_RETRACT: "stopped on the path: retracting along the tool axis",
    Say.AT_REST_PAUSED: "paused on the path ({why}); resume to go on",
    Say.AT_REST_STOPPED: "stopped on the path ({why})",
    Say.FINISHED: "plan finished",
    Say.TRACKER_ON: "tracker correction on",
    Say.TRACKER_OFF: "tracker stale: tracker correction off",
    Say.DRB_MOVED: "patient DRB moved {0:.2f} mm / {1:.2f} deg: re-register, then resume",
    Say.CORRECTION_LIMIT: "correction {0:.2f} mm beyond {1:.2f} mm: stopped",
    Say.ENVELOPE: "setpoint refused: the plan's own setpoint puts the burr {0:.2f} mm from the planned "
                  "path (margin {1:.2f} mm)",
    Say.ENVELOPE_CLAMP: "online correction {0:.2f} mm clamped to {1:.0%} to keep the burr within "
                        "{2:.2f} mm of the planned path",
    Say.ENVELOPE_CLEAR: "online correction within the envelope again",
    Say.BREAKTHROUGH: "breakthrough at ({0:.2f}, {1:.2f}, {2:.2f}) mm in I: material index {3:.2f} against "
                      "{4:.2f} (|F| {5:.1f} N, "
                      "predicted {6:.1f} N): retracting along the tool axis",
    Say.RETRACTED_PAUSED: "retracted {0:g} mm after the breakthrough at ({1:.2f}, {2:.2f}, {3:.2f}) mm in I: paused; resume "
                          "goes on with the region lifted over",
    Say.RETRACTED: "retracted {0:g} mm: stopped",
    Say.RESUMED_RESYNC: "resumed from where the robot stands, {0:.2f} mm back along the plan (the robot's link lost "
                        "or the robot stopped {1:.0f} times in this run)",
    Say.TRACKER_SILENT: "tracker silent for {0:.0f} ms (no frame of any body: the tracker or its driver gone): feed hold",
    Say.ROBOT_FAULT: "the robot's controller reports {faults}: feed hold; clear it on the controller, then resume",
    Say.ROBOT_FAULT_REFUSED: "{what} refused: the robot's controller reports {faults}",
    Say.OPERATOR_LOST: "no heartbeat from the operator's client for {0:.0f} ms (ronaf stream ended?): feed hold; "
                       "ronaf stream --resume goes on",
}

# what a pause or stop on the path came from, in a few words (the reason of its feed hold)
_WHY = {2: "F/T stale", 3: "F/T silent", 8: "correction limit", 9: "envelope", 10: "force limit", 12: "patient DRB moved",
        13: "pause requested", 15: "stop requested", 17: "robot state stale", 18: "internal error", 20: "breakthrough",
        21: "operator's client lost", 22: "tracker silent", 23: "robot fault"}


_FAULT_NEXT = {0: "feed hold, then retract", 1: "feed hold, then stop", 2: "stopped"}  # online.step FAULT_*


def text(code: int, values, fault: str = "", reason: int = 0) -> str:
    """The sentence of an event (``values``: its numbers; ``reason``: the change's, which a pause or
    stop on the path names). A FAULT event says ``fault``, the error in words (else its code's,
    ``statemachine.ERRORS``)."""
    code, v = Say(int(code)), [float(x) for x in values]
    if code in (Say.AT_REST_PAUSED, Say.AT_REST_STOPPED):
        return _TEXTS[code].format(why=_WHY.get(int(reason), "no reason given"))
    if code == Say.FAULT:
        what = fault or ERRORS.get(int(v[1]), "internal error")
        return f"internal error in the cycle: {what}; {_FAULT_NEXT[int(v[0])]}"
    if code in (Say.ROBOT_FAULT, Say.ROBOT_FAULT_REFUSED):
        faults = ", ".join(name for bit, name in ROBOT_FAULTS.items() if int(v[0]) & bit) or f"flags {int(v[0])}"
        return _TEXTS[code].format(faults=faults, what="resume" if v[1] else "start")
    if code == Say.FT_REJECTED:
        age = "ever" if v[0] == float("inf") else f"{v[0]:.0f} ms"
        return _TEXTS[code].format(why=ft_rejection(int(v[1]), v[2:4]), age=age)
    return _TEXTS[code].format(*v)


def ft_rejection(code: int, values) -> str:
    """Why an F/T sample was refused, in words (code 0: it was not)."""
    return FT_REJECTIONS[int(code)].format(*(float(v) for v in values)) if code else ""
