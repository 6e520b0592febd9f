"""OpenIGTLink on both sides of ronaf, through pyigtl: the tracker from PLUS (or any OpenIGTLink
server of TRANSFORM messages) onto a wire profile (``ronaf tracker igtl``), and the cut out to 3D
Slicer (``ronaf serve --igtl-port``).

PLUS serves transforms named like ``ToolToTracker`` in millimetres, stamped with the tracker's
time; with OpenIGTLink 3 headers each carries a ``<name>Status`` or ``TransformStatus`` metadata
value (``OK`` when the tool is seen). Without that metadata a body counts as seen while its
messages keep coming (each one newer than ``stale_s``).
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ronaf.compensation.online.messages import BODIES, TrackerPose
from ronaf.compensation.service.wire import WireError
from ronaf.models.errors import RonafValueError
from ronaf.models.poses import quat_from_R
from ronaf.models.units import MM

IGTL_PORT = 18944


def parse_bodies(specs: list[str]) -> dict[str, str]:
    """``["tool=ToolToTracker", ...]`` -> {OpenIGTLink device name: ronaf body}."""
    out = {}
    for spec in specs:
        body, sep, device = spec.partition("=")
        if not sep or body not in BODIES or not device:
            raise RonafValueError(f"--body {spec!r}: expected BODY=DEVICE with BODY one of {', '.join(BODIES)}, "
                                  "e.g. tool=ToolToTracker")
        if device in out or body in out.values():
            raise RonafValueError(f"--body {spec!r}: {body} or {device} given twice")
        out[device] = body
    if not out:
        raise RonafValueError("give at least one --body BODY=DEVICE (e.g. --body tool=ToolToTracker)")
    return out


def transform_visible(metadata: dict, device: str) -> bool | None:
    """PLUS's transform status: True (OK), False (any other value), None (not in the metadata)."""
    for k in (f"{device}Status", f"{device}TransformStatus", "TransformStatus", "Status"):
        for key, value in metadata.items():
            if str(key).lower() == k.lower():
                return str(value).strip().upper() == "OK"
    return None


def pose_of(matrix, device: str) -> tuple[np.ndarray, np.ndarray]:
    """(p in m, quaternion w, x, y, z) of a TRANSFORM's 4x4 matrix (mm); WireError when it is not a
    finite rigid transform."""
    M = np.asarray(matrix, float)
    if M.shape != (4, 4) or not np.all(np.isfinite(M)):
        raise WireError("nonfinite", f"{device}: not a finite 4x4 matrix")
    R = M[:3, :3]
    if np.max(np.abs(R.T @ R - np.eye(3))) > 1e-3 or np.linalg.det(R) < 0:
        raise WireError("range", f"{device}: the rotation is not orthonormal")
    return M[:3, 3] * MM, quat_from_R(R)


@dataclass
class TrackerStats:
    published: int = 0
    invisible: int = 0
    ignored: int = 0  # devices not mapped to a body, other message types
    reconnects: int = 0
    rejected: dict = field(default_factory=dict)


