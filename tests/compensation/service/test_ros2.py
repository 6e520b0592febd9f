"""The ros2 profile's names and CDR codec, against the documented formats and CDR written by hand."""

import re
import struct

import numpy as np
import pytest

from ronaf.compensation.online.messages import State, Status
from ronaf.compensation.service.ros2 import codec
from ronaf.compensation.service.ros2.names import ROS_TYPES, Ros2Settings, dds_type_name, topic_key, type_hash, typestore
from ronaf.models.errors import RonafValueError

JOINTS = ("joint_1", "joint_2", "joint_3", "joint_4", "joint_5", "joint_6")


def test_type_hashes_and_key_expressions_follow_rmw_zenoh():
    """RIHS01 hashes as published for ROS 2 Jazzy (first and last digits), and data keys of the form
    <domain>/<topic without leading slash>/<pkg>::msg::dds_::<Name>_/RIHS01_<64 hex>."""
    published = {"std_msgs/msg/Float64MultiArray": ("1025ddc6", "397f"), "geometry_msgs/msg/WrenchStamped": ("8dc3deaf", "8f77"),
                 "sensor_msgs/msg/JointState": ("a13ee3a3", "260e"), "geometry_msgs/msg/PoseStamped": ("10f3786d", "4cd8"),
                 "diagnostic_msgs/msg/DiagnosticArray": ("5a8a36ef", "333e")}
    for t, (head, tail) in published.items():
        h = type_hash(t)
        assert re.fullmatch(r"RIHS01_[0-9a-f]{64}", h) and h[7:15] == head and h.endswith(tail), (t, h)
    assert dds_type_name("sensor_msgs/msg/JointState") == "sensor_msgs::msg::dds_::JointState_"
    key = topic_key(3, "/force_torque_sensor_broadcaster/wrench", ROS_TYPES["wrench"])
    topic = "3/force_torque_sensor_broadcaster/wrench/geometry_msgs::msg::dds_::WrenchStamped_"
    assert key == f"{topic}/{type_hash(ROS_TYPES['wrench'])}"
    for bad in ("joint_states", "/a//b", "/a/", "/1a"):
        with pytest.raises(RonafValueError, match="topic name"):
            topic_key(0, bad, ROS_TYPES["joint_state"])
    with pytest.raises(RonafValueError, match="DOMAIN"):
        topic_key(300, "/joint_states", ROS_TYPES["joint_state"])


def test_settings_from_the_ros2_table():
    s = Ros2Settings.from_config({"ros2": {"domain_id": 7, "joint_names": list(JOINTS), "topics": {"setpoint": "/arm/commands"}}})
    assert s.key("setpoint").startswith("7/arm/commands/std_msgs::msg::dds_::Float64MultiArray_/RIHS01_")
    assert s.key("pose", "patient").startswith("7/tracker/patient/pose/geometry_msgs::msg::dds_::PoseStamped_/")
    assert s.joint_names == JOINTS and s.topics["joint_state"] == "/joint_states"
    for bad, word in (({"domian_id": 1}, "unknown keys"), ({"topics": {"setpiont": "/x"}}, "unknown keys"),
                      ({"joint_names": ["a", "a"]}, "distinct"), ({"node_name": "9x"}, "node_name"),
                      ({"topics": {"status": "/bad topic"}}, "topic name")):
        with pytest.raises(RonafValueError, match=word):
            Ros2Settings.from_config({"ros2": bad})


