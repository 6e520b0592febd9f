"""Recording every message of a run to MCAP, and reading it back (``ronaf replay``).

Each zenoh key becomes an MCAP channel. On ronaf's wire its message encoding is ``ronaf-v1`` (the
binary layout of docs/PROTOCOL.md) and its topic the key; on the ros2 profile the channel is the ROS 2
topic with ``cdr`` messages under a ``ros2msg`` schema (the message definition), as ``ros2 bag`` and
Foxglove write and read them, the zenoh key in the channel's metadata. Log time is the receive time
on the recording host, publish time the message's source timestamp. The file is written to a
temporary name and renamed when closed, so a reader never sees half a recording under the final
name; ``read_recording`` on a run still going reads the complete chunks written so far and says so.
"""

from __future__ import annotations

import json
import os
import struct
import threading
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import EndOfFile, McapError
from mcap.reader import make_reader
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import Writer

from ronaf.compensation.service.profiles import RecordChannel, ronaf_channel
from ronaf.compensation.service.ros2_codec import decode_status
from ronaf.compensation.service.ros2_names import ROS_TYPES, schema_text, typestore
from ronaf.compensation.service.wire import WireError, decode
from ronaf.models.errors import RonafValueError

ENCODING = "ronaf-v1"
CHUNK_SIZE = 256 * 1024  # bytes: a run still going is readable up to its last complete chunk


class Recorder:
    """Thread-safe MCAP writer: ``write(key, payload)`` from any callback; ``close()`` finishes.
    ``describe(key)``: the channel a key is recorded under (the node's wire profile sets it;
    default ronaf's own); ``profile``: the MCAP profile ("ros2" for a recording of the ros2 profile)."""

    def __init__(self, path: str | Path, describe=ronaf_channel, profile: str = "") -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        self._f = open(self._tmp, "wb")  # noqa: SIM115 - closed in close()
        self._w = Writer(self._f, chunk_size=CHUNK_SIZE)
        self._w.start(profile=profile, library="ronaf")
        self.profile = profile
        self.describe = describe
        self._schemas: dict[tuple, int] = {}
        self._channels: dict[str, int] = {}
        self._lock = threading.Lock()
        self._seq = 0
        self.count = 0

    def write(self, key: str, payload: bytes, publish_time_s: float | None = None) -> None:
        now = time.time_ns()
        with self._lock:
            if self._w is None:
                return
            ch = self._channels.get(key)
            if ch is None:
                ch = self._channels[key] = self._register(self.describe(key))
            self._seq += 1
            pub = int(publish_time_s * 1e9) if publish_time_s is not None and publish_time_s >= 0 else now
            self._w.add_message(ch, log_time=now, data=bytes(payload), publish_time=pub, sequence=self._seq)
            self.count += 1

    def write_json(self, key: str, obj: dict, schema_name: str, schema: bytes) -> None:
        """One JSON record on the channel ``key``: message encoding json under a jsonschema; in a
        ros2 recording a std_msgs/msg/String of the JSON text on the ROS 2 topic /ronaf/<last part>,
        so every ROS 2 tool reads the whole file."""
        text = json.dumps(obj)
        ros2 = self.profile == "ros2"
        if key not in self._channels:
            with self._lock:
                if self._w is None:
                    return
                if key not in self._channels:
                    c = RecordChannel(f"/ronaf/{key.rsplit('/', 1)[-1]}", "cdr", "std_msgs/msg/String", "ros2msg",
                                      schema_text("std_msgs/msg/String").encode(), {"zenoh_key": key}) if ros2 else \
                        RecordChannel(key, "json", schema_name, "jsonschema", schema)
                    self._channels[key] = self._register(c)
        data = bytes(typestore().serialize_cdr(typestore().types["std_msgs/msg/String"](data=text), "std_msgs/msg/String")) \
            if ros2 else text.encode()
        self.write(key, data, obj.get("t"))

    def _register(self, c: RecordChannel) -> int:
        sid = self._schemas.get((c.schema_name, c.schema_encoding))
        if sid is None:
            sid = self._schemas[(c.schema_name, c.schema_encoding)] = self._w.register_schema(
                c.schema_name, c.schema_encoding, c.schema)
        return self._w.register_channel(c.topic, c.encoding, sid, metadata=dict(c.metadata))

    def close(self) -> Path:
        with self._lock:
            if self._w is not None:
                self._w.finish()
                self._f.close()
                self._w = None
                os.replace(self._tmp, self.path)
        return self.path


