"""The Net F/T driver against a fake sensor on loopback, written here from ATI's RDT packet layout
(requests: uint16 0x1234, uint16 command, uint32 count; records: uint32 rdt_sequence, uint32
ft_sequence, uint32 status, 6 x int32 counts; all big-endian), not from the driver's code."""

import socket
import struct
import threading
import time

import numpy as np
import pytest

from ronaf.compensation.drivers.netft import NetFTDriver

CPF, CPT = 1_000_000.0, 1_000_000.0


class FakeNetFT:
    """A sensor: answers start (0x0002) with records at ~1 kHz, notes every request; ``plan``
    decides each record: (rdt_sequence, status, counts) or None (send nothing), or raw bytes."""

    def __init__(self, plan):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.01)
        self.address = self.sock.getsockname()
        self.plan, self.requests, self.client = plan, [], None
        self.streaming, self.stop, self.k = False, threading.Event(), 0
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self):
        while not self.stop.is_set():
            try:
                data, self.client = self.sock.recvfrom(64)
                header, command, count = struct.unpack(">HHI", data)
                assert header == 0x1234
                self.requests.append(command)
                self.streaming = command == 0x0002 or (self.streaming and command == 0x0042)
            except TimeoutError:
                pass
            while self.streaming and not self.stop.is_set():
                rec = self.plan(self.k)
                self.k += 1
                if isinstance(rec, bytes):
                    self.sock.sendto(rec, self.client)
                elif rec is not None:
                    rdt, status, counts = rec
                    self.sock.sendto(struct.pack(">III6i", rdt, self.k, status, *counts), self.client)
                time.sleep(0.001)
                try:  # requests while streaming (not waiting for one)
                    self.sock.settimeout(0.0)
                    data, _ = self.sock.recvfrom(64)
                    _, command, _ = struct.unpack(">HHI", data)
                    self.requests.append(command)
                    if command == 0x0000:
                        self.streaming = False
                except (TimeoutError, BlockingIOError):
                    pass
                finally:
                    self.sock.settimeout(0.01)

    def close(self):
        self.stop.set()
        self.th.join()
        self.sock.close()


class Captured:
    """A sensor port that keeps what it was asked to publish."""

    def __init__(self):
        self.msgs = []

    def publish(self, suffix, msg):
        assert suffix == "ft/wrench"
        self.msgs.append(msg)
        return suffix, b""


def run_driver(fake, seconds, **kw):
    port = Captured()
    logs = []
    drv = NetFTDriver(fake.address, port, CPF, CPT, log=logs.append, **kw)
    stop = threading.Event()
    th = threading.Thread(target=drv.run, args=(stop,))
    th.start()
    time.sleep(seconds)
    stop.set()
    th.join()
    drv.close()
    time.sleep(0.05)
    return drv, port.msgs, logs


def test_counts_become_newtons_in_the_sensor_frame_and_exit_sends_stop():
    counts = (1_500_000, -2_000_000, 12_500_000, 100_000, -50_000, 250_000)  # 1.5 -2 12.5 N; 0.1 -0.05 0.25 N m
    fake = FakeNetFT(lambda k: (k, 0, counts))
    try:
        drv, msgs, _ = run_driver(fake, 0.4, bias=True)
    finally:
        fake.close()
    assert len(msgs) > 20 and drv.stats.lost == 0 and drv.stats.bad == 0
    np.testing.assert_allclose(msgs[-1].wrench, [1.5, -2.0, 12.5, 0.1, -0.05, 0.25], atol=1e-9)
    assert not msgs[-1].overrange and abs(msgs[-1].t_source - time.time()) < 2.0  # the host's clock
    assert fake.requests[:2] == [0x0042, 0x0002] and fake.requests[-1] == 0x0000  # bias, start ... stop


def test_lost_samples_bad_packets_and_overrange_are_counted():
    def plan(k):
        if k == 20:
            return b"\x00" * 20  # a packet of the wrong size
        status = 0x80010000 if 30 <= k < 35 else 0  # error bits set: over-range
        return (k + (7 if k >= 40 else 0), status, (0, 0, 1_000_000 * (k % 3), 0, 0, 0))  # 7 lost after 40

    fake = FakeNetFT(plan)
    try:
        drv, msgs, _ = run_driver(fake, 0.4)
    finally:
        fake.close()
    assert drv.stats.bad == 1 and drv.stats.lost == 7 + 1  # the 7 skipped, and the bad one's number
    assert drv.stats.overrange == 5 and sum(m.overrange for m in msgs) == 5