def test_setpoint_cdr_read_by_hand():
    """The setpoint's bytes parsed with the CDR rules alone (little-endian encapsulation, 4-byte
    string and sequence lengths, doubles aligned to 8 from the start of the payload after the
    4-byte header): one dimension 'joints' of 6, then the six angles in the configured order."""
    q = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6])
    b = codec.encode_setpoint(q, JOINTS)
    assert b[:4] == b"\x00\x01\x00\x00"  # CDR_LE
    body = b[4:]
    o = 0
    (n_dim,) = struct.unpack_from("<I", body, o)
    o += 4
    (n_label,) = struct.unpack_from("<I", body, o)
    o += 4
    label = body[o:o + n_label].rstrip(b"\x00").decode()
    o += n_label
    o = (o + 3) // 4 * 4
    size, stride, offset, n_data = struct.unpack_from("<IIII", body, o)
    o += 16
    o = (o + 7) // 8 * 8
    data = struct.unpack_from("<6d", body, o)
    assert (n_dim, label, size, stride, offset, n_data) == (1, "joints", 6, 6, 0, 6)
    np.testing.assert_array_equal(data, q)
    with pytest.raises(RonafValueError, match="finite"):
        codec.encode_setpoint(np.array([0, 0, np.nan, 0, 0, 0.0]), JOINTS)


def _wrench_cdr(t_sec: int, t_ns: int, frame: str, w) -> bytes:
    """A geometry_msgs/WrenchStamped written with the CDR rules by hand."""
    fid = frame.encode() + b"\x00"
    body = struct.pack("<iI", t_sec, t_ns) + struct.pack("<I", len(fid)) + fid
    body += b"\x00" * ((-len(body)) % 8)
    body += struct.pack("<6d", *w)
    return b"\x00\x01\x00\x00" + body


def test_wrench_from_hand_written_cdr_is_validated():
    w = [1.5, -2.0, 30.0, 0.1, -0.2, 0.05]
    got = codec.decode_wrench(_wrench_cdr(12, 500_000_000, "ft_sensor", w), "ft_sensor", seq=4, now=13.0)
    np.testing.assert_array_equal(got.wrench, w)
    assert got.t_source == pytest.approx(12.5) and got.seq == 4
    for payload, word in ((_wrench_cdr(12, 0, "tool0", w), "frame"),
                          (_wrench_cdr(12, 0, "ft_sensor", [np.nan, 0, 0, 0, 0, 0]), "NaN"),
                          (_wrench_cdr(20, 0, "ft_sensor", w), "future"),
                          (_wrench_cdr(12, 0, "ft_sensor", w)[:30], "malformed")):
        with pytest.raises(codec.Ros2Rejected, match=word):
            codec.decode_wrench(payload, "ft_sensor", seq=5, now=13.0)


def test_joint_state_is_matched_by_name_and_pose_checked():
    T = typestore().types
    hdr = T["std_msgs/msg/Header"](stamp=codec.stamp(3.25), frame_id="")
    order = [5, 2, 0, 4, 1, 3]
    js = T["sensor_msgs/msg/JointState"](header=hdr, name=[JOINTS[i] for i in order],
                                         position=np.array([float(i) for i in order]),
                                         velocity=np.zeros(0), effort=np.zeros(0))
    b = bytes(typestore().serialize_cdr(js, ROS_TYPES["joint_state"]))
    rs = codec.decode_joint_state(b, JOINTS, seq=1, now=3.3)
    np.testing.assert_array_equal(rs.q, np.arange(6.0))
    assert rs.t_source == pytest.approx(3.25)
    with pytest.raises(codec.Ros2Rejected, match="missing"):
        codec.decode_joint_state(b, JOINTS[:5] + ("elbow",), seq=2)
    where = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=0.1, y=0.2, z=1.0),
                                        orientation=T["geometry_msgs/msg/Quaternion"](x=0.0, y=0.0, z=0.6, w=0.8))
    pose = T["geometry_msgs/msg/PoseStamped"](header=T["std_msgs/msg/Header"](stamp=codec.stamp(1.0), frame_id="tracker"),
                                              pose=where)
    pb = bytes(typestore().serialize_cdr(pose, ROS_TYPES["pose"]))
    tp = codec.decode_pose(pb, "tracker", "tool", seq=3)
    np.testing.assert_allclose(tp.quat, [0.8, 0.0, 0.0, 0.6])
    np.testing.assert_allclose(tp.p, [0.1, 0.2, 1.0])
    with pytest.raises(codec.Ros2Rejected, match="frame"):
        codec.decode_pose(pb, "world", "tool", seq=3)


