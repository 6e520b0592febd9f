"""The wire profiles: which key expressions the streamer and the simulated cell use and how their
messages are encoded. ``ronaf`` is ronaf's own binary layout on ``ronaf/<cell>/...``
(docs/PROTOCOL.md); ``ros2`` makes each a ROS 2 node of an rmw_zenoh graph (docs/ROS2.md). The
validation, safety and counting behind them are the same: a profile changes only encodings and names.

A profile hands each node a *port*: the inputs to subscribe (key, role, body), ``decode`` of an
input (raises WireError, whose kind is counted), the outputs of a message as (role, bytes), the
publishers, and the MCAP channel each key is recorded under.
"""

from __future__ import annotations

import itertools
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import numpy as np
import zenoh

from ronaf.compensation.online.messages import (
    BODIES,
    Command,
    Control,
    MapUpdate,
    RobotState,
    Setpoint,
    State,
    Status,
    TrackerPose,
    Wrench,
)
from ronaf.compensation.service.ros2 import codec as rc
from ronaf.compensation.service.ros2.names import DEFAULT_SERVICES, ROS_TYPES, Ros2Settings, schema_text
from ronaf.compensation.service.wire import WireError, decode, encode, key
from ronaf.models.errors import RonafValueError

PROFILES = ("ronaf", "ros2")


@dataclass(frozen=True)
class RecordChannel:
    """How a key is recorded in MCAP: the channel's topic, message encoding and schema."""

    topic: str
    encoding: str
    schema_name: str
    schema_encoding: str
    schema: bytes
    metadata: dict = field(default_factory=dict)


RONAF_CHANNEL = ("ronaf.wire", "ronaf-v1", b"see docs/PROTOCOL.md")


def ronaf_channel(k: str) -> RecordChannel:
    return RecordChannel(k, "ronaf-v1", RONAF_CHANNEL[0], RONAF_CHANNEL[1], RONAF_CHANNEL[2])


@dataclass(frozen=True)
class WireProfile:
    """The profile of a cell: ``name`` in PROFILES, the cell's name (ronaf's keys), the [ros2]
    settings, the joint names the ros2 profile matches joint states by (in ronaf's joint order;
    default: the URDF's), and the setpoint's joint order (``command_joints``; default the same)."""

    name: str = "ronaf"
    cell: str = "ronaf"
    ros2: Ros2Settings = field(default_factory=Ros2Settings)
    joint_names: tuple[str, ...] = ()
    command_joints: tuple[str, ...] = ()

    @property
    def command_order(self) -> np.ndarray:
        """Index into q (ronaf's order) of each entry of the setpoint's data."""
        return np.array([self.joint_names.index(n) for n in self.command_joints], dtype=int)

    @classmethod
    def from_config(cls, cfg: dict, profile: str | None = None, cell: str = "ronaf",
                    joint_names: tuple[str, ...] = ()) -> "WireProfile":
        """From a config's ``[wire] profile`` and ``[ros2]`` tables; ``profile`` (--wire) overrides."""
        table = dict(cfg.get("wire", {}))
        unknown = set(table) - {"profile"}
        if unknown:
            raise RonafValueError(f"[wire]: unknown keys {sorted(unknown)} (known: profile)")
        name = profile or table.get("profile", "ronaf")
        if name not in PROFILES:
            raise RonafValueError(f"wire profile must be one of {', '.join(PROFILES)}, got {name!r}")
        key(cell)  # checks the cell name
        s = Ros2Settings.from_config(cfg)
        names = s.joint_names or tuple(joint_names)
        command = s.command_joints or names
        if sorted(command) != sorted(names):
            raise RonafValueError(f"[ros2] command_joints {list(command)} must be the joint names {list(names)} in some order")
        return cls(name, cell, s, names, command)

    def streamer_port(self, session: zenoh.Session) -> "RonafStreamerPort | Ros2StreamerPort":
        return Ros2StreamerPort(session, self) if self.name == "ros2" else RonafStreamerPort(session, self.cell)

    def sim_port(self, session: zenoh.Session, node: str = "sim", stamp_offset: float = 0.0) -> "RonafSimPort | Ros2SimPort":
        """The port of a source of sensor messages: the simulated cell, or a driver (``node``: the
        ROS 2 node's name after ``<node_name>_``); ``stamp_offset`` (s) is added to every stamp."""
        if self.name == "ros2":
            return Ros2SimPort(session, self, node, stamp_offset)
        return RonafSimPort(session, self.cell, stamp_offset)


