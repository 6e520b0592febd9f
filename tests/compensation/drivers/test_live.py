"""Calibration from live streams: a fake tracker on loopback zenoh publishes what a pivoting pointer
and a hand touching landmarks would; the commands recover the tip and the registration."""

import json
import threading
import time

import numpy as np
import pytest
import zenoh

from ronaf.compensation.calibration.collect import StillTaker, assemble
from ronaf.compensation.cli.main import main
from ronaf.compensation.online.messages import TrackerPose
from ronaf.compensation.service.config import make_config
from ronaf.compensation.service.profiles import WireProfile
from ronaf.models.errors import FileFormatError
from ronaf.models.poses import make_pose, quat_from_R, rot_x, rot_y, rot_z
from tests.compensation.service.conftest import free_port

JITTER = 0.05e-3  # m, RMS per axis of the fake tracker's positions


class FakeTracker:
    """Publishes, at 60 Hz on the ronaf wire, the poses ``poses(t)`` returns: {body: X_OB or None}."""

    def __init__(self, endpoint, poses, seed=0, wire="ronaf"):
        self.s = zenoh.open(make_config(connect=[endpoint]))
        self.port = WireProfile.from_config({"wire": {"profile": wire}}, joint_names=tuple(f"joint{i}" for i in range(1, 7))
                                            ).sim_port(self.s, "tracker")
        self.poses, self.rng, self.stop = poses, np.random.default_rng(seed), threading.Event()
        self.frames = 0
        self.th = threading.Thread(target=self._run)
        self.t0 = time.monotonic()
        self.th.start()

    def _run(self):
        while not self.stop.is_set():
            t = time.monotonic() - self.t0
            self.frames += 1
            for body, X in self.poses(t).items():
                vis = X is not None
                p = X[:3, 3] + self.rng.normal(0, JITTER, 3) if vis else np.zeros(3)
                q = quat_from_R(X[:3, :3]) if vis else np.array([1.0, 0, 0, 0])
                self.port.publish(f"tracker/{body}/pose", TrackerPose(self.frames, time.time(), body, self.frames, vis, p, q))
            time.sleep(1 / 60)

    def close(self):
        self.stop.set()
        self.th.join()
        self.port.close()
        self.s.close()