def test_status_and_burr_read_back_with_the_library():
    b = codec.encode_status(Status(9, 4.5, State.FEED_HOLD, 7, 1234, "F/T stale"), "ronaf", 1)
    m = typestore().deserialize_cdr(b, ROS_TYPES["status"])
    st = m.status[0]
    assert st.level == 1 and st.message == "F/T stale" and {(v.key, v.value) for v in st.values} == {
        ("state", "feed_hold"), ("reason", "7"), ("plan_index", "1234")}
    assert m.header.stamp.sec == 4 and m.header.stamp.nanosec == 500_000_000
    p = typestore().deserialize_cdr(codec.encode_burr(np.array([0.58, -0.01, 0.25]), 2.0, "implant"), ROS_TYPES["burr"])
    assert (p.point.x, p.point.y, p.point.z, p.header.frame_id) == (0.58, -0.01, 0.25, "implant")


def test_liveliness_tokens_and_attachments_as_rmw_zenoh_writes_them():
    from ronaf.compensation.service.ros2.names import decode_attachment, encode_attachment, liveliness_token

    node = liveliness_token(0, "aabbccdd", 0, 0, "node", "ronaf")
    assert node == "@ros2_lv/0/aabbccdd/0/0/NN/%/%/ronaf"
    pub = liveliness_token(0, "aabbccdd", 0, 3, "publisher", "ronaf", namespace="/cell1",
                           topic="/forward_position_controller/commands", ros_type=ROS_TYPES["setpoint"])
    parts = pub.split("/")
    assert parts[:9] == ["@ros2_lv", "0", "aabbccdd", "0", "3", "MP", "%", "%cell1", "ronaf"]
    assert parts[9:12] == ["%forward_position_controller%commands", "std_msgs::msg::dds_::Float64MultiArray_",
                           type_hash(ROS_TYPES["setpoint"])]
    assert parts[12] == "::,:,:,:,," and len(parts) == 13
    gid = bytes(range(16))
    a = encode_attachment(42, 1_700_000_000_123_456_789, gid)
    # zenoh's serialization written out: LEB128 lengths, little-endian int64, the gid's 16 bytes
    by_hand = (b"\x0fsequence_number" + (42).to_bytes(8, "little") + b"\x10source_timestamp"
               + (1_700_000_000_123_456_789).to_bytes(8, "little") + b"\x0asource_gid" + gid)
    assert a == by_hand
    assert decode_attachment(a) == (42, 1_700_000_000_123_456_789, gid)
    for bad in (a[:-1], a + b"\x00", a.replace(b"source_gid", b"source_gjd")):
        with pytest.raises(RonafValueError, match="attachment"):
            decode_attachment(bad)


