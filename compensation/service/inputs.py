"""What the streamer keeps of its inputs between cycles: the newest valid sample per input (``Latest``)
and the sequence numbers of what a node publishes (``Sequencer``)."""

from __future__ import annotations

from dataclasses import dataclass, field

from ronaf.compensation.online.messages import RobotState, TrackerPose, Wrench


@dataclass
class Sequencer:
    """Per-topic sequence numbers."""

    seq: dict = field(default_factory=dict)

    def next(self, topic: str) -> int:
        self.seq[topic] = self.seq.get(topic, 0) + 1
        return self.seq[topic]


@dataclass
class Latest:
    """The newest valid sample per input, as the corrector wants them: the F/T sample with the
    newest source time, the last robot state, per tracked body the newest frame."""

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