# ------------------------------------------------------------------ ronaf's own wire
AT_REST = frozenset({State.IDLE, State.PAUSED, State.STOPPED, State.FINISHED})  # a streamer not moving along its plan
_EXPECTED = {"wrench": Wrench, "state": RobotState, "control": Control, "pose": TrackerPose}
_SETPOINT_QOS = dict(congestion_control=zenoh.CongestionControl.BLOCK, priority=zenoh.Priority.REAL_TIME, express=True)


class RonafStreamerPort:
    """The streamer on ronaf's wire: inputs ``ronaf/<cell>/{ft/wrench, robot/state, control,
    tracker/<body>/pose}``, outputs ``robot/setpoint`` and ``status``."""

    name = "ronaf"

    def __init__(self, session: zenoh.Session, cell: str) -> None:
        self.session, self.cell = session, cell
        self.inputs = [(key(cell, "ft", "wrench"), "wrench", None), (key(cell, "robot", "state"), "state", None),
                       (key(cell, "control"), "control", None)] + \
            [(key(cell, "tracker", b, "pose"), "pose", b) for b in BODIES]
        # setpoints are never dropped by zenoh (BLOCK): a lost setpoint is a gap at the controller;
        # a blocked put shows up as a late tick, which the deadline monitor counts
        self.publishers = {"setpoint": session.declare_publisher(key(cell, "robot", "setpoint"), **_SETPOINT_QOS),
                           "status": session.declare_publisher(key(cell, "status")),
                           "map": session.declare_publisher(key(cell, "map"))}
        self.keys = {"setpoint": key(cell, "robot", "setpoint"), "status": key(cell, "status"), "map": key(cell, "map")}

    def subscribe(self, k: str, role: str, body: str | None, handler):
        return self.session.declare_subscriber(k, handler)

    def decode(self, role: str, body: str | None, data: bytes, now: float | None):
        msg = decode(data)
        if not isinstance(msg, _EXPECTED[role]):
            raise WireError("type", f"{type(msg).__name__} on the {role} key")
        if body is not None and msg.body != body:
            raise WireError("range", f"tracker body {msg.body} on the {body} key")
        return msg

    def outputs(self, msg: Setpoint | Status | MapUpdate) -> list[tuple[str, bytes]]:
        role = "setpoint" if isinstance(msg, Setpoint) else ("map" if isinstance(msg, MapUpdate) else "status")
        return [(role, encode(msg))]

    def channel(self, k: str) -> RecordChannel:
        return ronaf_channel(k)

    def declare_controls(self, on_command: Callable[[Command, dict], tuple[bool, str]]) -> list:
        return []  # the control key is one of the inputs

    def start_refusal(self) -> str | None:
        return None

    def close(self) -> None:
        for p in self.publishers.values():
            p.undeclare()


class RonafSimPort:
    """The simulated cell (or a sensor driver) on ronaf's wire: takes ``robot/setpoint``, publishes
    its sensors' messages."""

    name = "ronaf"

    def __init__(self, session: zenoh.Session, cell: str, stamp_offset: float = 0.0) -> None:
        self.session, self.cell, self.stamp_offset = session, cell, stamp_offset
        self.setpoint_key = key(cell, "robot", "setpoint")
        self._pubs: dict[str, zenoh.Publisher] = {}

    def subscribe_setpoint(self, handler):
        return self.session.declare_subscriber(self.setpoint_key, handler)

    def decode_setpoint(self, data: bytes) -> tuple[np.ndarray, bool | None]:
        """The joints (rad) and whether the streamer that sent them is at rest (not moving along the
        plan: idle, paused, stopped, finished)."""
        msg = decode(data)
        if not isinstance(msg, Setpoint):
            raise WireError("type", "not a setpoint")
        return msg.q, msg.state in AT_REST

    def publish(self, suffix: str, msg) -> tuple[str, bytes]:
        """Publish one of the cell's messages (``ft/wrench``, ``robot/state``, ``tracker/<body>/pose``);
        returns (key, bytes) for the recording."""
        k = f"ronaf/{self.cell}/{suffix}"
        if self.stamp_offset:
            msg = replace(msg, t_source=msg.t_source + self.stamp_offset)
        p = self._pubs.get(k)
        if p is None:
            p = self._pubs[k] = self.session.declare_publisher(k, express=True, congestion_control=zenoh.CongestionControl.BLOCK)
        data = encode(msg)
        p.put(data)
        return k, data

    def channel(self, k: str) -> RecordChannel:
        return ronaf_channel(k)

    def close(self) -> None:
        for p in self._pubs.values():
            p.undeclare()