def test_cdr_with_its_ros2msg_schema_opens_with_the_mcap_ros2_decoder(tmp_path):
    """An MCAP of ronaf's CDR under the ros2msg schema the type store writes, read back with MCAP's
    own ROS 2 decoder (an implementation other than the one that wrote it)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer
    from mcap_ros2.decoder import DecoderFactory

    from ronaf.compensation.service.ros2.names import schema_text

    path = tmp_path / "ros2.mcap"
    payloads = {"setpoint": codec.encode_setpoint(np.arange(6.0) / 10, JOINTS),
                "status": codec.encode_status(Status(1, 2.0, State.RUNNING, 2, 77, "started"), "ronaf", 0),
                "burr": codec.encode_burr(np.array([0.5, 0.0, 0.25]), 2.0, "world")}
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2", library="ronaf test")
        for i, (role, data) in enumerate(payloads.items()):
            sid = w.register_schema(name=ROS_TYPES[role], encoding="ros2msg", data=schema_text(ROS_TYPES[role]).encode())
            cid = w.register_channel(topic=f"/{role}", message_encoding="cdr", schema_id=sid)
            w.add_message(channel_id=cid, log_time=i, publish_time=i, data=data, sequence=i)
        w.finish()
    with open(path, "rb") as f:
        messages = make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages()
        got = {ch.topic[1:]: msg for _, ch, _, msg in messages}
    np.testing.assert_allclose(got["setpoint"].data, np.arange(6.0) / 10)
    assert got["setpoint"].layout.dim[0].label == "joints"
    assert got["status"].status[0].message == "started" and got["status"].status[0].values[2].value == "77"
    assert (got["burr"].point.x, got["burr"].header.frame_id) == (0.5, "world")


def test_service_type_hashes_match_the_generated_code():
    """std_srvs/srv/Trigger's hash, and example_interfaces/srv/Trigger's (the same definitions in
    another package), as ROS 2 Jazzy's rosidl generated code carries them."""
    from ronaf.compensation.service.ros2.names import _TRIGGER, service_type_hash

    assert service_type_hash() == "RIHS01_eeff2cd6fa5ad9d27cdf4dec64818317839b62f212a91e6b5304b634b2062c5f"
    assert service_type_hash("example_interfaces", tuple(_TRIGGER.items())) == \
        "RIHS01_cfeeee47f8105dd7685e4c92d46d4074669cb1c477402be1dea37486542a69e0"
    assert typestore().hash_rihs01("std_srvs/srv/Trigger_Response").startswith("RIHS01_2d946c21")  # registered for CDR
    assert dds_type_name("std_srvs/srv/Trigger") == "std_srvs::srv::dds_::Trigger_"


def test_a_recording_still_being_written_reads_up_to_its_last_chunk(tmp_path, monkeypatch):
    """While a run records, only the temporary file exists; it reads as far as its complete chunks
    go, in both encodings; after close the final file holds everything."""
    from ronaf.compensation.service import recording
    from ronaf.compensation.service.profiles import ronaf_channel, ros2_channel
    from ronaf.compensation.service.recording import CHUNK_SIZE, Recorder, read_recording, recording_in_progress
    from ronaf.compensation.service.wire import Setpoint, encode

    monkeypatch.setattr(recording, "FLUSH_S", 1e9)  # chunks closed by size only here (the time flush: below)

    path = tmp_path / "run.mcap"
    ros_key = "0/forward_position_controller/commands/x"
    rec = Recorder(path, describe=lambda k: ros2_channel(k, "/forward_position_controller/commands", "setpoint")
                   if k == ros_key else ronaf_channel(k))
    sp = encode(Setpoint(1, 0.5, 3, State.RUNNING, np.zeros(6), np.zeros(3)))
    cdr = codec.encode_setpoint(np.arange(6.0), JOINTS)
    n = 2 * CHUNK_SIZE // (len(sp) + len(cdr)) + 10  # a little over two chunks
    for i in range(n):
        rec.write("ronaf/ronaf/robot/setpoint", sp, i * 0.004)
        rec.write(ros_key, cdr, i * 0.004)
    rec._f.flush()
    assert not path.exists()
    tmp = recording_in_progress(path)
    assert tmp is not None
    partial = list(read_recording(tmp, in_progress=True))
    assert 0 < len(partial) < 2 * n  # what the complete chunks hold, without the open one
    assert {r.encoding for r in partial} == {"ronaf-v1", "cdr"}
    assert all(not isinstance(r.msg, Exception) for r in partial)
    assert rec.close() == path and recording_in_progress(path) is None
    whole = list(read_recording(path))
    assert len(whole) == 2 * n
    r = next(r for r in whole if r.encoding == "cdr")
    assert r.key == ros_key and r.topic == "/forward_position_controller/commands" and list(r.msg.data) == list(range(6))


