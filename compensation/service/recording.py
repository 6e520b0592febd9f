"""Recording every message of a run to MCAP, and reading it back (``ronaf replay``).

Each zenoh key becomes an MCAP channel. On ronaf's wire its message encoding is ``ronaf-v1`` (the
binary layout of docs/PROTOCOL.md) and its topic the key; on the ros2 profile the channel is the ROS 2
topic with ``cdr`` messages under a ``ros2msg`` schema (the message definition), as ``ros2 bag`` and
Foxglove write and read them, the zenoh key in the channel's metadata. Log time is the receive time
on the recording host, publish time the message's source timestamp. The file is written to a
temporary name and renamed when closed, so a reader never sees half a recording under the final
name; ``read_recording`` on a run still going reads the complete chunks written so far and says so.
The chunk in progress is closed and flushed to the file at least every ``FLUSH_S``, so a recorder
killed without closing (SIGKILL, power) leaves a temporary file whose messages up to its last
second ``repair_recording`` (``ronaf record repair``) turns into a complete MCAP. A recording
that cannot be written (no space, a vanished directory) stops with ``error`` set, and the run
goes on: a recorder never stops a stream (the streamer says it on every status).
"""

from __future__ import annotations

import json
import logging
import os
import shutil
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
from ronaf.compensation.service.ros2.codec import decode_status
from ronaf.compensation.service.ros2.names import ROS_TYPES, schema_text, typestore
from ronaf.compensation.service.wire import WireError, decode
from ronaf.models.errors import RonafValueError

log = logging.getLogger("ronaf.service")

ENCODING = "ronaf-v1"
CHUNK_SIZE = 256 * 1024  # bytes: a run still going is readable up to its last complete chunk
FLUSH_S = 0.5  # s: the longest a message waits in memory before its chunk is on the file
MIN_FREE_BYTES = 64 * 1024 * 1024  # a recording starts only with this much free space (~10 min of a run)


class Recorder:
    """Thread-safe MCAP writer: ``write(key, payload)`` from any callback; ``close()`` finishes.
    ``describe(key)``: the channel a key is recorded under (the node's wire profile sets it;
    default ronaf's own); ``profile``: the MCAP profile ("ros2" for a recording of the ros2 profile)."""

    def __init__(self, path: str | Path, describe=ronaf_channel, profile: str = "") -> None:
        self.path = Path(path)
        if self.path.is_dir():
            raise RonafValueError(f"cannot record to {self.path}: it is a directory (give a file name, e.g. run.mcap)")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            free = shutil.disk_usage(self.path.parent).free
            if free < MIN_FREE_BYTES:
                raise RonafValueError(f"cannot record to {self.path}: {free / 2**20:.0f} MB free on its disk, a recording "
                                      f"needs {MIN_FREE_BYTES / 2**20:.0f} MB to start")
            self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
            self._f = open(self._tmp, "wb")  # noqa: SIM115 - closed in close()
        except OSError as e:
            raise RonafValueError(f"cannot record to {self.path}: {e.strerror or e}") from None
        self._w = Writer(self._f, chunk_size=CHUNK_SIZE)
        self._w.start(profile=profile, library="ronaf")
        self._flushed, self._on_disk = time.monotonic(), 0
        self.error: str | None = None  # why the recording stopped mid-run (None: it goes on)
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
            try:
                self._w.add_message(ch, log_time=now, data=bytes(payload), publish_time=pub, sequence=self._seq)
                self.count += 1
                if time.monotonic() - self._flushed >= FLUSH_S:
                    self._w.flush()
                    self._flushed, self._on_disk = time.monotonic(), self.count
            except OSError as e:
                self._fail(e)

    def _fail(self, e: OSError) -> None:
        """Stop recording (the lock held): what is on the file stays readable (``ronaf record repair``)."""
        self.error = (f"recording to {self.path} stopped: {e.strerror or e}; {self._on_disk} messages are on disk "
                      f"(ronaf record repair), the {self.count - self._on_disk} since its last flush are lost")
        log.error("%s; the stream goes on unrecorded", self.error)
        self._w = None
        try:
            self._f.close()
        except OSError:
            pass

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
        """Finish the file and give it its name. After a failure mid-run the part written is kept
        under the temporary name for ``ronaf record repair``."""
        with self._lock:
            if self._w is not None:
                try:
                    self._w.finish()
                    self._f.close()
                    os.replace(self._tmp, self.path)
                except OSError as e:
                    self._fail(e)
                self._w = None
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


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@dataclass(frozen=True)
class Repaired:
    """What ``repair_recording`` wrote: the complete recording, the messages in it and their span
    (s of log time), and the left-over file it was rebuilt from (removed once read back)."""

    path: Path
    messages: int
    span_s: float
    source: Path


def repair_recording(path: str | Path, out: str | Path | None = None) -> Repaired:
    """Rebuild a complete MCAP (summary and index) from the temporary file a recorder killed without
    closing left under ``path`` (``.<name>.<pid>.tmp``; or that file itself): every message of its
    complete chunks, written to ``out`` (default ``path``) atomically, read back, and then the
    temporary file removed. Refused while the process that writes it is alive."""
    path = Path(path)
    src = path if path.name.startswith(".") and path.name.endswith(".tmp") else recording_in_progress(path)
    if src is None or not src.is_file():
        raise RonafValueError(f"nothing to repair for {path}: no left-over recording .{path.name}.<pid>.tmp beside it")
    final = Path(out) if out is not None else (path if src != path else
                                               src.with_name(src.name[1:].rsplit(".", 2)[0]))
    parts = src.name.rsplit(".", 2)
    if len(parts) == 3 and parts[1].isdigit() and _pid_alive(int(parts[1])) and int(parts[1]) != os.getpid():
        raise RonafValueError(f"{src} is still being written by process {parts[1]} (a run still going): "
                              "ronaf replay reads it as it is; repair it after that process has ended")
    if final.exists():
        raise RonafValueError(f"{final} exists: give another --out for the repaired recording")
    tmp_out = final.with_name(f".{final.name}.repair.tmp")
    n, t0, t1 = 0, None, None
    with open(src, "rb") as f, open(tmp_out, "wb") as g:
        w = Writer(g, chunk_size=CHUNK_SIZE)
        w.start(profile="", library="ronaf record repair")
        schema_ids, channel_ids = {}, {}
        for schema, channel, msg in _stream_messages(StreamReader(f, skip_magic=False)):
            if schema is not None and schema.id not in schema_ids:
                schema_ids[schema.id] = w.register_schema(schema.name, schema.encoding, schema.data)
            if channel.id not in channel_ids:
                schema_id = schema_ids.get(channel.schema_id, 0)
                channel_ids[channel.id] = w.register_channel(channel.topic, channel.message_encoding, schema_id,
                                                             metadata=dict(channel.metadata))
            w.add_message(channel_ids[channel.id], log_time=msg.log_time, data=msg.data, publish_time=msg.publish_time,
                          sequence=msg.sequence)
            n += 1
            t0 = msg.log_time if t0 is None else min(t0, msg.log_time)
            t1 = msg.log_time if t1 is None else max(t1, msg.log_time)
        w.finish()
        g.flush()
        os.fsync(g.fileno())
    with open(tmp_out, "rb") as g:
        back = sum(1 for _ in make_reader(g).iter_messages())
    if back != n:
        tmp_out.unlink()
        raise RonafValueError(f"repairing {src}: wrote {n} messages but read back {back}; {src} is left as it was")
    os.replace(tmp_out, final)
    src.unlink()
    return Repaired(final, n, (t1 - t0) / 1e9 if n else 0.0, src)
