"""What the corrector remembers, as Python reads it (``StateView`` over the compiled step's state
record), and what a step returns (``StepOut``)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ronaf.compensation.online.messages import State
from ronaf.compensation.online.records import REJECTED
from ronaf.compensation.online.safety import Reason

_FT_STATES = ("stop", "hold", "fresh")  # online.phases FT_STOP, FT_HOLD, FT_FRESH
_ENUMS = {"mode": State, "after_feed_hold": State, "retract_then": State, "reason": Reason}


class StateView:
    """Read access to the corrector's state record (records.state_dtype) by its field names: the
    states and reasons as their enums, ``ft_state`` as "fresh", "hold" or "stop", ``rejected`` as a
    dict by kind, ``tare`` None until the first sample, ``drb`` the patient reference's pose once
    taken (else None), vectors as copies. ``record`` is the record itself."""

    def __init__(self, record: np.ndarray) -> None:
        object.__setattr__(self, "record", record)

    def __getattr__(self, name: str):
        s = self.record[0]
        if name in _ENUMS:
            return _ENUMS[name](int(s[name]))
        if name == "ft_state":
            return _FT_STATES[int(s["ft_state"])]
        if name == "rejected":
            return {k: int(v) for k, v in zip(REJECTED, s["rejected"]) if v}
        if name == "tare":
            return s["tare"].copy() if s["tare_set"] else None
        if name == "drb":
            return s["drb_ref"].copy() if s["drb_set"] else None
        if name not in self.record.dtype.names:
            raise AttributeError(f"the corrector's state has no {name!r}")
        v = s[name]
        if isinstance(v, np.ndarray):
            return v.copy()
        if self.record.dtype[name] == np.uint8:
            return bool(v)
        return v.item() if hasattr(v, "item") else v

    def __setattr__(self, name: str, value) -> None:
        self.record[0][name] = value

    def __repr__(self) -> str:
        return f"StateView(mode={self.mode.name}, tau={self.tau:.3f}, reason={self.reason.name})"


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