def test_the_example_ros2_table_is_every_default_and_bad_tables_are_named():
    """examples/ros2/ronaf.toml spells out every [ros2] key at its default; unknown keys, a command
    order that is not the joints', an unknown profile are refused by name."""
    from pathlib import Path

    from ronaf.compensation.service.config import read_config
    from ronaf.compensation.service.profiles import WireProfile

    cfg = read_config(Path(__file__).resolve().parents[3] / "examples" / "ros2" / "ronaf.toml")
    names = tuple(f"joint{i}" for i in range(1, 7))
    example = WireProfile.from_config(cfg, joint_names=names)
    default = WireProfile.from_config({"wire": {"profile": "ros2"}}, joint_names=names)
    from dataclasses import replace

    assert replace(example, ros2=replace(example.ros2, joint_names=None, command_joints=None)) == default
    assert example.name == "ros2" and list(example.command_order) == list(range(6))
    for bad, what in (({"ros2": {"topic": {}}}, "unknown keys"), ({"wire": {"profile": "dds"}}, "wire profile"),
                      ({"ros2": {"command_joints": ["joint1"]}}, "command_joints"), ({"wire": {"x": 1}}, r"\[wire\]")):
        with pytest.raises(RonafValueError, match=what):
            WireProfile.from_config(bad, joint_names=names)


def test_request_limits_are_what_the_docs_say():
    from ronaf.compensation.service.plans import PLAN_REQUEST_MAX, RUN_REQUEST_MAX, check_size, unpack_plan

    assert (PLAN_REQUEST_MAX, RUN_REQUEST_MAX) == (16 * 2**20, 256 * 2**20)  # docs/SECURITY.md
    check_size(b"\0" * PLAN_REQUEST_MAX, PLAN_REQUEST_MAX, "plan request")
    with pytest.raises(RonafValueError, match="over the 16 MB limit"):
        check_size(b"\0" * (PLAN_REQUEST_MAX + 1), PLAN_REQUEST_MAX, "plan request")
    with pytest.raises(RonafValueError, match="over the 256 MB limit"):
        unpack_plan(b"\0" * (RUN_REQUEST_MAX + 1), "/nonexistent/never-written")


def test_replay_of_a_run_still_going_says_so(tmp_path, capsys):
    from ronaf.compensation.cli.main import main
    from ronaf.compensation.service.recording import CHUNK_SIZE, Recorder
    from ronaf.compensation.service.wire import Setpoint, encode

    rec = Recorder(tmp_path / "run.mcap")
    sp = encode(Setpoint(1, 0.5, 3, State.RUNNING, np.zeros(6), np.zeros(3)))
    for i in range(2 * CHUNK_SIZE // len(sp)):
        rec.write("ronaf/ronaf/robot/setpoint", sp, i * 0.004)
    rec._f.flush()
    try:
        assert main(["replay", str(tmp_path / "run.mcap")]) == 0
        out = capsys.readouterr()
        assert "still being recorded (the run is still going)" in out.err and "ronaf/ronaf/robot/setpoint" in out.out
    finally:
        rec.close()


def test_the_map_as_a_point_cloud_reads_back_with_rosbags():
    """sensor_msgs/PointCloud2 in the implant frame: six float32 fields, one unordered row, read back
    by rosbags' own deserializer (what a ROS 2 tool sees)."""
    from ronaf.compensation.service.ros2 import codec as rc
    from ronaf.compensation.service.ros2.names import typestore

    pts = np.array([[1e-3, -2e-3, -0.5e-3, 12.0, 0.9, 0.0], [0.0, 0.0, -0.1e-3, 0.0, np.nan, 1.0]])
    data = rc.encode_map(pts, 12.25, "implant")
    msg = typestore().deserialize_cdr(data, "sensor_msgs/msg/PointCloud2")
    assert msg.header.frame_id == "implant" and msg.width == 2 and msg.height == 1 and msg.point_step == 24
    assert [(f.name, f.offset, f.datatype) for f in msg.fields][:3] == [("x", 0, 7), ("y", 4, 7), ("z", 8, 7)]
    back = np.frombuffer(bytes(msg.data), "<f4").reshape(2, 6)
    np.testing.assert_allclose(back[:, :4], pts[:, :4], rtol=1e-6)
    np.testing.assert_allclose(rc.decode_map(data)[:, :4], pts[:, :4], rtol=1e-6)
