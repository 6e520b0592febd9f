"""ROS 2 names on zenoh as rmw_zenoh writes them: message types, their DDS names and RIHS01 hashes,
topic names and the data key expressions (the ros2 wire profile, docs/ROS2.md).

rmw_zenoh puts a topic's samples on ``<domain_id>/<topic without its leading slash>/<DDS type
name>/<RIHS01 type hash>``, e.g. ``0/joint_states/sensor_msgs::msg::dds_::JointState_/RIHS01_a13e...``.
The type hashes come from the message definitions of ROS 2 Jazzy (rosbags' type store computes them
from the definitions it ships: no hash is written down here).
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field
from functools import lru_cache

from ronaf.models.errors import RonafValueError

# what each of ronaf's roles carries on the ros2 profile, and the ros2_control conventions' topics
ROS_TYPES = {"setpoint": "std_msgs/msg/Float64MultiArray", "joint_state": "sensor_msgs/msg/JointState",
             "wrench": "geometry_msgs/msg/WrenchStamped", "pose": "geometry_msgs/msg/PoseStamped",
             "burr": "geometry_msgs/msg/PointStamped", "status": "diagnostic_msgs/msg/DiagnosticArray",
             "map": "sensor_msgs/msg/PointCloud2", "heartbeat": "std_msgs/msg/Empty"}
DEFAULT_TOPICS = {"setpoint": "/forward_position_controller/commands", "joint_state": "/joint_states",
                  "wrench": "/force_torque_sensor_broadcaster/wrench", "pose": "/tracker/{body}/pose",
                  "burr": "/ronaf/burr_command", "status": "/diagnostics", "map": "/ronaf/map",
                  "heartbeat": "/ronaf/heartbeat"}

_TYPE = re.compile(r"^([A-Za-z][A-Za-z0-9_]*)/(msg|srv)/([A-Z][A-Za-z0-9]*)$")
_TOPIC = re.compile(r"^/([A-Za-z_][A-Za-z0-9_]*)(/[A-Za-z_][A-Za-z0-9_]*)*$")


SERVICE_TYPE = "std_srvs/srv/Trigger"
DEFAULT_SERVICES = {"start": "/ronaf/start", "pause": "/ronaf/pause", "resume": "/ronaf/resume", "stop": "/ronaf/stop"}

# std_srvs/srv/Trigger, which rosbags' store lacks: the request, the response, the event rosidl
# generates for every service, and the service itself as rosidl describes it for its hash
_TRIGGER = {"Trigger_Request": "uint8 structure_needs_at_least_one_member",
            "Trigger_Response": "bool success\nstring message",
            "Trigger_Event": "service_msgs/ServiceEventInfo info\n{p}/Trigger_Request[<=1] request\n"
                             "{p}/Trigger_Response[<=1] response",
            "Trigger": "{p}/Trigger_Request request_message\n{p}/Trigger_Response response_message\n"
                       "{p}/Trigger_Event event_message"}
# service_msgs/msg/ServiceEventInfo as Jazzy defines it: its client_gid is uint8[16] (rosbags' Jazzy
# store has char[16], which gives another hash than the one every Jazzy service carries)
_SERVICE_EVENT_INFO = ("uint8 REQUEST_SENT=0\nuint8 REQUEST_RECEIVED=1\nuint8 RESPONSE_SENT=2\nuint8 RESPONSE_RECEIVED=3\n"
                       "uint8 event_type\nbuiltin_interfaces/Time stamp\nuint8[16] client_gid\nint64 sequence_number")


def _service_defs(pkg: str, parts: dict) -> dict:
    """Field definitions of a service's types under ``pkg/srv/`` (rosbags parses ``pkg/msg/`` names
    only: they are parsed there and renamed)."""
    from rosbags.typesys import get_types_from_msg

    def rename(x):
        if isinstance(x, str):
            return x.replace(f"{pkg}/msg/", f"{pkg}/srv/", 1) if x.startswith(f"{pkg}/msg/") else x
        if isinstance(x, (tuple, list)):
            return type(x)(rename(i) for i in x)
        return x

    defs = {}
    for name, text in parts.items():
        defs.update(get_types_from_msg(text.format(p=f"{pkg}/msg"), f"{pkg}/msg/{name}"))
    return {rename(k): rename(v) for k, v in defs.items()}


@lru_cache(maxsize=1)
def typestore():
    """rosbags' type store of ROS 2 Jazzy (message definitions, CDR, RIHS01), with std_srvs'
    Trigger request and response."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    defs = _service_defs("std_srvs", _TRIGGER)
    store.register({k: v for k, v in defs.items() if not k.endswith(("_Event", "/Trigger"))})
    return store


