import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ronaf.compensation.service import wire as w
from ronaf.models.poses import quat_from_R


def samples():
    return [
        w.TrackerPose(1, 0.5, "tool", 42, True, np.array([0.1, -0.2, 1.3]), quat_from_R(np.eye(3))),
        w.Wrench(2, 0.6, 1000, False, np.array([1.0, -2, 3, 0.1, 0.2, -0.3])),
        w.RobotState(3, 0.7, np.linspace(-1, 1, 6)),
        w.Setpoint(4, 0.8, 17, w.State.RUNNING, np.linspace(-1, 1, 6), np.array([0.5, 0.0, 0.25])),
        w.Control(5, 0.9, w.Command.PAUSE),
        w.Status(6, 1.0, w.State.FEED_HOLD, 3, 99, "F/T stale for 25 cycles"),
    ]


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_roundtrip(msg):
    data = w.encode(msg)
    back = w.decode(data)
    assert type(back) is type(msg) and back.seq == msg.seq and back.t_source == msg.t_source
    for k, v in vars(msg).items():
        if isinstance(v, np.ndarray):
            np.testing.assert_array_equal(getattr(back, k), v)
        else:
            assert getattr(back, k) == v


def test_sizes_are_as_documented():
    sizes = {type(m).__name__: len(w.encode(m)) for m in samples()}
    assert sizes == {"TrackerPose": 80, "Wrench": 72, "RobotState": 72, "Setpoint": 96, "Control": 24, "Status": 26 + 23}


@pytest.mark.parametrize("msg", samples(), ids=lambda m: type(m).__name__)
def test_truncated_and_padded_rejected(msg):
    data = w.encode(msg)
    for bad in (data[:-1], data + b"\0", data[:10], b""):
        with pytest.raises(w.WireError) as e:
            w.decode(bad)
        assert e.value.kind == "size"


def test_nan_version_magic_range():
    good = w.encode(samples()[1])
    nan = bytearray(good)
    struct.pack_into("<d", nan, 16 + 8, float("nan"))
    with pytest.raises(w.WireError, match="NaN") as e:
        w.decode(bytes(nan))
    assert e.value.kind == "nonfinite"
    with pytest.raises(w.WireError) as e:
        w.decode(good[:2] + bytes([9]) + good[3:])
    assert e.value.kind == "version"
    with pytest.raises(w.WireError) as e:
        w.decode(b"XX" + good[2:])
    assert e.value.kind == "magic"
    with pytest.raises(w.WireError) as e:
        w.encode(w.Wrench(1, 0.0, 1, False, np.array([5000.0, 0, 0, 0, 0, 0])))
    assert e.value.kind == "range"
    with pytest.raises(w.WireError):
        w.encode(w.RobotState(1, 0.0, np.array([0, 0, np.inf, 0, 0, 0])))


def test_the_sender_refuses_what_a_receiver_would():
    """encode checks the values it packs: every message decode would reject is refused before it is
    sent, with the same kind of error."""
    q, p = np.zeros(6), np.zeros(3)
    bad = {
        "nonfinite": [w.Setpoint(1, 0.0, 0, w.State.RUNNING, q, np.array([0.0, np.nan, 0.0])),
                      w.TrackerPose(1, 0.0, "tool", 1, True, np.array([np.inf, 0, 0]), np.array([1.0, 0, 0, 0])),
                      w.Wrench(1, float("nan"), 1, False, np.zeros(6))],
        "range": [w.Setpoint(1, 0.0, 0, w.State.RUNNING, q + 20.0, p),
                  w.TrackerPose(1, 0.0, "tool", 1, True, p, np.array([2.0, 0, 0, 0])),
                  w.RobotState(1, -1.0, q)],
        "size": [w.RobotState(1, 0.0, np.zeros(5)), w.Setpoint(1, 0.0, 0, w.State.RUNNING, q, np.zeros(4))],
    }
    for kind, msgs in bad.items():
        for m in msgs:
            with pytest.raises(w.WireError) as e:
                w.encode(m)
            assert e.value.kind == kind, (m, e.value)
    # an invisible body carries no pose to check
    assert w.decode(w.encode(w.TrackerPose(1, 0.0, "tool", 1, False, p, np.array([0.0, 0, 0, 0])))).visible is False


@settings(max_examples=400, deadline=None)
@given(st.binary(max_size=200))
def test_random_bytes_never_crash(data):
    try:
        w.decode(data)
    except w.WireError:
        pass


def test_quaternion_roundtrip_rotation():
    from ronaf.models.poses import rot_x, rot_z
    for R in (rot_z(2.0) @ rot_x(-0.4), rot_x(np.pi), rot_z(np.pi) @ rot_x(0.1)):
        m = w.TrackerPose(1, 0.0, "patient", 1, True, np.zeros(3), quat_from_R(R))
        np.testing.assert_allclose(w.decode(w.encode(m)).X()[:3, :3], R, atol=1e-12)


def test_key_expressions():
    assert w.key("cell1", "ft", "wrench") == "ronaf/cell1/ft/wrench"
    with pytest.raises(ValueError):
        w.key("a/b", "x")


def test_map_update_round_trip_and_refusals():
    """The local map's update: n points of six float32 after the header; a NaN position, a count
    that does not match the bytes, are refused naming why."""
    from ronaf.compensation.online.messages import MapUpdate

    pts = np.array([[1e-3, -2e-3, -0.5e-3, 12.0, 0.9, 0.0], [1.1e-3, -2e-3, -0.4e-3, 11.0, np.nan, 1.0]])
    data = w.encode(MapUpdate(7, 1.5, pts))
    assert len(data) == 16 + 4 + 2 * 24
    back = w.decode(data)
    assert back.seq == 7 and back.t_source == 1.5
    np.testing.assert_allclose(back.points[:, :4], pts[:, :4], rtol=1e-6)
    assert np.isnan(back.points[1, 4]) and back.points[1, 5] == 1.0  # index NaN: no cut predicted there
    with pytest.raises(w.WireError) as e:
        w.decode(data[:-4])
    assert e.value.kind == "size"
    bad = pts.copy()
    bad[0, 2] = np.nan
    with pytest.raises(w.WireError) as e:
        w.encode(MapUpdate(8, 1.5, bad))
    assert e.value.kind == "nonfinite"
    raw = bytearray(data)
    raw[20 + 8:20 + 12] = struct.pack("<f", np.nan)  # z of the first point, on the wire
    with pytest.raises(w.WireError) as e:
        w.decode(bytes(raw))
    assert e.value.kind == "nonfinite"
