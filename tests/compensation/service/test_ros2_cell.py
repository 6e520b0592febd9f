"""The cell on the ros2 profile, seen by a client that knows only the ROS 2 message definitions and
rmw_zenoh's key-expression format: its keys are written out here from the documented format, its
CDR is mcap_ros2's (an implementation other than the one ronaf's code uses), its type hashes are
rosbags' from the definitions."""

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh
import zenoh.ext as ze
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic
from rosbags.typesys import Stores, get_typestore

from ronaf.compensation.online.safety import Reason, SafetyLimits
from ronaf.compensation.online.settings import CorrectorConfig
from ronaf.compensation.precomp.plandir import StreamPlan
from ronaf.compensation.service.config import make_config
from ronaf.compensation.service.heartbeat import Heartbeat
from ronaf.compensation.service.profiles import WireProfile
from ronaf.compensation.service.streamer import Streamer
from ronaf.compensation.sim.cell import PathForce, SimCell
from ronaf.compensation.sim.simnode import SimNode
from ronaf.models.poses import make_pose
from tests.compensation.service.conftest import BUSY_SIM, busy_config, end_processes, free_port, wait_for, wait_for_line

ROOT = Path(__file__).resolve().parents[3]
JAZZY = get_typestore(Stores.ROS2_JAZZY)
ASKED_ORDER = ("joint6", "joint5", "joint4", "joint3", "joint2", "joint1")  # not the URDF's
# std_srvs/srv/Trigger's RIHS01 hash as ROS 2 Jazzy's generated code carries it
TRIGGER_HASH = "RIHS01_eeff2cd6fa5ad9d27cdf4dec64818317839b62f212a91e6b5304b634b2062c5f"


def msgdef(ros_type: str) -> str:
    return JAZZY.generate_msgdef(ros_type, ros_version=2)[0]


def data_key(domain: int, topic: str, ros_type: str) -> str:
    pkg, _, name = ros_type.split("/")
    return f"{domain}/{topic.lstrip('/')}/{pkg}::msg::dds_::{name}_/{JAZZY.hash_rihs01(ros_type)}"


def decoder(ros_type: str):
    return generate_dynamic(ros_type, msgdef(ros_type))[ros_type]


def encoder(ros_type: str):
    return serialize_dynamic(ros_type, msgdef(ros_type))[ros_type]


def attachment(seq: int) -> bytes:
    return ze.z_serialize(("sequence_number", ze.Int64(seq), "source_timestamp", ze.Int64(time.time_ns()),
                           "source_gid", tuple(ze.UInt8(b) for b in bytes(range(16))))).to_bytes()


class Ros2Heartbeat:
    """The operator's console on ROS 2: std_msgs/msg/Empty on /ronaf/heartbeat at 10 Hz, as
    ``ros2 topic pub -r 10 /ronaf/heartbeat std_msgs/msg/Empty`` sends it, until ``stop``."""

    def __init__(self, session) -> None:
        self.pub = session.declare_publisher(data_key(0, "/ronaf/heartbeat", "std_msgs/msg/Empty"))
        data = b"\x00\x01\x00\x00\x00"  # CDR little-endian header, and Empty's one uint8 member
        self._stop = threading.Event()

        def beat():
            n = 0
            while not self._stop.is_set():
                n += 1
                self.pub.put(data, attachment=attachment(n))
                self._stop.wait(0.1)

        self._t = threading.Thread(target=beat, daemon=True)
        self._t.start()

    def stop(self) -> None:
        self._stop.set()
        self._t.join(timeout=2.0)
        self.pub.undeclare()


