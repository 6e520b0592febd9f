"""The simulated cell as message sources: CellStep -> wire messages (pure), and a closed loop that
drives the corrector and the cell without zenoh (for tests and the dry run's fast mode)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ronaf.compensation.service.wire import RobotState, TrackerPose, Wrench, quat_from_R
from ronaf.models.cell import CellStep


@dataclass
class Sequencer:
    """Per-topic sequence numbers."""

    seq: dict = field(default_factory=dict)

    def next(self, topic: str) -> int:
        self.seq[topic] = self.seq.get(topic, 0) + 1
        return self.seq[topic]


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


@dataclass
class Latest:
    """The newest valid sample per input, as the corrector wants them."""

    ft: Wrench | None = None
    robot: RobotState | None = None
    tracker: dict = field(default_factory=dict)

    def take(self, msg) -> None:
        if isinstance(msg, Wrench):
            if self.ft is None or msg.t_source >= self.ft.t_source:
                self.ft = msg
        elif isinstance(msg, RobotState):
            self.robot = msg
        elif isinstance(msg, TrackerPose):
            old = self.tracker.get(msg.body)
            if old is None or msg.frame >= old.frame:
                self.tracker[msg.body] = msg
