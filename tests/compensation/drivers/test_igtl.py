"""OpenIGTLink both ways with pyigtl: PLUS played by the library's server feeding ``ronaf tracker
igtl``; 3D Slicer played by the library's client receiving ``SlicerFeed``."""

import threading
import time

import numpy as np
import pyigtl
import pytest

from ronaf.compensation.drivers.igtl import IgtlTracker, SlicerFeed, parse_bodies
from ronaf.models.errors import RonafValueError
from ronaf.models.poses import rot_z
from tests.compensation.drivers.conftest import stop_igtl
from tests.compensation.service.conftest import free_port, wait_for


class Captured:
    def __init__(self):
        self.msgs = []

    def publish(self, suffix, msg):
        assert suffix == f"tracker/{msg.body}/pose"
        self.msgs.append(msg)
        return suffix, b""


def transform(device, p_mm, R=np.eye(3), t=None, status=None):
    M = np.eye(4)
    M[:3, :3], M[:3, 3] = R, p_mm
    m = pyigtl.TransformMessage(M, device_name=device, timestamp=time.time() if t is None else t)
    if status is not None:  # PLUS's transform status, in OpenIGTLink 3 metadata
        m.header_version = 2
        m.metadata = {f"{device}TransformStatus": status}
    return m


def test_body_mapping_is_checked():
    assert parse_bodies(["tool=ToolToTracker", "patient=ReferenceToTracker"]) == {"ToolToTracker": "tool",
                                                                                  "ReferenceToTracker": "patient"}
    for bad in (["tool"], ["drill=ToolToTracker"], ["tool=A", "tool=B"], []):
        with pytest.raises(RonafValueError, match="body"):
            parse_bodies(bad)


def test_plus_transforms_become_tracker_poses_and_the_driver_survives_the_server_going():
    port_no = free_port()
    plus = pyigtl.OpenIGTLinkServer(port=port_no, local_server=True)
    cap = Captured()
    trk = IgtlTracker("127.0.0.1", port_no, {"ToolToTracker": "tool", "ReferenceToTracker": "patient"}, cap, log=lambda t: None)
    stop = threading.Event()
    th = threading.Thread(target=trk.run, args=(stop,))
    th.start()
    try:
        assert wait_for(plus.is_connected, 10.0)
        R = rot_z(np.radians(30))
        t_src = time.time() - 0.05
        plus.send_message(transform("ToolToTracker", [100.0, -20.0, 1500.0], R, t_src, "OK"))
        assert wait_for(lambda: any(m.body == "tool" for m in cap.msgs), 5.0)
        tool = next(m for m in cap.msgs if m.body == "tool")
        np.testing.assert_allclose(tool.p, [0.1, -0.02, 1.5])  # mm -> m
        np.testing.assert_allclose(tool.X()[:3, :3], R, atol=1e-9)
        assert tool.visible and tool.t_source == pytest.approx(t_src)  # the tracker's time
        plus.send_message(transform("ToolToTracker", [0, 0, 0], status="MISSING"))  # PLUS: not seen
        plus.send_message(transform("ReferenceToTracker", [5.0, 5.0, 5.0], t=time.time() - 5.0))  # no status, 5 s old
        plus.send_message(transform("StylusToTracker", [1.0, 1.0, 1.0]))  # not mapped
        bad = transform("ToolToTracker", [0, 0, 0], R=np.diag([1.0, 1.0, 2.0]))  # not a rotation
        assert wait_for(lambda: len(cap.msgs) >= 3 and trk.stats.ignored >= 1, 5.0)
        plus.send_message(bad)
        assert wait_for(lambda: trk.stats.rejected.get("range", 0) == 1, 5.0)
        assert [m.visible for m in cap.msgs[1:3]] == [False, False]
        # PLUS goes away and comes back on the same port: the driver reconnects and goes on
        stop_igtl(plus)
        time.sleep(0.5)
        plus = pyigtl.OpenIGTLinkServer(port=port_no, local_server=True)
        assert wait_for(plus.is_connected, 15.0) and trk.stats.reconnects >= 1
        n = len(cap.msgs)
        plus.send_message(transform("ReferenceToTracker", [7.0, 8.0, 9.0]))  # fresh, no status: seen
        assert wait_for(lambda: len(cap.msgs) > n, 5.0)
        assert cap.msgs[-1].visible and np.allclose(cap.msgs[-1].p, [0.007, 0.008, 0.009])
    finally:
        stop.set()
        th.join()
        stop_igtl(plus)


