"""ronaf's messages as ROS 2 messages in CDR (the ros2 wire profile), through rosbags' type store.

Outgoing: the joint setpoint (std_msgs/Float64MultiArray, the joints in the configured order), the
commanded burr centre (geometry_msgs/PointStamped) and the status (diagnostic_msgs/DiagnosticArray).
Incoming, validated as strictly as ronaf's own wire: the robot's joint state (sensor_msgs/JointState,
joints matched by name), the F/T wrench (geometry_msgs/WrenchStamped, its frame id checked) and the
tracker poses (geometry_msgs/PoseStamped, in the tracker frame). A malformed payload, a wrong frame
or joint set, a non-finite value or a stamp from the future raises ``Ros2Rejected`` naming why; the
caller counts it and forwards nothing.
"""

from __future__ import annotations

import math
from functools import lru_cache

import numpy as np

from ronaf.compensation.online.messages import RobotState, Status, TrackerPose, Wrench
from ronaf.compensation.service.ros2.names import ROS_TYPES, typestore
from ronaf.compensation.service.wire import FORCE_LIMIT, POS_LIMIT, Q_LIMIT, TORQUE_LIMIT, WireError
from ronaf.models.errors import RonafValueError

FUTURE_TOLERANCE_S = 0.5  # a stamp further ahead of the receiver's clock than this is refused


class Ros2Rejected(WireError):
    """An incoming ROS 2 message ronaf does not take; ``kind`` (cdr, frame, joints, nonfinite,
    future, range) is what the streamer counts, the text says why."""


def _types():
    return typestore().types


def stamp(t: float):
    """builtin_interfaces/Time of t (s)."""
    sec = math.floor(t)
    return _types()["builtin_interfaces/msg/Time"](sec=int(sec), nanosec=int(round((t - sec) * 1e9)) % 1_000_000_000)


def _header(t: float, frame_id: str):
    return _types()["std_msgs/msg/Header"](stamp=stamp(t), frame_id=frame_id)


def _seconds(h) -> float:
    return float(h.stamp.sec) + 1e-9 * float(h.stamp.nanosec)


def _decode(payload: bytes, role: str):
    try:
        return typestore().deserialize_cdr(bytes(payload), ROS_TYPES[role])
    except Exception as e:  # noqa: BLE001 - any malformed CDR: rosbags raises several kinds
        raise Ros2Rejected("cdr", f"{ROS_TYPES[role]}: malformed CDR ({type(e).__name__}: {e})") from None


def _encode(msg, role: str) -> bytes:
    return bytes(typestore().serialize_cdr(msg, ROS_TYPES[role]))


def _check_time(t: float, now: float | None, what: str) -> None:
    if not math.isfinite(t):
        raise Ros2Rejected("nonfinite", f"{what}: stamp is not finite")
    if now is not None and t > now + FUTURE_TOLERANCE_S:
        raise Ros2Rejected("future", f"{what}: stamp {t:.3f} s is {t - now:.3f} s in the future")
    if t < 0:
        raise Ros2Rejected("range", f"{what}: negative stamp {t}")


def encode_setpoint(q: np.ndarray, joint_names: tuple[str, ...]) -> bytes:
    """The joint setpoint (rad) for ros2_control's forward_command_controller: Float64MultiArray
    with one dimension labelled ``joints`` of len(joint_names), data in that order."""
    q = np.asarray(q, float)
    if q.shape != (len(joint_names),) or not math.isfinite(float(q.sum())):
        raise RonafValueError(f"setpoint: {len(joint_names)} finite joint angles expected, got {q}")
    return _encode(_types()["std_msgs/msg/Float64MultiArray"](layout=_layout(len(q)), data=q), "setpoint")


@lru_cache(maxsize=8)
def _layout(n: int):
    """The setpoint's layout: one dimension ``joints`` of n (the same every cycle)."""
    T = _types()
    return T["std_msgs/msg/MultiArrayLayout"](dim=[T["std_msgs/msg/MultiArrayDimension"](
        label="joints", size=n, stride=n)], data_offset=0)


def decode_joint_state(payload: bytes, joint_names: tuple[str, ...], seq: int, now: float | None = None) -> RobotState:
    """The robot's joint positions (rad) in ronaf's order from a JointState, matched by name."""
    m = _decode(payload, "joint_state")
    names = list(m.name)
    pos = np.asarray(m.position, float)
    if len(pos) != len(names):
        raise Ros2Rejected("joints", f"JointState: {len(names)} names but {len(pos)} positions")
    missing = [n for n in joint_names if n not in names]
    if missing:
        raise Ros2Rejected("joints", f"JointState: joints {missing} missing (got {names})")
    q = np.array([pos[names.index(n)] for n in joint_names])
    if not np.all(np.isfinite(q)):
        raise Ros2Rejected("nonfinite", "JointState: a position is NaN or inf")
    if np.max(np.abs(q)) > Q_LIMIT:
        raise Ros2Rejected("range", "JointState: a joint angle beyond 4 pi")
    t = _seconds(m.header)
    _check_time(t, now, "JointState")
    return RobotState(seq, t, q)