# ------------------------------------------------------------------ ROS 2 over rmw_zenoh
def ros2_channel(k: str, topic: str, role: str) -> RecordChannel:
    t = ROS_TYPES[role]
    return RecordChannel(topic, "cdr", t, "ros2msg", schema_text(t).encode(), {"zenoh_key": k})


LEVELS = {State.IDLE: 0, State.RUNNING: 0, State.HOLD: 1, State.FEED_HOLD: 1, State.RETRACT: 1, State.PAUSED: 1,
          State.STOPPED: 2, State.FINISHED: 0}


def status_level(s: Status) -> int:
    """The diagnostic level of a status: OK while running or done, WARN while holding or paused,
    ERROR when stopped (a stop request included: the cut is not finished)."""
    return LEVELS[s.state]


class Ros2StreamerPort:
    """The streamer as the ROS 2 node ``[ros2] node_name``: subscribes the joint states, the wrench
    and the tracker poses, publishes the setpoint, the commanded burr and /diagnostics, serves the
    Trigger services start, pause, resume and stop."""

    name = "ros2"

    def __init__(self, session: zenoh.Session, profile: WireProfile) -> None:
        from ronaf.compensation.service.ros2.node import Ros2Node

        s = self.settings = profile.ros2
        if not profile.joint_names:
            raise RonafValueError("the ros2 profile needs the robot's joint names ([ros2] joint_names or the URDF's)")
        self.joint_names, self.command_joints, self.order = profile.joint_names, profile.command_joints, profile.command_order
        self.node = Ros2Node(session, s.domain_id, s.node_name, s.namespace)
        self._seq = itertools.count(1)
        self.inputs = [(self.node.key(s.topics["wrench"], ROS_TYPES["wrench"]), "wrench", None),
                       (self.node.key(s.topics["joint_state"], ROS_TYPES["joint_state"]), "joint_state", None)] + \
            [(self.node.key(s.topics["pose"].format(body=b), ROS_TYPES["pose"]), "pose", b) for b in BODIES]
        self._topics = {k: (s.topics[r].format(body=b or ""), r) for k, r, b in self.inputs}
        self.publishers = {r: self.node.publisher(s.topics[r], ROS_TYPES[r], **(_SETPOINT_QOS if r == "setpoint" else {}))
                           for r in ("setpoint", "burr", "status", "map")}
        self.keys = {r: p.key for r, p in self.publishers.items()}
        self._topics |= {p.key: (p.topic, r) for r, p in self.publishers.items()}
        self._listeners = 0
        self._watch = None
        self.on_listeners_lost: Callable[[], None] | None = None

    def subscribe(self, k: str, role: str, body: str | None, handler):
        return self.node.subscriber(self._topics[k][0], ROS_TYPES[role], handler)

    def decode(self, role: str, body: str | None, data: bytes, now: float | None):
        s, seq = self.settings, next(self._seq)
        if role == "wrench":
            return rc.decode_wrench(data, s.sensor_frame, seq, now)
        if role == "joint_state":
            return rc.decode_joint_state(data, self.joint_names, seq, now)
        return rc.decode_pose(data, s.tracker_frame, body, seq, now)

    def outputs(self, msg: Setpoint | Status | MapUpdate) -> list[tuple[str, bytes]]:
        if isinstance(msg, MapUpdate):
            return [("map", rc.encode_map(msg.points, msg.t_source, self.settings.implant_frame))]
        if isinstance(msg, Setpoint):
            return [("setpoint", rc.encode_setpoint(np.asarray(msg.q)[self.order], self.command_joints)),
                    ("burr", rc.encode_burr(msg.p_cmd_W, msg.t_source, self.settings.world_frame))]
        return [("status", rc.encode_status(msg, self.settings.node_name, status_level(msg)))]

    def channel(self, k: str) -> RecordChannel:
        topic, role = self._topics.get(k, (None, None))
        return ronaf_channel(k) if topic is None else ros2_channel(k, self.node.qualified(topic), role)

    def declare_controls(self, on_command: Callable[[Command, dict], tuple[bool, str]]) -> list:
        """The Trigger services; each calls ``on_command(command, requester)`` and answers with its
        (success, message); the heartbeat topic calls ``on_command(Command.HEARTBEAT, {})``.
        The setpoint's subscribers are watched from here on: when the last one goes during a run,
        ``on_listeners_lost`` is called."""
        services = []
        for name, command in (("start", Command.START), ("pause", Command.PAUSE), ("resume", Command.RESUME),
                              ("stop", Command.STOP)):
            services.append(self.node.service(self.settings.topics.get(name, DEFAULT_SERVICES[name]),
                                              lambda _req, who, c=command: on_command(c, who)))
        # the operator's heartbeat (std_msgs/msg/Empty, e.g. ros2 topic pub -r 10 /ronaf/heartbeat std_msgs/msg/Empty)
        services.append(self.node.subscriber(self.settings.topics["heartbeat"], ROS_TYPES["heartbeat"],
                                             lambda _sample: on_command(Command.HEARTBEAT, {})))
        self._watch = self.node.watch_subscribers(self.settings.topics["setpoint"], ROS_TYPES["setpoint"], self._on_listeners)
        return services

    def _on_listeners(self, n: int) -> None:
        lost = self._listeners > 0 and n == 0
        self._listeners = n
        if lost and self.on_listeners_lost is not None:
            self.on_listeners_lost()

    def start_refusal(self) -> str | None:
        """Why a start is refused: nobody subscribes to the setpoint topic (no controller listens)."""
        if self.node.subscribers_of(self.settings.topics["setpoint"], ROS_TYPES["setpoint"], timeout=0.5):
            return None
        return (f"no subscriber of {self.node.qualified(self.settings.topics['setpoint'])} in ROS domain "
                f"{self.settings.domain_id}: is the forward_position_controller active?")

    def close(self) -> None:
        if self._watch is not None:
            self._watch.undeclare()
        for p in self.publishers.values():
            p.undeclare()
        self.node.close()