@pytest.fixture
def endpoint():
    """A listening session (the commands connect to it, as to a router)."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    s = zenoh.open(make_config(listen=[ep]))
    yield ep
    s.close()


def test_the_still_taker_takes_a_still_tip_once_and_refuses_a_moving_one():
    rng = np.random.default_rng(1)
    t, taken = StillTaker(), []
    for k in range(200):  # 2 s at 100 Hz: moving 5 mm/s for 1 s (a hand placing it), then still
        p = np.array([0.005 * min(k, 100) / 100, 0, 0]) + rng.normal(0, 0.03e-3, 3)
        got = t.add(k * 0.01, p)
        if got is not None:
            taken.append((k, got))
    assert len(taken) == 1 and taken[0][0] >= 100 + 40  # after the motion stopped, about one window later
    assert np.linalg.norm(taken[0][1] - [0.005, 0, 0]) < 0.1e-3


@pytest.mark.parametrize("wire", ["ronaf", "ros2"])
def test_live_pivot_recovers_the_pointer_tip(tmp_path, endpoint, wire):
    tip_P = np.array([0.002, -0.001, 0.12])  # m, the tip in the pointer's marker frame
    c_O = np.array([0.1, 0.05, -1.2])  # the divot, in the tracker frame

    def poses(t):
        R = rot_z(0.8 * np.sin(1.1 * t)) @ rot_x(0.45 * np.sin(0.7 * t + 0.3)) @ rot_y(0.4 * np.cos(1.3 * t))
        return {"pointer": make_pose(R, c_O - R @ tip_P)}

    fake = FakeTracker(endpoint, poses, wire=wire)
    try:
        out = tmp_path / "pointer.json"
        assert main(["calibrate", "pivot", "--live", "--body", "pointer", "--seconds", "4", "--out", str(out),
                     "--connect", endpoint, "--wire", wire]) == 0
    finally:
        fake.close()
    doc = json.loads(out.read_text())
    assert doc["body"] == "pointer" and doc["n_poses"] > 60
    # 0.05 mm jitter per axis over ~200 poses spread by +-25 deg: the tip is found to a few tenths of a millimetre
    assert np.linalg.norm(np.array(doc["tip_offset"]) - tip_P) < 0.3e-3
    assert np.linalg.norm(np.array(doc["pivot_point"]) - c_O) < 0.3e-3


def test_live_patient_registration_takes_each_landmark_when_the_tip_is_still(tmp_path, endpoint):
    """A hand: the pointer rests 1.5 s on each landmark, then moves on; the registration's X_DI and
    (with X_WO) X_WI come out within the jitter's share of the truth."""
    X_OD = make_pose(rot_z(0.3) @ rot_x(0.2), np.array([0.05, -0.02, -1.1]))
    X_DI = make_pose(rot_y(0.25), np.array([0.03, 0.01, -0.02]))
    tip_P = np.array([0.0, 0.0, 0.15])
    P_I = np.array([[0, 0, 0], [15, 0, 0], [0, 12, 0], [-10, -8, -3], [5, 5, -6]], float) * 1e-3
    (tmp_path / "planned_I.csv").write_text("x_I,y_I,z_I\n" + "".join(f"{x * 1e3},{y * 1e3},{z * 1e3}\n" for x, y, z in P_I))
    (tmp_path / "pointer.json").write_text(json.dumps({"tip_offset": tip_P.tolist(), "body": "pointer"}))
    X_WO = make_pose(rot_z(np.pi), np.array([1.6, 0.0, 0.2]))
    (tmp_path / "X_WO.json").write_text(json.dumps({"X_WO": X_WO.tolist(), "frames": {"A": "W", "B": "O"}}))

    def poses(t):
        i, phase = int(t // 2.0), t % 2.0
        p_I = P_I[min(i, len(P_I) - 1)]
        R = rot_x(0.3 + 0.1 * i) @ rot_y(-0.2 * i)
        away = 0.04 * max(phase - 1.5, 0.0)  # moving on at 40 mm/s, never still between landmarks
        p_tip_O = (X_OD @ X_DI @ np.append(p_I, 1.0))[:3] + np.array([0, 0, away])
        return {"patient": X_OD, "pointer": make_pose(R, p_tip_O - R @ tip_P)}

    fake = FakeTracker(endpoint, poses)
    try:
        out = tmp_path / "X_DI.json"
        rc = main(["register", "--live", "patient", "--pointer", str(tmp_path / "pointer.json"), "--landmarks",
                   str(tmp_path / "planned_I.csv"), "--robot-tracker", str(tmp_path / "X_WO.json"), "--yes",
                   "--timeout", "30", "--out", str(out), "--connect", endpoint])
    finally:
        fake.close()
    assert rc == 0
    doc = json.loads(out.read_text())
    assert doc["frames"] == {"A": "D", "B": "I"} and doc["n"] == 5 and doc["go"]
    X = np.array(doc["X_DI"])
    # the takes average 0.05 mm of jitter over ~30 frames; landmarks +-15 mm apart then fix the
    # rotation to a few milliradians and the origin to a few hundredths of a millimetre
    assert np.linalg.norm(X[:3, 3] - X_DI[:3, 3]) < 0.1e-3
    assert np.allclose(X[:3, :3], X_DI[:3, :3], atol=5e-3)
    X_WI = np.array(doc["X_WI"])
    assert np.linalg.norm(X_WI[:3, 3] - (X_WO @ X_OD @ X_DI)[:3, 3]) < 0.1e-3
    assert np.allclose(X_WI[:3, :3], (X_WO @ X_OD @ X_DI)[:3, :3], atol=5e-3)
    assert doc["fre"] < 0.1e-3  # averaged over the still window: well under the jitter


def test_assemble_takes_the_outputs_of_each_step_and_names_what_is_missing(tmp_path):
    tool = {"tip_offset": [0.0, 0.01, 0.2], "body": "tool", "rms_error": 1e-4, "quality": "good"}
    reg = {"X_DI": np.eye(4).tolist(), "frames": {"A": "D", "B": "I"}, "fre": 2e-4, "tre": 3e-4, "go": True}
    wo = {"X_WO": np.eye(4).tolist(), "frames": {"A": "W", "B": "O"}, "fre": 3e-4}
    out = assemble({"tool.json": tool, "X_DI.json": reg, "X_WO.json": wo})
    assert np.allclose(np.array(out["X_MT"])[:3, 3], [0.0, 0.01, 0.2]) and out["sources"]["X_WO"] == "X_WO.json"
    with pytest.raises(FileFormatError, match="tool calibration"):
        assemble({"X_DI.json": reg})
    with pytest.raises(FileFormatError, match="X_DI"):
        assemble({"tool.json": tool, "X_WI.json": {"X_WI": np.eye(4).tolist(), "frames": {"A": "W", "B": "I"}}})
    with pytest.raises(FileFormatError, match="--body"):
        assemble({"tool.json": {"tip_offset": [0, 0, 0.2]}, "X_DI.json": reg})


def test_live_robot_tracker_registration_from_still_robot_poses(tmp_path, endpoint):
    """The simulated cell (its tracker sees the tool marker, ideal world) moved through 6 poses by
    setpoints: each still pose pairs the burr by the kinematics with the burr through the marker;
    X_WO comes out within the tracker's noise share of the cell's own."""
    from ronaf.compensation.online.messages import Setpoint, State
    from ronaf.compensation.service.wire import encode
    from ronaf.compensation.sim.cell import SimCell
    from ronaf.compensation.sim.simnode import SimNode
    from ronaf.models.poses import invert_pose

    cell = SimCell(seed=3)
    cell.reset(cell.robot.nominal_q)
    (tmp_path / "tool.json").write_text(json.dumps({"tip_offset": invert_pose(cell.X_TM)[:3, 3].tolist(), "body": "tool"}))
    s = zenoh.open(make_config(connect=[endpoint]))
    node = SimNode(s, cell, wall_clock=True, hold_cycles=25)  # a jog from a thread of a busy machine
    q0 = cell.robot.nominal_q
    targets = [q0 + np.radians(d) for d in ([0, 0, 0, 0, 0, 0], [6, 0, 0, 0, 0, 0], [-6, 4, 0, 0, 0, 0], [0, -4, 5, 0, 0, 0],
                                            [4, 3, -5, 0, 8, 0], [-4, -3, 4, 10, -8, 0])]
    stop = threading.Event()

    def mover():  # each pose held 2 s, moved between in 0.5 s
        t0, k = time.monotonic(), 0
        while not stop.is_set():
            t = time.monotonic() - t0
            i, ph = min(int(t // 2.5), len(targets) - 1), (t % 2.5) / 0.5
            q = targets[i] if ph >= 1 or i == 0 else targets[i - 1] + min(ph, 1.0) * (targets[i] - targets[i - 1])
            k += 1
            s.put("ronaf/ronaf/robot/setpoint", encode(Setpoint(k, t, 0, State.IDLE, q, np.zeros(3))))  # jogged, no plan
            time.sleep(0.004)

    threads = [threading.Thread(target=node.run, args=(stop,)), threading.Thread(target=mover)]
    for th in threads:
        th.start()
    try:
        out = tmp_path / "X_WO.json"
        rc = main(["register", "--live", "robot", "--tool", str(tmp_path / "tool.json"), "--poses", "6", "--yes",
                   "--timeout", "40", "--out", str(out), "--connect", endpoint])
    finally:
        stop.set()
        for th in threads:
            th.join()
        node.close()
        s.close()
    assert rc == 0
    X = np.array(json.loads(out.read_text())["X_WO"])
    # the cell's tracker: ~0.1 mm of noise per marker pose, averaged over a still window; 6 poses
    # spread by ~100 mm: the tracker's origin (1-2 m away) to about a millimetre, its rotation to a milliradian
    assert np.allclose(X[:3, :3], cell.X_WO[:3, :3], atol=3e-3)
    p_work = cell.robot.X_WT(q0)[:3, 3]  # where it matters: the working volume
    assert np.linalg.norm((X @ invert_pose(cell.X_WO) @ np.append(p_work, 1))[:3] - p_work) < 0.5e-3