def decode_wrench(payload: bytes, frame_id: str, seq: int, now: float | None = None) -> Wrench:
    """The F/T wrench (N, N m) in the sensor frame; its header's frame must be ``frame_id``."""
    m = _decode(payload, "wrench")
    if m.header.frame_id != frame_id:
        raise Ros2Rejected("frame", f"WrenchStamped: frame {m.header.frame_id!r}, expected {frame_id!r}")
    f, tq = m.wrench.force, m.wrench.torque
    fx, fy, fz, tx, ty, tz = float(f.x), float(f.y), float(f.z), float(tq.x), float(tq.y), float(tq.z)
    if not math.isfinite(fx + fy + fz + tx + ty + tz):  # finite exactly when every component is
        raise Ros2Rejected("nonfinite", "WrenchStamped: a component is NaN or inf")
    if max(abs(fx), abs(fy), abs(fz)) > FORCE_LIMIT or max(abs(tx), abs(ty), abs(tz)) > TORQUE_LIMIT:
        raise Ros2Rejected("range", "WrenchStamped: beyond any physical sensor range")
    w = np.array((fx, fy, fz, tx, ty, tz))
    t = _seconds(m.header)
    _check_time(t, now, "WrenchStamped")
    return Wrench(seq, t, seq, False, w)


def decode_pose(payload: bytes, frame_id: str, body: str, seq: int, now: float | None = None) -> TrackerPose:
    """A tracked body's pose in the tracker frame (m; quaternion w, x, y, z, unit)."""
    m = _decode(payload, "pose")
    if m.header.frame_id != frame_id:
        raise Ros2Rejected("frame", f"PoseStamped ({body}): frame {m.header.frame_id!r}, expected {frame_id!r}")
    p = np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z], float)
    o = m.pose.orientation
    quat = np.array([o.w, o.x, o.y, o.z], float)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(quat))):
        raise Ros2Rejected("nonfinite", f"PoseStamped ({body}): a value is NaN or inf")
    n = float(np.linalg.norm(quat))
    if abs(n - 1.0) > 1e-3:
        raise Ros2Rejected("range", f"PoseStamped ({body}): quaternion norm {n:.4f}, not 1")
    if np.max(np.abs(p)) > POS_LIMIT:
        raise Ros2Rejected("range", f"PoseStamped ({body}): position beyond 10 m")
    t = _seconds(m.header)
    _check_time(t, now, "PoseStamped")
    return TrackerPose(seq, t, body, seq, True, p, quat / n)


def encode_burr(p: np.ndarray, t: float, frame_id: str) -> bytes:
    """The commanded burr centre (m) in ``frame_id`` at time t (s)."""
    T = _types()
    x, y, z = (float(v) for v in np.asarray(p, float))
    return _encode(T["geometry_msgs/msg/PointStamped"](header=_header(t, frame_id), point=T["geometry_msgs/msg/Point"](
        x=x, y=y, z=z)), "burr")


def encode_status(s: Status, node_name: str, level: int) -> bytes:
    """The stream's status as a DiagnosticArray of one DiagnosticStatus (level 0 OK, 1 WARN, 2
    ERROR) with the state, the reason and the plan index as key-values."""
    T = _types()
    kv = T["diagnostic_msgs/msg/KeyValue"]
    values = [kv(key="state", value=s.state.name.lower()), kv(key="reason", value=str(int(s.reason))),
              kv(key="plan_index", value=str(int(s.index)))]
    st = T["diagnostic_msgs/msg/DiagnosticStatus"](level=int(level), name=f"{node_name}: stream",
                                                   message=s.text, hardware_id=node_name, values=values)
    return _encode(T["diagnostic_msgs/msg/DiagnosticArray"](header=_header(s.t_source, ""), status=[st]), "status")


MAP_FIELDS = ("x", "y", "z", "force", "index", "breach")  # float32 each, in this order


def encode_map(points: np.ndarray, t: float, frame_id: str) -> bytes:
    """The local map's changed cells as a sensor_msgs/PointCloud2 (one row, unordered) in
    ``frame_id`` (the implant frame): float32 fields x, y, z (m), force (N), index (measured over
    predicted force, NaN where no cut was predicted), breach (1 in a breakthrough region)."""
    T = _types()
    P = np.ascontiguousarray(points, dtype="<f4").reshape(-1, len(MAP_FIELDS))
    pf = T["sensor_msgs/msg/PointField"]
    fields = [pf(name=n, offset=4 * i, datatype=7, count=1) for i, n in enumerate(MAP_FIELDS)]  # 7: FLOAT32
    msg = T["sensor_msgs/msg/PointCloud2"](header=_header(t, frame_id), height=1, width=len(P), fields=fields,
                                           is_bigendian=False, point_step=4 * len(MAP_FIELDS),
                                           row_step=4 * len(MAP_FIELDS) * len(P), data=np.frombuffer(P.tobytes(), np.uint8),
                                           is_dense=False)
    return _encode(msg, "map")


