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

import numpy as np

from ronaf.compensation.online.messages import RobotState, Status, TrackerPose, Wrench
from ronaf.compensation.service.ros2_names import ROS_TYPES, typestore
from ronaf.models.errors import RonafValueError

FUTURE_TOLERANCE_S = 0.5  # a stamp further ahead of the receiver's clock than this is refused


class Ros2Rejected(RonafValueError):
    """An incoming ROS 2 message ronaf does not take (the text says why)."""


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
        raise Ros2Rejected(f"{ROS_TYPES[role]}: malformed CDR ({type(e).__name__}: {e})") from None


def _encode(msg, role: str) -> bytes:
    return bytes(typestore().serialize_cdr(msg, ROS_TYPES[role]))


def _check_time(t: float, now: float | None, what: str) -> None:
    if not math.isfinite(t):
        raise Ros2Rejected(f"{what}: stamp is not finite")
    if now is not None and t > now + FUTURE_TOLERANCE_S:
        raise Ros2Rejected(f"{what}: stamp {t:.3f} s is {t - now:.3f} s in the future")


def encode_setpoint(q: np.ndarray, joint_names: tuple[str, ...]) -> bytes:
    """The joint setpoint (rad) for ros2_control's forward_command_controller: Float64MultiArray
    with one dimension labelled ``joints`` of len(joint_names), data in that order."""
    q = np.asarray(q, float)
    if q.shape != (len(joint_names),) or not np.all(np.isfinite(q)):
        raise RonafValueError(f"setpoint: {len(joint_names)} finite joint angles expected, got {q}")
    T = _types()
    layout = T["std_msgs/msg/MultiArrayLayout"](dim=[T["std_msgs/msg/MultiArrayDimension"](
        label="joints", size=len(q), stride=len(q))], data_offset=0)
    return _encode(T["std_msgs/msg/Float64MultiArray"](layout=layout, data=q), "setpoint")


def decode_joint_state(payload: bytes, joint_names: tuple[str, ...], seq: int, now: float | None = None) -> RobotState:
    """The robot's joint positions (rad) in ronaf's order from a JointState, matched by name."""
    m = _decode(payload, "joint_state")
    names = list(m.name)
    pos = np.asarray(m.position, float)
    if len(pos) != len(names):
        raise Ros2Rejected(f"JointState: {len(names)} names but {len(pos)} positions")
    missing = [n for n in joint_names if n not in names]
    if missing:
        raise Ros2Rejected(f"JointState: joints {missing} missing (got {names})")
    q = np.array([pos[names.index(n)] for n in joint_names])
    if not np.all(np.isfinite(q)):
        raise Ros2Rejected("JointState: a position is NaN or inf")
    t = _seconds(m.header)
    _check_time(t, now, "JointState")
    return RobotState(seq, t, q)


def decode_wrench(payload: bytes, frame_id: str, seq: int, now: float | None = None) -> Wrench:
    """The F/T wrench (N, N m) in the sensor frame; its header's frame must be ``frame_id``."""
    m = _decode(payload, "wrench")
    if m.header.frame_id != frame_id:
        raise Ros2Rejected(f"WrenchStamped: frame {m.header.frame_id!r}, expected {frame_id!r}")
    f, tq = m.wrench.force, m.wrench.torque
    w = np.array([f.x, f.y, f.z, tq.x, tq.y, tq.z], float)
    if not np.all(np.isfinite(w)):
        raise Ros2Rejected("WrenchStamped: a component is NaN or inf")
    t = _seconds(m.header)
    _check_time(t, now, "WrenchStamped")
    return Wrench(seq, t, seq, False, w)


def decode_pose(payload: bytes, frame_id: str, body: str, seq: int, now: float | None = None) -> TrackerPose:
    """A tracked body's pose in the tracker frame (m; quaternion w, x, y, z, unit)."""
    m = _decode(payload, "pose")
    if m.header.frame_id != frame_id:
        raise Ros2Rejected(f"PoseStamped ({body}): frame {m.header.frame_id!r}, expected {frame_id!r}")
    p = np.array([m.pose.position.x, m.pose.position.y, m.pose.position.z], float)
    o = m.pose.orientation
    quat = np.array([o.w, o.x, o.y, o.z], float)
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(quat))):
        raise Ros2Rejected(f"PoseStamped ({body}): a value is NaN or inf")
    n = float(np.linalg.norm(quat))
    if abs(n - 1.0) > 1e-3:
        raise Ros2Rejected(f"PoseStamped ({body}): quaternion norm {n:.4f}, not 1")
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
