"""Wire format of ronaf's zenoh messages: versioned, compact, little-endian binary (docs/PROTOCOL.md).

Every message starts with the same 16-byte header: magic b"RN", schema version (u8), message type
(u8), sequence number (u32), source timestamp (f64, s, the sender's clock). ``decode`` validates
everything on receipt (size, magic, version, type, finite values, ranges) and raises WireError,
whose ``kind`` says which check failed; nothing invalid is ever returned.
"""

from __future__ import annotations

import math
import struct
from enum import IntEnum

import numpy as np

from ronaf.compensation.online.messages import (  # noqa: F401 (the messages the wire carries, re-exported)
    BODIES,
    ROBOT_FAULTS,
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
from ronaf.models.errors import RonafValueError

MAGIC = b"RN"
VERSION = 1
HEADER = struct.Struct("<2sBBId")  # magic, version, type, seq, t_source
assert HEADER.size == 16


class MsgType(IntEnum):
    TRACKER_POSE = 1
    WRENCH = 2
    ROBOT_STATE = 3
    SETPOINT = 4
    CONTROL = 5
    STATUS = 6
    MAP = 7


class WireError(RonafValueError):
    """A message failed validation; ``kind`` in size, magic, version, type, nonfinite, range."""

    def __init__(self, kind: str, message: str) -> None:
        super().__init__(message)
        self.kind = kind



# bodies (after the header)
_TRACKER = struct.Struct("<BBHI3d4d")  # body, visible, pad, frame, p_OB (m), q_OB (w, x, y, z)
_WRENCH = struct.Struct("<II6d")  # counter, flags (bit 0 over-range), wrench in S (N, N m)
_ROBOT = struct.Struct("<I4x6d")  # flags (ROBOT_FAULTS), q_meas (rad)
_SETPOINT = struct.Struct("<IBxxx6d3d")  # plan index, state, q_set (rad), p_cmd_W (m)
_CONTROL = struct.Struct("<B7x")
_STATUS = struct.Struct("<BxHIH")  # state, pad, reason code, plan index, text length; then UTF-8 text

MAX_TEXT = 240
POS_LIMIT = 10.0  # m
FORCE_LIMIT = 1000.0  # N (physical sanity; the sensor range is checked by the safety layer)
TORQUE_LIMIT = 100.0  # N m
Q_LIMIT = 4 * math.pi  # rad
ROBOT_FLAGS_MASK = sum(ROBOT_FAULTS)  # the defined bits of a robot state's flags


def _hdr(t: MsgType, seq: int, ts: float) -> bytes:
    return HEADER.pack(MAGIC, VERSION, int(t), seq & 0xFFFFFFFF, float(ts))


def encode(msg) -> bytes:
    """Bytes of a message (see docs/PROTOCOL.md). Refuses NaN/inf: nothing non-finite is sent."""
    if isinstance(msg, Wrench):
        t, v = MsgType.WRENCH, (msg.counter & 0xFFFFFFFF, int(msg.overrange), *np.asarray(msg.wrench, float).tolist())
    elif isinstance(msg, RobotState):
        t, v = MsgType.ROBOT_STATE, (msg.flags, *np.asarray(msg.q, float).tolist())
    elif isinstance(msg, Setpoint):
        t, v = MsgType.SETPOINT, (msg.index, int(msg.state), *np.asarray(msg.q, float).tolist(),
                                  *np.asarray(msg.p_cmd_W, float).tolist())
    elif isinstance(msg, TrackerPose):
        t, v = MsgType.TRACKER_POSE, (BODIES.index(msg.body), int(msg.visible), 0, msg.frame & 0xFFFFFFFF,
                                      *np.asarray(msg.p, float).tolist(), *np.asarray(msg.quat, float).tolist())
    elif isinstance(msg, Control):
        out = _hdr(MsgType.CONTROL, msg.seq, msg.t_source) + _CONTROL.pack(int(msg.command))
        _validated(out, build=False)
        return out
    elif isinstance(msg, MapUpdate):
        return _encode_map(msg)
    elif isinstance(msg, Status):
        text = msg.text.encode("utf-8")[:MAX_TEXT]
        out = _hdr(MsgType.STATUS, msg.seq, msg.t_source) + _STATUS.pack(int(msg.state), msg.reason, msg.index, len(text)) + text
        _validated(out, build=False)
        return out
    else:
        raise WireError("type", f"cannot encode {type(msg).__name__}")
    # the sender validates too, on the very values it packs: never forward what a receiver would reject
    ts = float(msg.t_source)
    _check_timestamp(ts)
    if len(v) != _NVALUES[t]:
        raise WireError("size", f"{t.name.lower()}: {len(v)} values, {_NVALUES[t]} expected")
    _CHECK[t](v)
    return _WHOLE[t].pack(MAGIC, VERSION, t, msg.seq & 0xFFFFFFFF, ts, *v)


def _finite(kind_name: str, *vals: float) -> None:
    # the sum is finite exactly when every value is (a NaN or an inf propagates; the values that could
    # overflow it are far beyond every range check anyway): one C-level pass, this runs per message
    if not math.isfinite(sum(vals)):
        raise WireError("nonfinite", f"{kind_name}: NaN or inf in the payload")


_BODY = {MsgType.TRACKER_POSE: _TRACKER, MsgType.WRENCH: _WRENCH, MsgType.ROBOT_STATE: _ROBOT,
         MsgType.SETPOINT: _SETPOINT, MsgType.CONTROL: _CONTROL, MsgType.STATUS: _STATUS}
# header and body as one struct: one pack or unpack per message
_WHOLE = {t: struct.Struct(HEADER.format + b.format[1:]) for t, b in _BODY.items()}
_MSG_TYPES = {int(m): m for m in MsgType}
_MAX_STATE = max(State)
_STATES = tuple(State)  # by value: the states are 0..7 (State(i) costs a microsecond)
assert all(int(x) == i for i, x in enumerate(_STATES))


_NVALUES = {t: len(b.unpack(bytes(b.size))) for t, b in _BODY.items()}  # values per body


def _check_timestamp(ts: float) -> None:
    _finite("timestamp", ts)
    if ts < 0:
        raise WireError("range", f"negative source timestamp {ts}")


# The checks of one body's values (as unpacked, or as about to be packed): finite, in range. One
# function per type with the values unpacked by name: these run on every message, both ways.
def _check_tracker(v: tuple) -> None:
    b, vis, _, frame, px, py, pz, qw, qx, qy, qz = v
    if not math.isfinite(px + py + pz + qw + qx + qy + qz):
        raise WireError("nonfinite", "tracker pose: NaN or inf in the payload")
    if b >= len(BODIES) or vis > 1:
        raise WireError("range", f"tracker pose: body {b} / visible {vis} out of range")
    if vis and (max(abs(px), abs(py), abs(pz)) > POS_LIMIT or abs(math.hypot(qw, qx, qy, qz) - 1) > 1e-3):
        raise WireError("range", "tracker pose: position beyond 10 m or quaternion not of unit length")


def _check_wrench(v: tuple) -> None:
    counter, flags, fx, fy, fz, tx, ty, tz = v
    if not math.isfinite(fx + fy + fz + tx + ty + tz):
        raise WireError("nonfinite", "wrench: NaN or inf in the payload")
    if max(abs(fx), abs(fy), abs(fz)) > FORCE_LIMIT or max(abs(tx), abs(ty), abs(tz)) > TORQUE_LIMIT or flags > 1:
        raise WireError("range", "wrench: beyond any physical sensor range")


def _check_robot(v: tuple) -> None:
    flags, q1, q2, q3, q4, q5, q6 = v
    if not math.isfinite(q1 + q2 + q3 + q4 + q5 + q6):
        raise WireError("nonfinite", "robot state: NaN or inf in the payload")
    if max(abs(q1), abs(q2), abs(q3), abs(q4), abs(q5), abs(q6)) > Q_LIMIT:
        raise WireError("range", "robot state: joint angle beyond 4 pi")
    if flags & ~ROBOT_FLAGS_MASK:
        raise WireError("range", f"robot state: flags {flags:#x} beyond the defined bits {ROBOT_FLAGS_MASK:#x}")


def _check_setpoint(v: tuple) -> None:
    index, state, q1, q2, q3, q4, q5, q6, x, y, z = v
    if not math.isfinite(q1 + q2 + q3 + q4 + q5 + q6 + x + y + z):
        raise WireError("nonfinite", "setpoint: NaN or inf in the payload")
    if max(abs(q1), abs(q2), abs(q3), abs(q4), abs(q5), abs(q6)) > Q_LIMIT or max(abs(x), abs(y), abs(z)) > POS_LIMIT \
            or state > _MAX_STATE:
        raise WireError("range", "setpoint: value out of range")


_CHECK = {MsgType.TRACKER_POSE: _check_tracker, MsgType.WRENCH: _check_wrench, MsgType.ROBOT_STATE: _check_robot,
          MsgType.SETPOINT: _check_setpoint}


def decode(data: bytes):
    """Validate and decode one message; raises WireError saying what was wrong."""
    return _validated(data, build=True)


def _validated(data: bytes, build: bool):
    """Every check of ``decode``; the message object only when ``build`` (the sender's own check
    needs no object)."""
    if type(data) is not bytes:
        if not isinstance(data, (bytearray, memoryview)):
            raise WireError("type", "payload is not bytes")
        data = bytes(data)
    if len(data) < HEADER.size:
        raise WireError("size", f"{len(data)} bytes is shorter than the 16-byte header")
    if data[:2] != MAGIC:
        raise WireError("magic", f"bad magic {data[:2]!r}")
    if data[2] != VERSION:
        raise WireError("version", f"schema version {data[2]}, this ronaf speaks {VERSION}")
    t = _MSG_TYPES.get(data[3])
    if t is None:
        raise WireError("type", f"unknown message type {data[3]}")
    if t == MsgType.MAP:
        return _decode_map(data, build)
    check = _CHECK.get(t)
    whole = _WHOLE[t]
    if check is not None and len(data) == whole.size:  # the four fixed-size messages, in one unpack
        v = whole.unpack(data)
        seq, ts = v[3], v[4]
        _check_timestamp(ts)
        check(v[5:])
        if not build:
            return None
        if t == MsgType.WRENCH:
            return Wrench(seq, ts, v[5], bool(v[6] & 1), np.array(v[7:]))
        if t == MsgType.ROBOT_STATE:
            return RobotState(seq, ts, np.array(v[6:]), v[5])
        if t == MsgType.TRACKER_POSE:
            return TrackerPose(seq, ts, BODIES[v[5]], v[8], bool(v[6]), np.array(v[9:12]), np.array(v[12:]))
        return Setpoint(seq, ts, v[5], _STATES[v[6]], np.array(v[7:13]), np.array(v[13:]))
    _, _, _, seq, ts = HEADER.unpack_from(data)
    _check_timestamp(ts)
    n_body = len(data) - HEADER.size
    expect = _BODY[t]
    if t == MsgType.STATUS:
        if n_body < expect.size:
            raise WireError("size", f"status: {n_body} body bytes, at least {expect.size} expected")
    elif n_body != expect.size:
        raise WireError("size", f"{t.name.lower()}: {n_body} body bytes, {expect.size} expected")
    v = expect.unpack_from(data, HEADER.size)
    if t == MsgType.CONTROL:
        try:
            return Control(seq, ts, Command(v[0]))
        except ValueError:
            raise WireError("range", f"control: unknown command {v[0]}") from None
    state, reason, index, n = v
    if n_body != expect.size + n or n > MAX_TEXT or state > _MAX_STATE:
        raise WireError("size", "status: text length does not match the payload")
    try:
        text = data[HEADER.size + expect.size:].decode("utf-8")
    except UnicodeDecodeError:
        raise WireError("range", "status: text is not UTF-8") from None
    return Status(seq, ts, State(state), reason, index, text)


_MAP = struct.Struct("<I")  # point count; then count x 6 float32: x, y, z (m, I), force (N), index, breach
MAP_MAX_POINTS = 1_000_000


def _check_map_points(P: np.ndarray) -> None:
    """Every point's position and force finite, the position within 10 m (the index may be NaN)."""
    if not np.isfinite(P[:, :4]).all() or (np.abs(P[:, :3]) > POS_LIMIT).any():
        raise WireError("nonfinite", "map update: a point's position or force is not finite or beyond 10 m")


def _encode_map(msg: MapUpdate) -> bytes:
    P = np.ascontiguousarray(msg.points, dtype="<f4").reshape(-1, 6)
    if len(P) > MAP_MAX_POINTS:
        raise WireError("size", f"map update: {len(P)} points, at most {MAP_MAX_POINTS}")
    _check_map_points(P)
    _check_timestamp(float(msg.t_source))
    return _hdr(MsgType.MAP, msg.seq, msg.t_source) + _MAP.pack(len(P)) + P.tobytes()


def _decode_map(data: bytes, build: bool):
    _, _, _, seq, ts = HEADER.unpack_from(data)
    _check_timestamp(ts)
    if len(data) < HEADER.size + _MAP.size:
        raise WireError("size", "map update: no point count")
    (n,) = _MAP.unpack_from(data, HEADER.size)
    if n > MAP_MAX_POINTS or len(data) != HEADER.size + _MAP.size + 24 * n:
        raise WireError("size", f"map update: {len(data)} bytes for {n} points")
    P = np.frombuffer(data, dtype="<f4", count=6 * n, offset=HEADER.size + _MAP.size).reshape(n, 6)
    _check_map_points(P)
    return MapUpdate(seq, ts, P.astype(np.float64)) if build else None


def key(cell: str, *parts: str) -> str:
    """Key expression ronaf/<cell>/<parts...>; cell names are [A-Za-z0-9_-]."""
    if not cell or not all(c.isalnum() or c in "_-" for c in cell):
        raise RonafValueError(f"cell name must be letters, digits, _ or -, got {cell!r}")
    return "/".join(("ronaf", cell) + parts)