def test_slicer_receives_the_burr_the_status_and_the_bed():
    port_no = free_port()
    state = {"p": (np.array([0.001, 0.002, -0.0005]), np.array([0.0011, 0.002, -0.0004]), "running: started")}
    V = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0]], float)
    F = np.array([[0, 1, 2]])
    feed = SlicerFeed(port_no, lambda: state["p"], bed=(V, F), rate_hz=50.0)
    stop = threading.Event()
    th = threading.Thread(target=feed.run, args=(stop,))
    th.start()
    slicer = pyigtl.OpenIGTLinkClient("127.0.0.1", port_no)
    try:
        cmd = slicer.wait_for_message("BurrCommandToImplant", timeout=10)
        est = slicer.wait_for_message("BurrToImplant", timeout=5)
        status = slicer.wait_for_message("RonafStatus", timeout=5)
        np.testing.assert_allclose(cmd.matrix[:3, 3], [1.0, 2.0, -0.5], atol=1e-4)  # mm, in the implant frame
        np.testing.assert_allclose(est.matrix[:3, 3], [1.1, 2.0, -0.4], atol=1e-4)
        assert status.string == "running: started"
        state["p"] = (state["p"][0], state["p"][1], "feed_hold: |F| 60.0 N above 35 N")
        status = slicer.wait_for_message("RonafStatus", timeout=5)
        assert status.string.startswith("feed_hold")
    finally:
        stop_igtl(slicer)
        stop.set()
        th.join()
        feed.close()


def read_igtl_messages(sock, until: str, timeout: float = 10.0) -> dict:
    """OpenIGTLink messages off a TCP socket, by the protocol's header (58 bytes: uint16 version,
    char[12] type, char[20] device, uint64 timestamp, uint64 body size, uint64 CRC; big-endian) until
    a message of type ``until`` came: {type: (device, body)}."""
    import struct

    out, buf, t_end = {}, b"", time.monotonic() + timeout
    while until not in out and time.monotonic() < t_end:
        try:
            buf += sock.recv(65536)
        except TimeoutError:
            continue
        while len(buf) >= 58:
            _, typ, dev, _, size, _ = struct.unpack(">H12s20sQQQ", buf[:58])
            if len(buf) < 58 + size:
                break
            out[typ.rstrip(b"\0").decode()] = (dev.rstrip(b"\0").decode(), buf[58:58 + size])
            buf = buf[58 + size:]
    return out


def test_the_planned_bed_goes_to_slicer_as_polydata():
    """POLYDATA as the OpenIGTLink specification lays it out (pyigtl sends it, its client does not
    read it): ten uint32 counts and sizes, the points as float32 (mm), the polygons as uint32 cells."""
    import socket
    import struct

    port_no = free_port()
    V = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0.01, 0.01, -0.001]], float)
    F = np.array([[0, 1, 2], [1, 3, 2]])
    feed = SlicerFeed(port_no, lambda: None, bed=(V, F), rate_hz=50.0)
    stop = threading.Event()
    th = threading.Thread(target=feed.run, args=(stop,))
    th.start()
    try:
        with socket.create_connection(("127.0.0.1", port_no), timeout=0.2) as sock:
            got = read_igtl_messages(sock, "POLYDATA")
        dev, body = got["POLYDATA"]
        n_points, _, _, _, _, n_polys, size_polys, *_ = struct.unpack(">10I", body[:40])
        assert dev == "PlannedBed" and n_points == 4 and n_polys == 2 and size_polys == 2 * 4 * 4
        pts = np.array(struct.unpack(f">{3 * n_points}f", body[40:40 + 12 * n_points])).reshape(-1, 3)
        np.testing.assert_allclose(pts, V * 1e3, atol=1e-4)
        cells = struct.unpack(">8I", body[40 + 12 * n_points:40 + 12 * n_points + size_polys])
        assert cells == (3, 0, 1, 2, 3, 1, 3, 2)
    finally:
        stop.set()
        th.join()
        feed.close()
