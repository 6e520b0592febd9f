"""The stream's safety rules: their limits (``SafetyLimits``, the [safety] table) and the reason codes
every change of state carries (``Reason``). The rules themselves run in the compiled cycle: stale and
bad samples in ``online.phases``, the envelope in ``online.envelope``, breakthrough in
``online.navigation`` (docs/PROTOCOL.md has the order in which a cycle applies them).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from ronaf.models.errors import RonafValueError


class Reason(IntEnum):
    NONE = 0
    STARTED = 1
    FT_STALE_HOLD = 2
    FT_STALE_FEED_HOLD = 3
    FT_RECOVERED = 4
    TRACKER_STALE = 5
    TRACKER_RECOVERED = 6
    BAD_SAMPLE = 7
    CORRECTION_LIMIT = 8
    ENVELOPE = 9
    FORCE_LIMIT = 10
    RETRACTED = 11
    DRB_MOVED = 12
    PAUSE_REQUEST = 13
    RESUME_REQUEST = 14
    STOP_REQUEST = 15
    FINISHED = 16
    ROBOT_STALE = 17
    INTERNAL_ERROR = 18  # an exception inside a cycle: feed hold, then stopped (retract over the force limit)
    ENVELOPE_CLAMP = 19  # the online correction clamped to the envelope (the state does not change)
    BREAKTHROUGH = 20  # the burr left bone: retract along the tool axis, then paused; resume skips the region
    OPERATOR_LOST = 21  # the operator's client fell silent (no heartbeat): feed hold, paused
    TRACKER_SILENT = 22  # no frame of any tracked body (the tracker or its driver died): feed hold, paused
    ROBOT_FAULT = 23  # the robot's controller reports a fault (e-stop, error, motion not possible): feed hold, paused


@dataclass(frozen=True)
class SafetyLimits:
    """Limits of the stream (SI). Stale F/T: older than ``ft_hold_cycles`` periods -> hold the last
    correction, until it has been fresh for ``ft_recover_cycles`` periods in a row; older than
    ``ft_stop_cycles`` -> feed hold. ``operator_timeout`` (s; None: off): a run started from another
    process (a control message, a ROS 2 service) needs the operator's heartbeat (``ronaf stream``
    sends one every 0.1 s): none for this long -> feed hold, paused. Tracker older than ``tracker_stale_periods``
    of its period -> tracker correction off (an occlusion); with the tracker correction on, no frame
    of any body for ``tracker_silent_cycles`` periods (the tracker itself gone) -> feed hold,
    paused. ``max_correction`` (m) beyond -> stop; the correction changes at most
    ``max_correction_rate`` (m/s). ``envelope_margin`` (m): the expected burr centre
    must stay within it of a planned burr centre. |F| above ``force_limit`` (N) -> feed hold, then
    retract ``retract_distance`` (m) along the tool axis at ``retract_speed`` (m/s). F/T samples above
    ``ft_range`` (N) or changing faster than ``max_force_rate`` (N/s) are rejected. DRB moved by more
    than ``drb_translation`` (m) / ``drb_rotation`` (rad) -> pause. ``unloaded_margin`` (m; None: off):
    the command never puts the unloaded burr (where it goes when the force vanishes) farther than this
    from a planned burr centre; a lead beyond it (pre-compensation and online correction together)
    is pulled back toward the nearest planned centre, so a burr that breaks out of the stock springs
    no farther than this beyond the planned bed, at the cost of the accuracy the lead was for."""

    dt: float = 0.004
    ft_hold_cycles: int = 5
    ft_stop_cycles: int = 25
    ft_recover_cycles: int = 10
    tracker_period: float = 1 / 60
    tracker_stale_periods: int = 4
    max_correction: float = 1.0e-3
    max_correction_rate: float = 5.0e-3
    envelope_margin: float = 0.5e-3
    force_limit: float = 35.0
    ft_range: float = 63.0
    max_force_rate: float = 20000.0
    retract_distance: float = 5.0e-3
    retract_speed: float = 5.0e-3
    drb_translation: float = 1.0e-3
    drb_rotation: float = np.radians(1.0)
    robot_stale_cycles: int = 25
    tracker_silent_cycles: int = 25
    unloaded_margin: float | None = None
    operator_timeout: float | None = 0.5

    def __post_init__(self) -> None:
        if not self.ft_stop_cycles > self.ft_hold_cycles >= 1:
            raise RonafValueError("need ft_stop_cycles > ft_hold_cycles >= 1")
        if not self.tracker_silent_cycles >= 1:
            raise RonafValueError(f"safety limit tracker_silent_cycles must be >= 1, got {self.tracker_silent_cycles}")
        if not self.ft_recover_cycles >= 1:
            raise RonafValueError(f"safety limit ft_recover_cycles must be >= 1, got {self.ft_recover_cycles}")
        if self.operator_timeout is not None and not self.operator_timeout > 0:
            raise RonafValueError(f"safety limit operator_timeout must be > 0 (or None: off), got {self.operator_timeout}")
        for k in ("dt", "max_correction", "max_correction_rate", "envelope_margin", "force_limit", "retract_speed"):
            if not getattr(self, k) > 0:
                raise RonafValueError(f"safety limit {k} must be > 0")
        if self.unloaded_margin is not None and not self.unloaded_margin > 0:
            raise RonafValueError(f"safety limit unloaded_margin must be > 0 (or None: off), got {self.unloaded_margin}")