@dataclass(frozen=True)
class Recorded:
    """One recorded message: the zenoh key it travelled on, the channel's topic and encoding, the
    log time (s), the raw bytes, and the decoded message (ronaf's message on ``ronaf-v1``; the ROS 2
    message on ``cdr``) or the WireError saying why it does not decode."""

    key: str
    topic: str
    encoding: str
    schema: str
    log_time_s: float
    data: bytes
    msg: object


def recording_in_progress(path: str | Path) -> Path | None:
    """The temporary file of a recording still being written under ``path`` (None: there is none)."""
    path = Path(path)
    tmps = sorted(path.parent.glob(f".{path.name}.*.tmp"), key=lambda p: p.stat().st_mtime)
    return tmps[-1] if tmps else None


def _decode_record(encoding: str, schema: str, data: bytes):
    try:
        if encoding == ENCODING:
            return decode(data)
        if encoding == "json":
            try:
                return json.loads(data.decode("utf-8"))
            except (UnicodeDecodeError, json.JSONDecodeError):
                raise WireError("type", "a json record that is not JSON") from None
        if encoding == "cdr":
            try:
                return typestore().deserialize_cdr(data, schema)
            except Exception as e:  # noqa: BLE001 - any malformed CDR
                raise WireError("cdr", f"{schema}: malformed CDR ({type(e).__name__})") from None
        raise WireError("type", f"message encoding {encoding!r} is none of {ENCODING}, cdr, json")
    except WireError as e:
        return e


def read_recording(path: str | Path, in_progress: bool = False):
    """Yield a ``Recorded`` for every message of a recording, in both encodings. With
    ``in_progress`` the file is a recording still being written (``recording_in_progress``): its
    complete chunks are read and the incomplete end is left."""
    path = Path(path)
    if not path.is_file():
        raise RonafValueError(f"recording not found: {path}")
    with open(path, "rb") as f:
        reader = StreamReader(f, skip_magic=False) if in_progress else None
        it = _stream_messages(reader) if in_progress else make_reader(f).iter_messages()
        for schema, channel, msg in it:
            yield Recorded(channel.metadata.get("zenoh_key", channel.topic), channel.topic, channel.message_encoding,
                           schema.name if schema else "", msg.log_time / 1e9, msg.data,
                           _decode_record(channel.message_encoding, schema.name if schema else "", msg.data))


def _stream_messages(reader):
    """(schema, channel, message) from a stream of records up to where the file ends mid-record."""
    schemas, channels = {}, {}
    try:
        for r in reader.records:
            if isinstance(r, Schema):
                schemas[r.id] = r
            elif isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Message) and r.channel_id in channels:
                ch = channels[r.channel_id]
                yield schemas.get(ch.schema_id), ch, r
    except (EndOfFile, McapError, struct.error, ValueError):
        return


def summarize(path: str | Path, in_progress: bool = False) -> dict:
    """Counts per topic, invalid messages, time span, and the status timeline of a recording."""
    counts: Counter = Counter()
    bad = 0
    t0 = t1 = None
    statuses, audit = [], []
    for r in read_recording(path, in_progress):
        counts[r.topic] += 1
        t = r.log_time_s
        t0 = t if t0 is None else min(t0, t)
        t1 = t if t1 is None else max(t1, t)
        if isinstance(r.msg, WireError):
            bad += 1
        elif r.encoding == "json" and r.key.endswith("/audit"):
            audit.append(r.msg)
        elif r.schema == "std_msgs/msg/String" and r.key.endswith("/audit"):
            try:
                audit.append(json.loads(r.msg.data))
            except json.JSONDecodeError:
                bad += 1
        elif r.encoding == ENCODING and r.key.endswith("/status"):
            statuses.append((t, r.msg.state.name, r.msg.text))
        elif r.schema == ROS_TYPES["status"]:
            try:
                state, _, _, text, _ = decode_status(r.data)
                statuses.append((t, state.upper(), text))
            except WireError:
                bad += 1
    return {"counts": dict(counts), "invalid": bad, "span_s": 0.0 if t0 is None else t1 - t0, "status": statuses,
            "audit": audit}
