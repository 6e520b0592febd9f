"""The real cell's walkthrough on loopback, every piece its own process as on a real cell: a fake
Net F/T (written here from the RDT layout) behind ``ronaf ft netft``, PLUS played by pyigtl's
server behind ``ronaf tracker igtl``, ``ronaf sim`` as the robot only, ``ronaf serve`` with the
calibration ``ronaf calibrate assemble`` made from ``ronaf calibrate pivot`` and ``ronaf register``,
and 3D Slicer played by pyigtl's client."""

import json
import os
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pyigtl
import pytest
import zenoh

from ronaf.compensation.online.messages import RobotState
from ronaf.compensation.online.safety import Reason
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.service.config import make_config
from ronaf.compensation.service.recording import read_recording
from ronaf.compensation.service.wire import State, decode
from ronaf.models.poses import invert_pose, make_pose, rot_x, rot_y, rot_z
from ronaf.models.robot import Robot
from tests.compensation.drivers.conftest import stop_igtl
from tests.compensation.service.conftest import BUSY_SIM, busy_config, end_processes, free_port, wait_for, wait_for_line

ROOT = Path(__file__).resolve().parents[3]
CLI = [sys.executable, "-m", "ronaf.compensation.cli.main"]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))

X_WO = make_pose(rot_z(np.pi), np.array([1.6, 0.05, 0.3]))  # the tracker, 1 m beyond the patient
X_TM = make_pose(rot_x(0.3), np.array([0.0, 0.03, 0.12]))  # the tool marker on the burr's shaft
X_OD = make_pose(rot_y(0.2), np.array([0.9, 0.1, -0.05]))  # the patient reference, fixed


def cli(*args, timeout=120):
    out = subprocess.run(CLI + [str(a) for a in args], cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=timeout)
    assert out.returncode == 0, out.stdout + out.stderr
    return out


class FakeNetFT:
    """UDP on loopback: streams records of ``self.counts`` and ``self.status`` at 1 kHz after a
    start request (uint16 0x1234, uint16 0x0002, uint32 count), until stop (0x0000)."""

    def __init__(self):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.counts, self.status, self.client, self.rdt = (0, 0, 0, 0, 0, 0), 0, None, 0
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _run(self):
        while not self.stop.is_set():
            try:
                data, addr = self.sock.recvfrom(64)
                _, command, _ = struct.unpack(">HHI", data)
                self.client = addr if command == 0x0002 else (None if command == 0x0000 else self.client)
            except BlockingIOError:
                pass
            if self.client is not None:
                self.rdt += 1
                self.sock.sendto(struct.pack(">III6i", self.rdt, self.rdt, self.status, *self.counts), self.client)
            time.sleep(0.001)

    def close(self):
        self.stop.set()
        self.th.join()
        self.sock.close()


class FakePlus:
    """PLUS Server: ToolToTracker where the robot's state puts the tool marker, ReferenceToTracker
    fixed, 60 Hz, millimetres, with PLUS's transform status."""

    def __init__(self, endpoint):
        # on a port the system gives it (a port found free and bound later may be taken meanwhile)
        self.server = pyigtl.OpenIGTLinkServer(port=0, local_server=True)
        self.port = self.server.socket.getsockname()[1]
        self.robot = Robot()
        self.q = None
        self.s = zenoh.open(make_config(connect=[endpoint]))
        self.sub = self.s.declare_subscriber("ronaf/ronaf/robot/state", self._on_state)
        self.stop = threading.Event()
        self.th = threading.Thread(target=self._run, daemon=True)
        self.th.start()

    def _on_state(self, sample):
        m = decode(sample.payload.to_bytes())
        if isinstance(m, RobotState):
            self.q = m.q

    def _send(self, name, X):
        M = X.copy()
        M[:3, 3] *= 1e3
        msg = pyigtl.TransformMessage(M, device_name=name, timestamp=time.time())
        msg.header_version, msg.metadata = 2, {f"{name}TransformStatus": "OK"}
        self.server.send_message(msg, wait=False)

    def _run(self):
        while not self.stop.wait(1 / 60):
            if self.server.is_connected() and self.q is not None:
                self._send("ToolToTracker", invert_pose(X_WO) @ self.robot.X_WT(self.q) @ X_TM)
                self._send("ReferenceToTracker", X_OD)

    def close(self):
        self.stop.set()
        self.th.join()
        self.sub.undeclare()
        self.s.close()
        stop_igtl(self.server)