class Ros2SimPort:
    """The simulated cell as the ROS 2 node ``<node_name>_sim``: the robot (subscribes the setpoint,
    publishes /joint_states), the F/T (the wrench in the sensor frame) and the tracker (each visible
    body's pose in the tracker frame; an occluded body is not published, as a tracker driver does;
    an over-range wrench is not published either: WrenchStamped cannot say it, and the streamer
    treats the missing samples as stale). Also the port of a sensor driver (node ``<node_name>_<node>``).
    Stamps are the messages' plus ``stamp_offset`` (the simulated cell: the wall-clock time it
    started, so stamps are ROS time)."""

    name = "ros2"

    def __init__(self, session: zenoh.Session, profile: WireProfile, node: str = "sim", stamp_offset: float = 0.0) -> None:
        from ronaf.compensation.service.ros2.node import Ros2Node

        self.settings = s = profile.ros2
        self.joint_names, self.order = profile.joint_names, profile.command_order
        self.node = Ros2Node(session, s.domain_id, f"{s.node_name}_{node}", s.namespace)
        self.setpoint_key = self.node.key(s.topics["setpoint"], ROS_TYPES["setpoint"])
        self.stamp_offset = stamp_offset
        self._pubs: dict[str, object] = {}
        self._topics: dict[str, tuple[str, str]] = {}

    def subscribe_setpoint(self, handler):
        return self.node.subscriber(self.settings.topics["setpoint"], ROS_TYPES["setpoint"], handler)

    def decode_setpoint(self, data: bytes) -> tuple[np.ndarray, bool | None]:
        """The joints (rad) in the cell's order; whether the streamer is at rest is not on this wire
        (None)."""
        q = np.empty(len(self.joint_names))
        q[self.order] = rc.decode_setpoint(data, len(self.joint_names))
        return q, None

    def _pub(self, role: str, body: str | None):
        topic = self.settings.topics[role].format(body=body or "")
        p = self._pubs.get(topic)
        if p is None:
            p = self._pubs[topic] = self.node.publisher(topic, ROS_TYPES[role], express=True,
                                                        congestion_control=zenoh.CongestionControl.BLOCK)
            self._topics[p.key] = (p.topic, role)
        return p

    def publish(self, suffix: str, msg) -> tuple[str, bytes] | None:
        s, t = self.settings, msg.t_source + self.stamp_offset
        if isinstance(msg, Wrench):
            if msg.overrange:
                return None
            p, data = self._pub("wrench", None), rc.encode_wrench(msg.wrench, t, s.sensor_frame)
        elif isinstance(msg, RobotState):
            p, data = self._pub("joint_state", None), rc.encode_joint_state(msg.q, self.joint_names, t)
        elif isinstance(msg, TrackerPose):
            if not msg.visible:
                return None
            p, data = self._pub("pose", msg.body), rc.encode_pose(msg.p, msg.quat, t, s.tracker_frame)
        else:
            raise RonafValueError(f"the simulated cell does not publish {type(msg).__name__}")
        p.put(data)
        return p.key, data

    def channel(self, k: str) -> RecordChannel:
        topic, role = self._topics.get(k, (None, None))
        return ronaf_channel(k) if topic is None else ros2_channel(k, topic, role)

    def close(self) -> None:
        for p in self._pubs.values():
            p.undeclare()
        self.node.close()