class Ros2Client:
    """What a ROS 2 user's node would do on an rmw_zenoh host: read joint states, publish the F/T,
    call the Trigger services, watch setpoints and /diagnostics."""

    def __init__(self, endpoint: str) -> None:
        self.s = zenoh.open(make_config(connect=[endpoint]))
        self.setpoints, self.arrivals, self.status, self.joint_stamp, self.sequence = [], [], [], None, []
        dec_sp, dec_js, dec_diag = (decoder(t) for t in ("std_msgs/msg/Float64MultiArray", "sensor_msgs/msg/JointState",
                                                         "diagnostic_msgs/msg/DiagnosticArray"))

        def on_sp(sample):
            self.setpoints.append(list(dec_sp(sample.payload.to_bytes()).data))
            self.arrivals.append(time.monotonic())
            att = sample.attachment.to_bytes()  # rmw_zenoh's: the sequence number comes first
            self.sequence.append(int.from_bytes(att[1 + att[0]:9 + att[0]], "little"))

        def on_js(sample):
            m = dec_js(sample.payload.to_bytes())
            self.joint_stamp = m.header.stamp.sec + 1e-9 * m.header.stamp.nanosec
            self.joint_names = list(m.name)

        def on_diag(sample):
            st = dec_diag(sample.payload.to_bytes()).status[0]
            self.status.append(({v.key: v.value for v in st.values}, st.level, st.message))

        self.subs = [self.s.declare_subscriber(data_key(0, "/forward_position_controller/commands",
                                                        "std_msgs/msg/Float64MultiArray"), on_sp),
                     self.s.declare_subscriber(data_key(0, "/joint_states", "sensor_msgs/msg/JointState"), on_js),
                     self.s.declare_subscriber(data_key(0, "/diagnostics", "diagnostic_msgs/msg/DiagnosticArray"), on_diag)]
        self.wrench_pub = self.s.declare_publisher(data_key(0, "/force_torque_sensor_broadcaster/wrench",
                                                            "geometry_msgs/msg/WrenchStamped"))
        self.enc_wrench = encoder("geometry_msgs/msg/WrenchStamped")
        self.n_wrench = 0

    def graph(self) -> list[str]:
        return [str(r.ok.key_expr) for r in self.s.liveliness().get("@ros2_lv/0/**", timeout=2.0) if r.ok is not None]

    def call(self, service: str) -> tuple[bool, str]:
        k = f"0/{service.lstrip('/')}/std_srvs::srv::dds_::Trigger_/{TRIGGER_HASH}"
        replies = list(self.s.get(k, payload=b"\x00\x01\x00\x00\x00", attachment=attachment(1), timeout=10.0))
        assert replies and replies[0].ok is not None, f"no answer from {service}"
        r = replies[0].ok
        att = r.attachment.to_bytes()  # the reply carries the request's sequence number first
        assert att[1:1 + att[0]] == b"sequence_number" and int.from_bytes(att[1 + att[0]:9 + att[0]], "little") == 1
        b = r.payload.to_bytes()  # Trigger_Response: CDR header, bool, pad, uint32 length, string
        n = int.from_bytes(b[8:12], "little")
        return bool(b[4]), b[12:12 + n - 1].decode()

    def publish_wrench(self, fz: float) -> None:
        t = (self.joint_stamp or 0.0) + 0.001
        self.n_wrench += 1
        self.wrench_pub.put(self.enc_wrench({"header": {"stamp": {"sec": int(t), "nanosec": int((t % 1) * 1e9)},
                                                        "frame_id": "ft_sensor"},
                                             "wrench": {"force": {"x": 0.0, "y": 0.0, "z": fz},
                                                        "torque": {"x": 0.0, "y": 0.0, "z": 0.0}}}),
                            attachment=attachment(self.n_wrench))

    def close(self) -> None:
        for x in self.subs:
            x.undeclare()
        self.wrench_pub.undeclare()
        self.s.close()