class IgtlTracker:
    """Publishes the mapped TRANSFORMs of an OpenIGTLink server as tracker poses on ``port`` (a wire
    profile's sensor port). ``devices``: {device name: body} (``parse_bodies``)."""

    def __init__(self, host: str, igtl_port: int, devices: dict[str, str], port, stale_s: float = 0.2, log=None) -> None:
        self.host, self.igtl_port, self.devices, self.port, self.stale_s = host, igtl_port, devices, port, stale_s
        self.stats = TrackerStats()
        self._frames = {b: 0 for b in devices.values()}
        self._seq = 0
        self.log = log or (lambda text: print(f"ronaf tracker igtl: {text}", file=sys.stderr, flush=True))

    def handle(self, message, now: float | None = None) -> TrackerPose | None:
        """One OpenIGTLink message: the pose published, or None (ignored or rejected, counted)."""
        body = self.devices.get(getattr(message, "device_name", None))
        if body is None or getattr(message, "message_type", "") != "TRANSFORM":
            self.stats.ignored += 1
            return None
        now = time.time() if now is None else now
        t = float(message.timestamp)
        try:
            p, q = pose_of(message.matrix, message.device_name)
        except WireError as e:
            self.stats.rejected[e.kind] = self.stats.rejected.get(e.kind, 0) + 1
            return None
        visible = transform_visible(getattr(message, "metadata", {}) or {}, message.device_name)
        if visible is None:
            visible = now - t < self.stale_s
        self._frames[body] += 1
        self._seq += 1
        msg = TrackerPose(self._seq, t, body, self._frames[body], visible, p if visible else np.zeros(3),
                          q if visible else np.array([1.0, 0.0, 0.0, 0.0]))
        try:
            self.port.publish(f"tracker/{body}/pose", msg)
        except WireError as e:
            self.stats.rejected[e.kind] = self.stats.rejected.get(e.kind, 0) + 1
            return None
        self.stats.published += visible
        self.stats.invisible += not visible
        return msg

    def run(self, stop: threading.Event, poll_s: float = 0.002, reconnect_s: float = 1.0) -> TrackerStats:
        """Poll the server's newest messages until ``stop``. A server streams continuously (PLUS at
        its tracker's rate, seen or not), so ``reconnect_s`` without a message means it went: the
        driver says so and connects anew until it answers again (pyigtl's client does not notice a
        closed connection by itself)."""
        import pyigtl

        def connect():
            return pyigtl.OpenIGTLinkClient(self.host, self.igtl_port, start_now=True)

        client, last, silent = connect(), time.monotonic(), False
        self.log(f"connecting to {self.host}:{self.igtl_port}")
        try:
            while not stop.is_set():
                msgs = client.get_latest_messages()
                for m in msgs:
                    self.handle(m)
                now = time.monotonic()
                if msgs:
                    if silent:
                        self.log(f"messages from {self.host}:{self.igtl_port} again")
                    last, silent = now, False
                elif now - last > reconnect_s:
                    if not silent:
                        self.log(f"no message from {self.host}:{self.igtl_port} for {reconnect_s:g} s: reconnecting")
                    silent = True
                    self.stats.reconnects += 1
                    client.stop()
                    client, last = connect(), now
                time.sleep(poll_s)
        finally:
            client.stop()
        return self.stats


class SlicerFeed:
    """The cut for 3D Slicer's OpenIGTLinkIF: an OpenIGTLink server on ``igtl_port`` sending, at
    ``rate_hz``, the commanded and the estimated burr as TRANSFORMs in the implant frame
    (``BurrCommandToImplant``, ``BurrToImplant``, mm), the stream's state as STRING
    (``RonafStatus``) when it changes, and the planned bed as POLYDATA (``PlannedBed``, mm, in the
    implant frame) to every client once when it connects. ``source()`` returns (p_cmd_I, p_est_I,
    status text) in m, or None while there is nothing to show."""

    def __init__(self, igtl_port: int, source, bed=None, rate_hz: float = 30.0, local_only: bool = True) -> None:
        import pyigtl

        self.server = pyigtl.OpenIGTLinkServer(port=igtl_port, local_server=local_only, start_now=True)
        self.source, self.bed, self.dt = source, bed, 1.0 / rate_hz
        self.sent = 0
        self._status = None
        self._connected = False

    def resend_bed(self) -> None:
        """Send the bed again on the next step (a new plan was loaded)."""
        self._connected = False

    def step(self) -> None:
        import pyigtl

        if not self.server.is_connected():
            self._connected = False
            return
        if not self._connected:
            self._connected, self._status = True, None
            if self.bed is not None:
                V, F = self.bed
                polys = np.hstack([np.full((len(F), 1), 3), F]).astype(np.int32)
                self.server.send_message(pyigtl.PolyDataMessage(points=np.asarray(V, np.float32) / MM, polygons=polys.ravel(),
                                                                device_name="PlannedBed"), wait=False)
        got = self.source()
        if got is None:
            return
        p_cmd, p_est, status = got
        for name, p in (("BurrCommandToImplant", p_cmd), ("BurrToImplant", p_est)):
            if p is not None and np.all(np.isfinite(p)):
                M = np.eye(4)
                M[:3, 3] = np.asarray(p) / MM
                self.server.send_message(pyigtl.TransformMessage(M, device_name=name), wait=False)
                self.sent += 1
        if status != self._status:
            self._status = status
            self.server.send_message(pyigtl.StringMessage(status, device_name="RonafStatus"), wait=False)

    def run(self, stop: threading.Event) -> None:
        while not stop.wait(self.dt):
            self.step()

    def close(self) -> None:
        self.server.stop()