class Listener:
    """A client's view of the cell's sensors on either profile: the tracker poses of ``bodies`` and
    the robot's joint state, decoded and validated as the streamer does, handed to ``on_msg``
    (TrackerPose or RobotState) from zenoh's threads; what does not decode is counted in
    ``rejected``. On ros2 it is the node ``<node_name>_<node>``."""

    def __init__(self, session: zenoh.Session, profile: WireProfile, on_msg, bodies=BODIES, robot: bool = False,
                 node: str = "calibrate") -> None:
        self.on_msg, self.rejected, self.subs, self.node = on_msg, {}, [], None
        self._seq = itertools.count(1)
        if profile.name == "ros2":
            from ronaf.compensation.service.ros2.node import Ros2Node

            s = profile.ros2
            self.node = Ros2Node(session, s.domain_id, f"{s.node_name}_{node}", s.namespace)
            for b in bodies:
                self.subs.append(self.node.subscriber(s.topics["pose"].format(body=b), ROS_TYPES["pose"], self._cb(
                    lambda d, b=b: rc.decode_pose(d, s.tracker_frame, b, next(self._seq)))))
            if robot:
                self.subs.append(self.node.subscriber(s.topics["joint_state"], ROS_TYPES["joint_state"], self._cb(
                    lambda d: rc.decode_joint_state(d, profile.joint_names, next(self._seq)))))
        else:
            for b in bodies:
                self.subs.append(session.declare_subscriber(key(profile.cell, "tracker", b, "pose"), self._cb(
                    lambda d, b=b: self._ronaf(d, TrackerPose, b))))
            if robot:
                self.subs.append(session.declare_subscriber(key(profile.cell, "robot", "state"), self._cb(
                    lambda d: self._ronaf(d, RobotState, None))))

    @staticmethod
    def _ronaf(data: bytes, kind, body):
        msg = decode(data)
        if not isinstance(msg, kind) or (body is not None and msg.body != body):
            raise WireError("type", f"{type(msg).__name__} where a {kind.__name__} was expected")
        return msg

    def _cb(self, decoder):
        def on_sample(sample) -> None:
            try:
                msg = decoder(sample.payload.to_bytes())
            except WireError as e:
                self.rejected[e.kind] = self.rejected.get(e.kind, 0) + 1
                return
            self.on_msg(msg)

        return on_sample

    def close(self) -> None:
        for s in self.subs:
            s.undeclare()
        if self.node is not None:
            self.node.close()