def calibration_files(d: Path, plan: StreamPlan) -> Path:
    """The walkthrough's calibration steps on files: the tool's pivot, the patient registration in
    the reference's frame, assembled."""
    rng = np.random.default_rng(4)
    X_MT = invert_pose(X_TM)
    c_O = np.array([0.8, 0.0, 0.1])
    lines = []
    for _ in range(40):  # the burr held in a divot at c_O, the marker turned about it
        R = rot_z(rng.uniform(-0.5, 0.5)) @ rot_x(rng.uniform(-0.4, 0.4)) @ rot_y(rng.uniform(-0.4, 0.4))
        X = make_pose(R, c_O - R @ X_MT[:3, 3] + rng.normal(0, 0.05e-3, 3))
        X[:3, 3] *= 1e3
        lines.append(",".join(f"{v:.6f}" for v in X.ravel()))
    (d / "tool_poses.csv").write_text("\n".join(lines) + "\n")
    cli("calibrate", "pivot", d / "tool_poses.csv", "--body", "tool", "--out", d / "tool.json")
    X_DI = invert_pose(X_WO @ X_OD) @ plan.X_WI
    P_I = np.array([[0, 0, 0], [15, 0, 0], [0, 12, 0], [-10, -8, -3], [5, 5, -6]], float) * 1e-3
    P_D = (X_DI[:3, :3] @ P_I.T).T + X_DI[:3, 3] + rng.normal(0, 0.05e-3, P_I.shape)
    rows = ["x_D,y_D,z_D,x_I,y_I,z_I"] + [",".join(f"{v * 1e3:.4f}" for v in np.r_[a, b]) for a, b in zip(P_D, P_I)]
    (d / "landmarks_DI.csv").write_text("\n".join(rows) + "\n")
    cli("register", d / "landmarks_DI.csv", "--out", d / "X_DI.json")
    cli("calibrate", "assemble", d / "tool.json", d / "X_DI.json", "--out", d / "calibration.json")
    cal = json.loads((d / "calibration.json").read_text())
    assert np.allclose(np.array(cal["X_MT"])[:3, 3], X_MT[:3, 3], atol=0.3e-3)
    return d / "calibration.json"


STALE = {Reason.FT_STALE_FEED_HOLD, Reason.ROBOT_STALE, Reason.OPERATOR_LOST, Reason.TRACKER_SILENT}


def over_range_hold(status) -> bool:
    """The sensor's error held the feed (the F/T samples rejected as over-range)."""
    return any(s.state == State.FEED_HOLD and s.reason == Reason.FT_STALE_FEED_HOLD and "over-range" in s.text for s in status)


def stale_pause(status) -> bool:
    """The run's last change of state (a status with a reason) paused it for a stale input."""
    changes = [s for s in status if s.reason != Reason.NONE]
    return bool(changes) and changes[-1].state == State.PAUSED and changes[-1].reason in STALE