@pytest.fixture
def ros2_cell(plans):
    """Streamer and simulated cell on the ros2 profile (joints in ASKED_ORDER; the cell's own F/T
    silent: the test client is the F/T sensor), ticking in threads; and the client."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    wire = WireProfile.from_config({"wire": {"profile": "ros2"}, "ros2": {"command_joints": list(ASKED_ORDER)}},
                                   joint_names=tuple(f"joint{i}" for i in range(1, 7)))
    a, b = zenoh.open(make_config(listen=[ep])), zenoh.open(make_config(connect=[ep]))
    plan = StreamPlan.from_dir(plans / "short")
    sim = SimCell(dt=plan.dt)
    sim.X_WD0 = plan.X_WI @ make_pose(np.eye(3), np.array([0.03, 0.02, 0.0]))
    sim.force = PathForce(plan.X_WI, plan.p_I, plan.F_I, plan.dt)
    sim.reset(plan.q[0])
    node = SimNode(b, sim, wire=wire, ft_enabled=lambda t: False, hold_cycles=25)  # threads on a busy machine
    streamer = Streamer(a, config=CorrectorConfig(limits=SafetyLimits(dt=plan.dt)), wire=wire)
    streamer.load(plan)
    client = Ros2Client(ep)
    beat = Ros2Heartbeat(client.s)  # the operator's console on the heartbeat topic
    stop = threading.Event()
    threads = [threading.Thread(target=node.run, args=(stop,)), threading.Thread(target=streamer.run, args=(stop,))]
    for t in threads:
        t.start()
    yield plan, streamer, node, client
    beat.stop()
    stop.set()
    for t in threads:
        t.join()
    client.close()
    streamer.close()
    node.close()
    a.close()
    b.close()


@pytest.mark.slow
@pytest.mark.realtime
def test_a_ros2_client_runs_the_cell_and_a_60_N_wrench_retracts(ros2_cell):
    """Liveliness shows the nodes and their entities; joint states come by name; start is a Trigger
    call; setpoints come at the plan's rate in the joint order asked; 60 N on the F/T topic feed-holds
    and retracts, as /diagnostics says."""
    plan, streamer, node, client = ros2_cell
    assert wait_for(lambda: client.joint_stamp is not None, 20.0)
    assert client.joint_names == [f"joint{i}" for i in range(1, 7)]
    graph = client.graph()
    assert any(k.endswith("/NN/%/%/ronaf") for k in graph) and any(k.endswith("/NN/%/%/ronaf_sim") for k in graph)
    assert any("/MP/%/%/ronaf/%forward_position_controller%commands/std_msgs::msg::dds_::Float64MultiArray_/" in k for k in graph)
    assert any("/MS/%/%/ronaf_sim/%forward_position_controller%commands/" in k for k in graph)
    assert any("/MS/%/%/ronaf/%joint_states/sensor_msgs::msg::dds_::JointState_/" in k for k in graph)
    assert any(f"/SS/%/%/ronaf/%ronaf%start/std_srvs::srv::dds_::Trigger_/{TRIGGER_HASH}/" in k for k in graph)

    f_stop = threading.Event()
    force = [0.0]

    def ft_driver():  # a 250 Hz F/T sensor on the sensors' clock
        while not f_stop.is_set():
            client.publish_wrench(force[0])
            time.sleep(0.004)

    th = threading.Thread(target=ft_driver)
    th.start()
    try:
        time.sleep(0.5)  # the streamer's F/T tare
        ok, text = client.call("/ronaf/start")
        assert ok, text
        assert wait_for(lambda: any(s[0]["state"] == "running" for s in client.status), 10.0)
        assert wait_for(lambda: len(client.setpoints) > 300, 30.0)
        intervals = np.diff(client.arrivals[-250:])
        assert 0.5 * plan.dt < np.median(intervals) < 1.5 * plan.dt  # the plan's rate
        # joint order as asked: the first setpoints are the plan's start (URDF order) reversed
        assert np.allclose(client.setpoints[0], plan.q[0][::-1], atol=2e-3)
        assert np.all(np.diff(client.sequence[:300]) == 1)  # every sample's attachment, numbered in order
        for f in np.linspace(12.0, 60.0, 5):  # a ramp the F/T rate check takes (12 N per 4 ms)
            force[0] = f
            time.sleep(0.004)
        assert wait_for(lambda: any(s[0]["state"] == "retract" for s in client.status), 10.0), client.status
    finally:
        f_stop.set()
        th.join()
    states = [s[0]["state"] for s in client.status]
    assert states.index("running") < states.index("feed_hold") < states.index("retract")
    fh = next(s for s in client.status if s[0]["state"] == "feed_hold")
    assert fh[1] == 1 and "above" in fh[2]  # WARN, the force named
    assert streamer.stats.rejected.get("frame", 0) == 0 and streamer.stats.sent > 300


@pytest.mark.slow
@pytest.mark.realtime
def test_on_the_ros2_profile_a_fault_on_ronafs_robot_key_holds_the_feed(ros2_cell):
    """JointState cannot carry the controller's faults: a bridge puts its RobotState on ronaf's own
    robot/state key beside the joint states, and the streamer on the ros2 profile feed-holds on its
    flags (e-stopped), naming them on /diagnostics, and refuses the resume while they last."""
    from ronaf.compensation.online.messages import RobotState
    from ronaf.compensation.service.wire import encode

    plan, streamer, node, client = ros2_cell
    assert wait_for(lambda: client.joint_stamp is not None, 20.0)
    f_stop = threading.Event()

    def ft_driver():  # a 250 Hz F/T sensor, unloaded
        while not f_stop.is_set():
            client.publish_wrench(0.0)
            time.sleep(0.004)

    th = threading.Thread(target=ft_driver)
    th.start()
    side = client.s.declare_publisher("ronaf/ronaf/robot/state")
    try:
        time.sleep(0.5)
        ok, text = client.call("/ronaf/start")
        assert ok, text
        assert wait_for(lambda: any(s[0]["state"] == "running" for s in client.status), 10.0)
        side.put(encode(RobotState(1, time.time(), plan.q[0], 1)))
        assert wait_for(lambda: any(s[0]["state"] == "paused" for s in client.status), 10.0), client.status
        ok, text = client.call("/ronaf/resume")
        assert wait_for(lambda: any("resume refused" in s[2] for s in client.status), 5.0), client.status
        side.put(encode(RobotState(2, time.time(), plan.q[0], 0)))
        time.sleep(0.2)
        ok, text = client.call("/ronaf/resume")
        n = len(client.status)
        assert wait_for(lambda: any(s[0]["state"] == "running" for s in client.status[n - 1:]), 10.0), client.status
    finally:
        f_stop.set()
        th.join()
        side.undeclare()
    fh = next(s for s in client.status if s[0]["state"] == "feed_hold")
    assert "e-stopped" in fh[2] and fh[1] == 1, fh


@pytest.mark.realtime
def test_start_is_refused_while_nobody_subscribes_the_setpoints(plans):
    """No controller in the graph: the start service answers success false and says why; bad
    CDR on an input is counted and dropped."""
    port = free_port()
    ep = f"tcp/127.0.0.1:{port}"
    wire = WireProfile.from_config({"wire": {"profile": "ros2"}}, joint_names=tuple(f"joint{i}" for i in range(1, 7)))
    a = zenoh.open(make_config(listen=[ep]))
    streamer = Streamer(a, wire=wire)
    streamer.load(StreamPlan.from_dir(plans / "short"))
    client = Ros2Client(ep)
    try:
        time.sleep(0.3)
        ok, text = client.call("/ronaf/start")
        assert not ok and "no subscriber of /forward_position_controller/commands" in text
        client.wrench_pub.put(b"\x00\x01\x00\x00garbage")
        client.s.put(data_key(0, "/joint_states", "sensor_msgs/msg/JointState"), b"\x00\x01")
        assert wait_for(lambda: streamer.stats.rejected.get("cdr", 0) == 2, 5.0), streamer.stats.rejected
        assert streamer.latest.ft is None and streamer.latest.robot is None
    finally:
        client.close()
        streamer.close()
        a.close()


@pytest.mark.realtime
def test_the_run_pauses_when_the_controller_stops_listening(plans):
    """The client plays the whole cell by hand: a controller's subscription token for the setpoints,
    joint states and wrenches on their topics, start by the service. When the token goes, the
    running plan pauses (feed hold, then paused) and /diagnostics says it was a pause request."""
    ep = f"tcp/127.0.0.1:{free_port()}"
    wire = WireProfile.from_config({"wire": {"profile": "ros2"}}, joint_names=tuple(f"joint{i}" for i in range(1, 7)))
    a = zenoh.open(make_config(listen=[ep]))
    plan = StreamPlan.from_dir(plans / "short")
    streamer = Streamer(a, config=CorrectorConfig(limits=SafetyLimits(dt=plan.dt)), wire=wire)
    streamer.load(plan)
    client = Ros2Client(ep)
    sp_type = "std_msgs/msg/Float64MultiArray"
    token = client.s.liveliness().declare_token(
        f"@ros2_lv/0/{client.s.info.zid()}/0/1/MS/%/%/forward_position_controller/%forward_position_controller%commands/"
        f"std_msgs::msg::dds_::Float64MultiArray_/{JAZZY.hash_rihs01(sp_type)}/::,10:,:,:,,")
    js_pub = client.s.declare_publisher(data_key(0, "/joint_states", "sensor_msgs/msg/JointState"))
    enc_js = encoder("sensor_msgs/msg/JointState")
    stop = threading.Event()
    t_sensor = [1000.0]

    def robot():  # the robot holding still at the plan's start, and a quiet F/T
        while not stop.is_set():
            t_sensor[0] += plan.dt
            t = t_sensor[0]
            js_pub.put(enc_js({"header": {"stamp": {"sec": int(t), "nanosec": int((t % 1) * 1e9)}, "frame_id": ""},
                               "name": [f"joint{i}" for i in range(1, 7)], "position": list(plan.q[0]), "velocity": [],
                               "effort": []}),
                       attachment=attachment(1))
            client.joint_stamp = t
            client.publish_wrench(0.0)
            time.sleep(plan.dt)

    threads = [threading.Thread(target=robot), threading.Thread(target=streamer.run, args=(stop,))]
    for th in threads:
        th.start()
    beat = Heartbeat(client.s)
    try:
        time.sleep(0.6)
        ok, text = client.call("/ronaf/start")
        assert ok, text
        assert wait_for(lambda: any(s[0]["state"] == "running" for s in client.status), 10.0)
        time.sleep(0.2)
        token.undeclare()
        assert wait_for(lambda: any(s[0]["state"] == "paused" for s in client.status), 10.0), client.status
    finally:
        beat.stop()
        stop.set()
        for th in threads:
            th.join()
        js_pub.undeclare()
        client.close()
        streamer.close()
        a.close()
    paused = next(s for s in client.status if s[0]["state"] == "paused")
    assert paused[0]["reason"] == str(int(Reason.PAUSE_REQUEST))


@pytest.mark.slow
def test_serve_sim_stream_on_ros2_as_processes_and_the_recording_opens_in_ros2_tools(plans, tmp_path):
    """ronaf serve, sim and stream with --wire ros2 run the plan to its end; the recording has cdr
    channels on the ROS 2 topics with ros2msg schemas, decoded by MCAP's ROS 2 decoder; ronaf
    replay reads it."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    ep = f"tcp/127.0.0.1:{free_port()}"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    rec = tmp_path / "run.mcap"
    cli = [sys.executable, "-m", "ronaf.compensation.cli.main"]
    logs = [open(tmp_path / f"{n}.log", "w") for n in ("serve", "sim")]  # noqa: SIM115 - closed below
    serve = subprocess.Popen(cli + ["serve", "--wire", "ros2", "--listen", ep, "--record", str(rec), "--duration", "60",
                                    "--config", str(busy_config(tmp_path / "busy.toml"))],
                             cwd=ROOT, env=env, stderr=logs[0], text=True)
    sim = subprocess.Popen(cli + ["sim", "--wire", "ros2", "--connect", ep, "--plan", str(plans / "short"), "--duration", "60",
                                  *BUSY_SIM], cwd=ROOT, env=env, stderr=logs[1], text=True)
    try:
        assert wait_for_line(tmp_path / "serve.log", "waiting for", 90), (tmp_path / "serve.log").read_text()
        assert wait_for_line(tmp_path / "sim.log", "ronaf sim:", 90), (tmp_path / "sim.log").read_text()
        time.sleep(0.5)  # the sim's session to the streamer's
        out = subprocess.run(cli + ["stream", "--wire", "ros2", str(plans / "short"), "--connect", ep, "--timeout", "20"],
                             cwd=ROOT, env=env, capture_output=True, text=True, timeout=90)
        assert out.returncode == 0 and "outcome: finished" in out.stderr, \
            out.stderr[-2000:] + (tmp_path / "serve.log").read_text()[-2000:]
    finally:
        end_processes(serve, sim)
        for f in logs:
            f.close()
    with open(rec, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        topics, n_setpoints = {}, 0
        for schema, channel, _msg, decoded in reader.iter_decoded_messages():
            topics[channel.topic] = (channel.message_encoding, schema.encoding, schema.name)
            if channel.topic == "/forward_position_controller/commands":
                n_setpoints += 1
                assert len(decoded.data) == 6 and decoded.layout.dim[0].label == "joints"
    assert topics["/forward_position_controller/commands"] == ("cdr", "ros2msg", "std_msgs/msg/Float64MultiArray")
    assert topics["/joint_states"] == ("cdr", "ros2msg", "sensor_msgs/msg/JointState")
    assert topics["/diagnostics"][2] == "diagnostic_msgs/msg/DiagnosticArray"
    assert n_setpoints >= 1000  # the plan's 1000 setpoints, and the held ones after
    rep = subprocess.run(cli + ["replay", str(rec)], cwd=ROOT, env=env, capture_output=True, text=True)
    assert rep.returncode == 0 and "/joint_states" in rep.stdout and "status finished" in rep.stdout, rep.stdout + rep.stderr
    assert "audit  run" in rep.stdout and "audit  service  start" in rep.stdout, rep.stdout  # who asked, recorded
