"""Taking samples from live streams, as pure state machines fed one sample at a time: when is a tip
still enough to take a landmark, when has it moved on to the next, and the assembly of every
calibration output into the one file ``ronaf serve --calibration`` reads.

Stillness test: a point (a pointer tip, a burr centre) is still when, over the last ``window_s`` of
samples (at least ``min_samples`` of them), every sample lies within ``tolerance`` of their mean.
With an optical tracker's 0.1-0.25 mm RMS jitter, 0.25 mm over 0.5 s takes a hand-held pointer
resting in a divot and refuses one still being placed. After a take, the point must move more than
``move_away`` from it before the next one can be taken, so one touch is never taken twice.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field

import numpy as np

from ronaf.models.errors import FileFormatError


@dataclass
class StillTaker:
    """Feed ``add(t, p)`` (s, m); it returns the mean of a still window when one is taken."""

    window_s: float = 0.5
    tolerance: float = 0.25e-3
    min_samples: int = 10
    move_away: float = 5e-3
    _buf: deque = field(default_factory=deque)
    _last_taken: np.ndarray | None = None
    armed: bool = True

    def spread(self) -> float:
        """The largest distance of the window's samples from their mean (m; inf when too few)."""
        if len(self._buf) < self.min_samples:
            return float("inf")
        P = np.array([p for _, p in self._buf])
        return float(np.max(np.linalg.norm(P - P.mean(axis=0), axis=1)))

    def add(self, t: float, p: np.ndarray) -> np.ndarray | None:
        p = np.asarray(p, float)
        if not np.all(np.isfinite(p)):
            return None
        if not self.armed:
            if np.linalg.norm(p - self._last_taken) > self.move_away:
                self.armed = True
                self._buf.clear()
            else:
                return None
        self._buf.append((t, p))
        while self._buf and self._buf[0][0] < t - self.window_s:
            self._buf.popleft()
        if self._buf[-1][0] - self._buf[0][0] < 0.9 * self.window_s or self.spread() > self.tolerance:
            return None
        taken = np.mean([q for _, q in self._buf], axis=0)
        self._last_taken, self.armed = taken, False
        self._buf.clear()
        return taken

    def lost(self) -> None:
        """The point is not seen: the window starts again."""
        self._buf.clear()


# ------------------------------------------------------------------ the calibration file
def _pose(doc: dict, name: str, path) -> np.ndarray:
    X = np.asarray(doc[name], float)
    if X.shape != (4, 4) or not np.all(np.isfinite(X)) or not np.allclose(X[3], [0, 0, 0, 1]):
        raise FileFormatError(f"{path}: {name} is not a finite 4x4 pose")
    return X


def kind_of(doc: dict, path) -> str:
    """What a calibration output holds: "pivot:<body>" (ronaf calibrate pivot), or the frames of a
    registration, e.g. "X_WO", "X_DI", "X_WI" (ronaf register)."""
    if "tip_offset" in doc:
        body = doc.get("body")
        if body not in ("pointer", "tool"):
            raise FileFormatError(f"{path}: a pivot calibration without its body: calibrate with --body pointer or "
                                  "--body tool")
        return f"pivot:{body}"
    frames = doc.get("frames", {})
    if isinstance(frames, dict) and {"A", "B"} <= set(frames):
        return f"X_{frames['A']}{frames['B']}"
    raise FileFormatError(f"{path}: neither a pivot calibration nor a registration (ronaf calibrate pivot, ronaf register)")


def assemble(docs: dict) -> dict:
    """The calibration ``ronaf serve --calibration`` reads, from {path: parsed JSON} of the
    outputs: X_MT (the burr centre in the tool marker's frame, from the tool's pivot), X_DI (the
    implant in the patient DRB's frame, from the patient registration), and, where given, X_WO and
    the pointer's tip. Each is named by the file it came from."""
    found: dict[str, tuple] = {}
    for path, doc in docs.items():
        k = kind_of(doc, path)
        if k in found:
            raise FileFormatError(f"{path} and {found[k][0]} both hold {k}")
        found[k] = (path, doc)
    if "pivot:tool" not in found:
        raise FileFormatError("no tool calibration (ronaf calibrate pivot --body tool ...): X_MT, the burr centre in the "
                              "tool marker's frame, comes from it")
    if "X_DI" not in found:
        have = found.get("X_WI")
        hint = (f" ({have[0]} holds X_WI, which needs the DRB's pose at registration: register with --live, or from "
                "points in the DRB frame D)") if have else ""
        raise FileFormatError("no patient registration in the DRB frame (X_DI, ronaf register with frames D and I)" + hint)
    tool_path, tool = found["pivot:tool"]
    X_MT = np.eye(4)
    X_MT[:3, 3] = np.asarray(tool["tip_offset"], float)
    if X_MT[:3, 3].shape != (3,) or not np.all(np.isfinite(X_MT[:3, 3])):
        raise FileFormatError(f"{tool_path}: tip_offset is not three finite numbers")
    reg_path, reg = found["X_DI"]
    out = {"X_MT": X_MT.tolist(), "X_DI": _pose(reg, "X_DI", reg_path).tolist(), "units": "m",
           "sources": {"X_MT": str(tool_path), "X_DI": str(reg_path)},
           "checks": {"tool_rms_error_m": tool.get("rms_error"), "tool_quality": tool.get("quality"),
                      "registration_fre_m": reg.get("fre"), "registration_tre_m": reg.get("tre"),
                      "registration_go": reg.get("go")}}
    if "X_WO" in found:
        p, d = found["X_WO"]
        out["X_WO"], out["sources"]["X_WO"] = _pose(d, "X_WO", p).tolist(), str(p)
        out["checks"]["robot_tracker_fre_m"] = d.get("fre")
    if "pivot:pointer" in found:
        p, d = found["pivot:pointer"]
        out["pointer_tip_offset"], out["sources"]["pointer"] = list(map(float, d["tip_offset"])), str(p)
    return out