def decode_map(payload: bytes) -> np.ndarray:
    """The points (n, 6) of a PointCloud2 ``encode_map`` made."""
    m = _decode(payload, "map")
    if [f.name for f in m.fields] != list(MAP_FIELDS) or m.point_step != 4 * len(MAP_FIELDS):
        raise Ros2Rejected("range", "PointCloud2: not a ronaf map (fields x, y, z, force, index, breach as float32)")
    return np.frombuffer(bytes(m.data), "<f4").reshape(-1, len(MAP_FIELDS)).astype(float)


def decode_status(payload: bytes) -> tuple[str, int, int, str, int]:
    """(state, reason code, plan index, text, level) from a DiagnosticArray ``encode_status`` made."""
    m = _decode(payload, "status")
    if len(m.status) != 1:
        raise Ros2Rejected("range", f"DiagnosticArray: {len(m.status)} statuses, 1 expected")
    st = m.status[0]
    kv = {v.key: v.value for v in st.values}
    try:
        return kv["state"], int(kv["reason"]), int(kv["plan_index"]), st.message, int(st.level)
    except (KeyError, ValueError) as e:
        raise Ros2Rejected("range", f"DiagnosticArray: not a ronaf stream status ({e})") from None


# ------------------------------------------------------------------ the simulated cell's side
def decode_setpoint(payload: bytes, n_joints: int) -> np.ndarray:
    """The joint setpoint (rad) from a Float64MultiArray of ``n_joints`` finite values in range."""
    m = _decode(payload, "setpoint")
    q = np.asarray(m.data, float)
    if q.shape != (n_joints,):
        raise Ros2Rejected("joints", f"Float64MultiArray: {q.size} values, {n_joints} joints expected")
    if not np.all(np.isfinite(q)):
        raise Ros2Rejected("nonfinite", "Float64MultiArray: a value is NaN or inf")
    if np.max(np.abs(q)) > Q_LIMIT:
        raise Ros2Rejected("range", "Float64MultiArray: a joint angle beyond 4 pi")
    return q


def encode_joint_state(q: np.ndarray, joint_names: tuple[str, ...], t: float) -> bytes:
    """The robot's measured joint positions (rad) as joint_state_broadcaster publishes them."""
    return _encode(_types()["sensor_msgs/msg/JointState"](
        header=_header(t, ""), name=list(joint_names), position=np.asarray(q, float),
        velocity=np.zeros(0), effort=np.zeros(0)), "joint_state")


def encode_wrench(w: np.ndarray, t: float, frame_id: str) -> bytes:
    """A wrench (N, N m) in ``frame_id`` as force_torque_sensor_broadcaster publishes it."""
    T = _types()
    fx, fy, fz, tx, ty, tz = (float(v) for v in np.asarray(w, float))
    V = T["geometry_msgs/msg/Vector3"]
    return _encode(T["geometry_msgs/msg/WrenchStamped"](header=_header(t, frame_id), wrench=T["geometry_msgs/msg/Wrench"](
        force=V(x=fx, y=fy, z=fz), torque=V(x=tx, y=ty, z=tz))), "wrench")


def encode_pose(p: np.ndarray, quat: np.ndarray, t: float, frame_id: str) -> bytes:
    """A tracked body's pose (m; quaternion w, x, y, z) in ``frame_id``."""
    T = _types()
    x, y, z = (float(v) for v in np.asarray(p, float))
    qw, qx, qy, qz = (float(v) for v in np.asarray(quat, float))
    return _encode(T["geometry_msgs/msg/PoseStamped"](header=_header(t, frame_id), pose=T["geometry_msgs/msg/Pose"](
        position=T["geometry_msgs/msg/Point"](x=x, y=y, z=z),
        orientation=T["geometry_msgs/msg/Quaternion"](x=qx, y=qy, z=qz, w=qw))), "pose")


def encode_trigger_request() -> bytes:
    """An std_srvs/srv/Trigger request (it has no fields)."""
    return bytes(typestore().serialize_cdr(_types()["std_srvs/srv/Trigger_Request"](structure_needs_at_least_one_member=0),
                                           "std_srvs/srv/Trigger_Request"))


def decode_trigger_response(payload: bytes) -> tuple[bool, str]:
    """(success, message) of an std_srvs/srv/Trigger response."""
    try:
        m = typestore().deserialize_cdr(bytes(payload), "std_srvs/srv/Trigger_Response")
    except Exception as e:  # noqa: BLE001 - malformed CDR
        raise Ros2Rejected("cdr", f"Trigger response: malformed CDR ({e})") from None
    return bool(m.success), str(m.message)