def test_when_the_samples_stop_it_says_so_asks_again_and_goes_on():
    t_gap = [None]

    def plan(k):
        if 50 <= k < 60:  # the sensor goes quiet for a while, then answers again
            if t_gap[0] is None:
                t_gap[0] = time.monotonic()
            if time.monotonic() - t_gap[0] < 0.4:
                time.sleep(0.05)
                return None
        return (k, 0, (0, 0, 2_000_000, 0, 0, 0))

    fake = FakeNetFT(plan)
    try:
        drv, msgs, logs = run_driver(fake, 1.2, stall_s=0.1)
    finally:
        fake.close()
    assert drv.stats.stalls >= 1 and drv.stats.restarts >= 2
    assert any("no samples" in t for t in logs) and any("samples again" in t for t in logs)
    assert fake.requests.count(0x0002) >= 2  # streaming requested again
    assert len(msgs) > 60 and msgs[-1].wrench[2] == pytest.approx(2.0)


def test_on_the_ros2_profile_wrenches_go_to_the_topic_and_overrange_ones_do_not():
    """The driver's samples as WrenchStamped on /force_torque_sensor_broadcaster/wrench in the sensor
    frame (read back with rosbags' CDR); WrenchStamped cannot flag an over-range sample, so it is not
    published (the streamer holds, then feed-holds, on the missing samples)."""
    import zenoh
    from rosbags.typesys import Stores, get_typestore

    from ronaf.compensation.service.config import make_config
    from ronaf.compensation.service.profiles import WireProfile

    store = get_typestore(Stores.ROS2_JAZZY)
    wire = WireProfile.from_config({"wire": {"profile": "ros2"}}, joint_names=tuple(f"joint{i}" for i in range(1, 7)))
    s = zenoh.open(make_config())
    got = []
    key = "0/force_torque_sensor_broadcaster/wrench/geometry_msgs::msg::dds_::WrenchStamped_/" + \
        store.hash_rihs01("geometry_msgs/msg/WrenchStamped")
    sub = s.declare_subscriber(key, lambda smp: got.append(store.deserialize_cdr(smp.payload.to_bytes(),
                                                                                 "geometry_msgs/msg/WrenchStamped")))
    port = wire.sim_port(s, "netft")
    # every other sample over-range, and 9 N instead of 4 N: a 9 N sample on the topic would be one
    fake = FakeNetFT(lambda k: (k, 0x80000000, (0, 0, 9_000_000, 0, 0, 0)) if k % 2 else (k, 0, (0, 0, 4_000_000, 0, 0, 0)))
    drv = NetFTDriver(fake.address, port, CPF, CPT, log=lambda t: None)
    stop = threading.Event()
    th = threading.Thread(target=drv.run, args=(stop,))
    th.start()
    try:
        time.sleep(0.4)
    finally:
        stop.set()
        th.join()
        drv.close()
        fake.close()
        time.sleep(0.1)
        sub.undeclare()
        port.close()
        s.close()
    assert len(got) > 10 and drv.stats.overrange > 10
    assert all(m.header.frame_id == "ft_sensor" and m.wrench.force.z == pytest.approx(4.0) for m in got)
    assert drv.stats.published == len(got)  # none of the over-range ones (all 4 N above)


def test_bad_addresses_and_mounts_are_named(capsys):
    from ronaf.compensation.cli.main import main

    assert main(["ft", "netft", "sensor:http"]) == 2
    assert "the port must be a number" in capsys.readouterr().err
    assert main(["ft", "netft", "127.0.0.1", "--mount", "1,2,3"]) == 2
    assert "six numbers" in capsys.readouterr().err
    assert main(["tracker", "igtl", "127.0.0.1", "--body", "drill=ToolToTracker"]) == 2
    assert "BODY=DEVICE" in capsys.readouterr().err