@pytest.mark.slow
def test_the_real_cell_on_loopback(plans, tmp_path):
    plan = StreamPlan.from_dir(plans / "short")
    cal = calibration_files(tmp_path, plan)
    ep = f"tcp/127.0.0.1:{free_port()}"
    igtl_slicer = free_port()
    netft, procs, logs, status = FakeNetFT(), [], [], []
    watcher = sub = plus = slicer = None

    def start(name, *args, connect=True):
        logs.append(open(tmp_path / f"{name}.log", "w"))  # noqa: SIM115 - closed at the end
        procs.append(subprocess.Popen(CLI + [str(a) for a in args] + ["--connect" if connect else "--listen", ep], cwd=ROOT,
                                      env=ENV, stderr=logs[-1]))

    try:  # the streamer listens, everything else connects to it (a router would do on several hosts)
        start("serve", "serve", "--calibration", cal, "--igtl-port", igtl_slicer, "--record", tmp_path / "run.mcap",
              "--duration", "90", "--config", busy_config(tmp_path / "busy.toml"), connect=False)
        t_end = time.monotonic() + 30
        while watcher is None and time.monotonic() < t_end:
            time.sleep(0.5)
            try:
                watcher = zenoh.open(make_config(connect=[ep]))
            except Exception:  # noqa: BLE001 - not listening yet
                watcher = None
        sub = watcher.declare_subscriber("ronaf/ronaf/status", lambda s: status.append(decode(s.payload.to_bytes())))
        plus = FakePlus(ep)
        start("sim", "sim", "--plan", plans / "short", "--sensors", "robot", "--duration", "90", *BUSY_SIM)
        start("netft", "ft", "netft", f"127.0.0.1:{netft.port}", "--duration", "90")
        start("tracker", "tracker", "igtl", f"127.0.0.1:{plus.port}", "--body", "tool=ToolToTracker",
              "--body", "patient=ReferenceToTracker", "--duration", "90")
        for name, text in (("serve", "waiting for"), ("sim", "ronaf sim:")):  # each process up
            assert wait_for_line(tmp_path / f"{name}.log", text, 90), (tmp_path / f"{name}.log").read_text()
        assert wait_for(lambda: netft.client is not None, 60), (tmp_path / "netft.log").read_text()  # the F/T driver streams
        time.sleep(1.0)  # and their sessions connected
        slicer = pyigtl.OpenIGTLinkClient("127.0.0.1", igtl_slicer)
        stream = subprocess.Popen(CLI + ["stream", str(plans / "short"), "--connect", ep, "--timeout", "30"], cwd=ROOT, env=ENV,
                                  stderr=subprocess.PIPE, text=True)
        if not wait_for(lambda: any(s.state == State.RUNNING for s in status), 30.0):
            stream.kill()
            pytest.fail(f"not started: {[s.text for s in status]}\n{stream.communicate()[1]}\n"
                        + "\n".join((tmp_path / f"{n}.log").read_text()[-1500:] for n in ("serve", "sim", "netft", "tracker")))
        netft.counts = (0, 0, 3_000_000, 0, 0, 0)  # 3 N on the sensor, after the tare
        burr = slicer.wait_for_message("BurrToImplant", timeout=10)
        command = slicer.wait_for_message("BurrCommandToImplant", timeout=10)
        time.sleep(1.0)
        netft.status = 0x80010000  # the sensor reports an error: every sample over-range from here on
        _, err = stream.communicate(timeout=60)
        for _ in range(3):  # a starved machine may pause the run first (a stale input, as it must): resumed, as an operator would
            if over_range_hold(status) or not stale_pause(status):
                break
            stream = subprocess.run(CLI + ["stream", "--resume", "--connect", ep, "--timeout", "30"], cwd=ROOT, env=ENV,
                                    capture_output=True, text=True, timeout=60)
            err = stream.stderr
    finally:
        end_processes(*procs, timeout=30)
        for f in logs:
            f.close()
        if slicer is not None:
            stop_igtl(slicer)
        if plus is not None:
            plus.close()
        netft.close()
        if watcher is not None:
            sub.undeclare()
            watcher.close()
    states = [s.state for s in status]
    assert State.RUNNING in states and State.FEED_HOLD in states, [s.text for s in status]
    assert over_range_hold(status), [s.text for s in status]
    assert any(s.reason == Reason.TRACKER_RECOVERED for s in status)  # PLUS's poses switched the tracker correction on
    assert "outcome: paused" in err
    # Slicer: the burr in the implant frame (mm) near the plan's start, commanded and estimated within a millimetre
    p_start = plan.p_I[0] * 1e3
    assert np.linalg.norm(command.matrix[:3, 3] - p_start) < 5.0
    assert np.linalg.norm(burr.matrix[:3, 3] - command.matrix[:3, 3]) < 1.0
    rec = list(read_recording(tmp_path / "run.mcap"))
    wrench = [r.msg for r in rec if r.key.endswith("ft/wrench") and not isinstance(r.msg, Exception)]
    assert any(abs(w.wrench[2] - 3.0) < 1e-9 for w in wrench) and any(w.overrange for w in wrench)
    assert sum(r.key.endswith("tracker/tool/pose") for r in rec) > 60
