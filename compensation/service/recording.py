"""Recording every message of a run to MCAP, and reading it back (``ronaf replay``).

Each zenoh key becomes an MCAP channel with message encoding ``ronaf-v1`` (the binary layout of
docs/PROTOCOL.md); log time is the receive time on the recording host, publish time the message's
source timestamp. The file is written to a temporary name and renamed when closed, so a reader never
sees half a recording under the final name.
"""

from __future__ import annotations

import os
import threading
import time
from collections import Counter
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import Writer

from ronaf.compensation.service.wire import WireError, decode
from ronaf.models.errors import RonafValueError

ENCODING = "ronaf-v1"


class Recorder:
    """Thread-safe MCAP writer: ``write(key, payload)`` from any callback; ``close()`` finishes."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tmp = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        self._f = open(self._tmp, "wb")  # noqa: SIM115 - closed in close()
        self._w = Writer(self._f)
        self._w.start(profile="ronaf", library="ronaf")
        self._schema = self._w.register_schema("ronaf.wire", "ronaf-v1", b"see docs/PROTOCOL.md")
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
                ch = self._channels[key] = self._w.register_channel(key, ENCODING, self._schema)
            self._seq += 1
            pub = int(publish_time_s * 1e9) if publish_time_s is not None and publish_time_s >= 0 else now
            self._w.add_message(ch, log_time=now, data=bytes(payload), publish_time=pub, sequence=self._seq)
            self.count += 1

    def close(self) -> Path:
        with self._lock:
            if self._w is not None:
                self._w.finish()
                self._f.close()
                self._w = None
                os.replace(self._tmp, self.path)
        return self.path


def read_recording(path: str | Path):
    """Yield (key, log_time_s, decoded message or WireError) for every message of a recording."""
    path = Path(path)
    if not path.is_file():
        raise RonafValueError(f"recording not found: {path}")
    with open(path, "rb") as f:
        for _schema, channel, msg in make_reader(f).iter_messages():
            try:
                m = decode(msg.data)
            except WireError as e:
                m = e
            yield channel.topic, msg.log_time / 1e9, m


def summarize(path: str | Path) -> dict:
    """Counts per key, invalid messages, time span, and the status timeline of a recording."""
    counts: Counter = Counter()
    bad = 0
    t0 = t1 = None
    statuses = []
    for key, t, m in read_recording(path):
        counts[key] += 1
        t0 = t if t0 is None else min(t0, t)
        t1 = t if t1 is None else max(t1, t)
        if isinstance(m, WireError):
            bad += 1
        elif key.endswith("/status"):
            statuses.append((t, m.state.name, m.text))
    return {"counts": dict(counts), "invalid": bad, "span_s": 0.0 if t0 is None else t1 - t0, "status": statuses}