@lru_cache(maxsize=None)
def service_type_hash(pkg: str = "std_srvs", parts: tuple[tuple[str, str], ...] = ()) -> str:
    """The RIHS01 hash of a service type (default std_srvs/srv/Trigger; else ``parts``: (name,
    definition) of its Request, Response, Event and the service, as in ``_TRIGGER``), over the type
    description rosidl builds for it, with ServiceEventInfo as Jazzy has it."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    parts = dict(parts) or _TRIGGER
    store = get_typestore(Stores.EMPTY)
    store.register({"builtin_interfaces/msg/Time": typestore().fielddefs["builtin_interfaces/msg/Time"]})
    store.register(get_types_from_msg(_SERVICE_EVENT_INFO, "service_msgs/msg/ServiceEventInfo"))
    store.register(_service_defs(pkg, parts))
    name = next(k for k in parts if "_" not in k)
    return store.hash_rihs01(f"{pkg}/srv/{name}")


def dds_type_name(ros_type: str) -> str:
    """``pkg/msg/Name`` -> ``pkg::msg::dds_::Name_`` (the type field of rmw_zenoh's key expressions)."""
    m = _TYPE.match(ros_type)
    if not m:
        raise RonafValueError(f"not a ROS 2 type name (pkg/msg/Name): {ros_type!r}")
    return f"{m.group(1)}::{m.group(2)}::dds_::{m.group(3)}_"


@lru_cache(maxsize=None)
def type_hash(ros_type: str) -> str:
    """The RIHS01 hash of a message type (``RIHS01_`` and 64 hex digits), from its definition."""
    dds_type_name(ros_type)
    try:
        return typestore().hash_rihs01(ros_type)
    except KeyError:
        raise RonafValueError(f"unknown ROS 2 message type {ros_type!r}") from None


def schema_text(ros_type: str) -> str:
    """The message definition as MCAP's ``ros2msg`` schema encoding wants it: the type's own fields,
    then every type it uses after a line of ``=`` and ``MSG: pkg/Name``."""
    type_hash(ros_type)
    return typestore().generate_msgdef(ros_type, ros_version=2)[0]


def check_topic(name: str) -> str:
    """A fully qualified ROS 2 topic name (``/a/b_c``): RonafValueError naming what is wrong."""
    if not isinstance(name, str) or not _TOPIC.match(name):
        raise RonafValueError(f"not a fully qualified ROS 2 topic name: {name!r} (expected /name or /ns/name: "
                              "letters, digits and _, each part starting with a letter or _)")
    return name


def check_domain(domain_id: int) -> int:
    """A ROS 2 domain id (0-232): RonafValueError naming it otherwise."""
    if not isinstance(domain_id, int) or isinstance(domain_id, bool) or not 0 <= domain_id <= 232:
        raise RonafValueError(f"ROS_DOMAIN_ID must be an integer 0-232, got {domain_id!r}")
    return domain_id


def topic_key(domain_id: int, topic: str, ros_type: str) -> str:
    """The key expression rmw_zenoh publishes ``topic`` of ``ros_type`` on in ``domain_id``."""
    check_domain(domain_id)
    return f"{domain_id}/{check_topic(topic)[1:]}/{dds_type_name(ros_type)}/{type_hash(ros_type)}"


def qualify(topic: str, namespace: str = "") -> str:
    """A topic under a node's namespace: absolute names stay, relative ones go below ``namespace``."""
    if topic.startswith("/"):
        return check_topic(topic)
    ns = namespace.rstrip("/")
    return check_topic(f"{ns}/{topic}" if ns.startswith("/") else f"/{ns}/{topic}" if ns else f"/{topic}")


@dataclass(frozen=True)
class Ros2Settings:
    """The ``[ros2]`` table: the domain, the node's name and namespace; the robot's joint names as
    the controller knows them, in ronaf's joint order from base to wrist (None: the URDF's), and the
    order the setpoint's data carries them in (``command_joints``, forward_command_controller's
    ``joints``; None: that same order); the topics by role; and the frame ids the F/T wrench and the
    tracker poses must carry and the commanded burr is given in (the robot's base), and the local map's
    (the implant frame)."""

    domain_id: int = 0
    node_name: str = "ronaf"
    namespace: str = ""
    joint_names: tuple[str, ...] | None = None
    command_joints: tuple[str, ...] | None = None
    topics: dict = field(default_factory=lambda: DEFAULT_TOPICS | DEFAULT_SERVICES)
    sensor_frame: str = "ft_sensor"
    tracker_frame: str = "tracker"
    world_frame: str = "world"
    implant_frame: str = "implant"  # the local map's frame id (the implant frame I)

    @classmethod
    def from_config(cls, cfg: dict) -> "Ros2Settings":
        t = dict(cfg.get("ros2", {}))
        topics = dict(t.pop("topics", {}))
        unknown = (set(t) - set(cls.__dataclass_fields__)) | \
            {"topics." + k for k in set(topics) - set(DEFAULT_TOPICS) - set(DEFAULT_SERVICES)}
        if unknown:
            raise RonafValueError(f"[ros2]: unknown keys {sorted(unknown)} (known: {sorted(cls.__dataclass_fields__)}, "
                                  f"topics.{{{', '.join(list(DEFAULT_TOPICS) + list(DEFAULT_SERVICES))}}})")
        for k in ("joint_names", "command_joints"):
            if k in t:
                names = t[k]
                if not isinstance(names, list) or not names or not all(isinstance(n, str) and n for n in names) \
                        or len(set(names)) != len(names):
                    raise RonafValueError(f"[ros2] {k} must be a list of distinct names, got {names!r}")
                t[k] = tuple(names)
        s = cls(**t, topics=DEFAULT_TOPICS | DEFAULT_SERVICES | topics)
        if not re.match(r"^[A-Za-z_][A-Za-z0-9_]*$", s.node_name):
            raise RonafValueError(f"[ros2] node_name {s.node_name!r}: letters, digits and _, not starting with a digit")
        for role, name in s.topics.items():
            qualify(name.format(body="tool"), s.namespace)
        check_domain(s.domain_id)
        return s

    def key(self, role: str, body: str = "tool") -> str:
        """The data key expression of a role (and, for poses, a tracked body)."""
        return topic_key(self.domain_id, qualify(self.topics[role].format(body=body), self.namespace), ROS_TYPES[role])


# ------------------------------------------------------------------ the graph: liveliness tokens
ENTITY_KINDS = {"node": "NN", "publisher": "MP", "subscription": "MS", "service": "SS", "client": "SC"}
DEFAULT_QOS = "::,:,:,:,,"  # every field at rmw_zenoh's default: reliable, volatile, keep last 10, no deadline


def mangle(name: str) -> str:
    """A name as one key-expression chunk: every ``/`` written ``%`` (so an empty namespace ``/``
    is ``%``)."""
    return name.replace("/", "%")


def liveliness_token(domain_id: int, zid: str, node_id: int, entity_id: int, kind: str, node: str,
                     namespace: str = "/", enclave: str = "/", topic: str | None = None, ros_type: str | None = None,
                     qos: str = DEFAULT_QOS, hash_: str | None = None) -> str:
    """The liveliness token rmw_zenoh declares for an entity of the graph:
    ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<NN|MP|MS|SS|SC>/<enclave>/<namespace>/<node>``
    and, for a publisher, subscription, service or client, ``/<topic>/<DDS type>/<hash>/<qos>``,
    names mangled (``/`` -> ``%``). ``ros2 node list`` and ``ros2 topic list`` are built from these.
    ``hash_``: the type hash when it is not a message type's (a service's, ``service_type_hash``)."""
    if kind not in ENTITY_KINDS:
        raise RonafValueError(f"entity kind must be one of {', '.join(ENTITY_KINDS)}, got {kind!r}")
    parts = ["@ros2_lv", str(domain_id), zid, str(node_id), str(entity_id), ENTITY_KINDS[kind], mangle(enclave),
             mangle(namespace or "/"), mangle(node)]
    if kind != "node":
        if topic is None or ros_type is None:
            raise RonafValueError(f"a {kind}'s token needs its topic and type")
        parts += [mangle(check_topic(topic)), dds_type_name(ros_type), hash_ or type_hash(ros_type), qos]
    return "/".join(parts)


# ------------------------------------------------------------------ the attachment of every sample
GID_SIZE = 16


def encode_attachment(sequence_number: int, source_timestamp_ns: int, gid: bytes) -> bytes:
    """What rmw_zenoh attaches to every sample: zenoh's own serialization of ("sequence_number",
    int64, "source_timestamp", int64 ns, "source_gid", 16 bytes)."""
    import zenoh.ext as ze

    if len(gid) != GID_SIZE:
        raise RonafValueError(f"a source gid has {GID_SIZE} bytes, got {len(gid)}")
    return ze.z_serialize(("sequence_number", ze.Int64(sequence_number), "source_timestamp", ze.Int64(source_timestamp_ns),
                           "source_gid", tuple(ze.UInt8(b) for b in gid))).to_bytes()


def decode_attachment(data: bytes) -> tuple[int, int, bytes]:
    """(sequence number, source timestamp in ns, source gid) from an rmw_zenoh attachment;
    RonafValueError when it is not one."""
    data, o, out = bytes(data), 0, []
    for key, kind in (("sequence_number", "q"), ("source_timestamp", "q"), ("source_gid", "gid")):
        n, shift = 0, 0
        while True:  # the key's length, LEB128
            if o >= len(data):
                raise RonafValueError("attachment: truncated")
            b = data[o]
            o += 1
            n |= (b & 0x7F) << shift
            shift += 7
            if not b & 0x80:
                break
        if data[o:o + n] != key.encode():
            raise RonafValueError(f"attachment: {key!r} expected, got {data[o:o + n]!r}")
        o += n
        size = 8 if kind == "q" else GID_SIZE
        if o + size > len(data):
            raise RonafValueError("attachment: truncated")
        out.append(int.from_bytes(data[o:o + 8], "little", signed=True) if kind == "q" else data[o:o + size])
        o += size
    if o != len(data):
        raise RonafValueError(f"attachment: {len(data) - o} bytes after the gid")
    return out[0], out[1], out[2]
